"""``experiments/shift_severity.py``: how the severity of a sensor-shift condition is chosen (validation pairs only)."""

from __future__ import annotations

import importlib
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.fixture
def severity(monkeypatch):
    monkeypatch.syspath_prepend(str(EXPERIMENTS))
    return importlib.import_module("shift_severity")


def test_a_severity_is_comma_separated_knobs(severity):
    assert severity.parse_severity("max_range=15") == {"max_range": 15.0}
    assert severity.parse_severity("noise_std=0.05,outlier_ratio=0.2") == {"noise_std": 0.05, "outlier_ratio": 0.2}
    with pytest.raises(SystemExit, match="knob=value"):
        severity.parse_severity("max_range")


def _rot_z(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    T = torch.eye(4, dtype=torch.float64)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    return T


def test_plain_recall_counts_successes_on_shifted_validation_pairs(severity, monkeypatch):
    # Pair i has ground truth rot_z(1.5 i deg); the fake model always answers identity, so under the outdoor preset
    # (RE < 5 deg) pairs 0..3 succeed (up to 4.5 deg) and pairs 4..7 (6 deg and more) fail.
    seen = {}

    def fake_valid_pairs(domain, n, seed):
        seen.update(domain=domain, n=n, seed=seed)
        return [SimpleNamespace(T_target_source=_rot_z(1.5 * i), without_ground_truth=lambda: "pair")
                for i in range(n)], 0

    model = SimpleNamespace(recipe=SimpleNamespace(domain=SimpleNamespace(thresholds="outdoor")),
                            register=lambda pair: SimpleNamespace(transform=torch.eye(4)))
    monkeypatch.setattr(severity, "valid_pairs", fake_valid_pairs)
    ok, n, seconds = severity.plain_recall(model, "outdoor-varied", {"max_range": 15.0}, pairs=8)
    assert (ok, n) == (4, 8)
    assert seen["seed"] == severity.VALIDATION_SEED == 1 and seen["n"] == 8
    assert seen["domain"].max_range == 15.0 and seen["domain"].name == "outdoor-varied+max_range=15"
    assert seconds >= 0
