"""Fixtures shared by the adapter tests."""

from __future__ import annotations

import sys
import types

import pytest


class _FakeEasyDict(dict):
    """Mimics easydict.EasyDict: items mirrored as attributes (so pickling carries a __dict__ state too)."""

    def __init__(self, d=None):
        super().__init__()
        for k, v in (d or {}).items():
            setattr(self, k, v)

    def __setattr__(self, name, value):
        super().__setattr__(name, value)
        super().__setitem__(name, value)


@pytest.fixture
def easydict_module(monkeypatch):
    """Registers _FakeEasyDict as ``easydict.EasyDict`` while saving, as DGR/FCGF checkpoints reference it."""
    mod = types.ModuleType("easydict")
    _FakeEasyDict.__module__ = "easydict"
    _FakeEasyDict.__qualname__ = "EasyDict"
    mod.EasyDict = _FakeEasyDict
    monkeypatch.setitem(sys.modules, "easydict", mod)
    yield mod
