"""Fuzz tests draw the same examples whatever ran before them in the session (see ``stable_generation``)."""

from __future__ import annotations

import pytest

from fuzz._oracle import stable_generation


@pytest.fixture(autouse=True)
def _stable_hypothesis_examples():
    with stable_generation():
        yield
