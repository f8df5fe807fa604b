"""``experiments/dgr_receptive_field.py``: the length-consistency counts behind docs/training.md's DGR paragraph."""

from __future__ import annotations

import importlib
import math
from pathlib import Path

import pytest
import torch

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.fixture
def probe(monkeypatch):
    monkeypatch.syspath_prepend(str(EXPERIMENTS))
    return importlib.import_module("dgr_receptive_field")


def _correspondences(generator: torch.Generator, inliers: int, outliers: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, 6) voxel coordinates: inliers under a rigid motion (rotation 30 deg about z, shift 5), outliers random."""
    src = torch.rand(inliers + outliers, 3, generator=generator, dtype=torch.float64) * 40
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    tgt = src @ R.T + 5.0
    tgt[inliers:] = torch.rand(outliers, 3, generator=generator, dtype=torch.float64) * 40
    labels = torch.arange(inliers + outliers) < inliers
    return torch.cat([src, tgt], dim=1), labels


def test_counts_every_consistent_partner_including_itself(probe):
    coords, labels = _correspondences(torch.Generator().manual_seed(0), inliers=30, outliers=70)
    scores = probe.consistency_scores(coords, tolerance=0.5, radii=[1e-9, 1e9], ks=[2])
    # Exact rigid inliers are consistent with each other: each counts the 30 inliers (itself included).
    assert torch.all(scores["all (PointDSC's degree)"][labels] >= 30)
    assert torch.equal(scores["radius 1e+09 vox"], scores["all (PointDSC's degree)"])
    # A radius that holds only the correspondence itself counts 1; its nearest neighbour is itself.
    assert torch.all(scores["radius 1e-09 vox"] == 1)
    assert torch.all(scores["2 nearest"] >= 1) and torch.all(scores["2 nearest"] <= 2)


def test_global_degree_separates_rigid_inliers(probe):
    from head_diagnostics import auc

    coords, labels = _correspondences(torch.Generator().manual_seed(1), inliers=40, outliers=160)
    scores = probe.consistency_scores(coords, tolerance=0.5, radii=[5.0], ks=[8])
    assert auc(scores["all (PointDSC's degree)"], labels) > 0.99
    assert auc(scores["8 nearest"], labels) < auc(scores["all (PointDSC's degree)"], labels)
