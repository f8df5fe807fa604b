"""Specification of FCGF's hardest-contrastive loss and of ground-truth positive pairs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pcr_tta.backbones.losses import hardest_contrastive_loss, hardest_contrastive_terms, positive_pairs
from pcr_tta.geometry import apply_transform, random_transform

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def unit(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x, dim=1)


def brute_force_pairs(src, tgt, T, radius):
    d = torch.cdist(apply_transform(T.to(src.dtype), src), tgt)
    return torch.nonzero(d < radius)


class TestPositivePairs:
    def test_matches_brute_force(self):
        g = torch.Generator().manual_seed(0)
        tgt = torch.rand(400, 3, generator=g, dtype=torch.float64) * 2.0 - 1.0
        T = random_transform(generator=g, dtype=torch.float64)
        src = apply_transform(torch.linalg.inv(T), tgt[:300]) + 0.01 * torch.randn(300, 3, generator=g,
                                                                                     dtype=torch.float64)
        got = positive_pairs(src, tgt, T, radius=0.15, chunk=64)  # small chunk exercises the chunking
        ref = brute_force_pairs(src, tgt, T, 0.15)
        assert got.dtype == torch.int64 and got.shape[1] == 2
        assert torch.equal(got, ref)  # both sorted by (source, target)
        assert got.shape[0] > 300  # several neighbours per point at this radius

    def test_ground_truth_beats_identity(self):
        g = torch.Generator().manual_seed(1)
        tgt = torch.rand(300, 3, generator=g)
        T = random_transform(generator=g, dtype=torch.float64)
        src = apply_transform(torch.linalg.inv(T).float(), tgt)
        n_gt = positive_pairs(src, tgt, T, 0.03).shape[0]
        n_id = positive_pairs(src, tgt, torch.eye(4, dtype=torch.float64), 0.03).shape[0]
        assert n_gt >= 300 and n_id < n_gt / 2

    def test_far_apart_gives_empty(self):
        src = torch.zeros(5, 3)
        tgt = torch.full((5, 3), 10.0)
        assert positive_pairs(src, tgt, torch.eye(4), 0.1).shape == (0, 2)

    def test_bad_input(self):
        with pytest.raises(ValueError, match="radius"):
            positive_pairs(torch.zeros(3, 3), torch.zeros(3, 3), torch.eye(4), 0.0)
        with pytest.raises(ValueError, match="shape"):
            positive_pairs(torch.zeros(3, 2), torch.zeros(3, 3), torch.eye(4), 0.1)
        with pytest.raises(ValueError, match="homogeneous"):
            positive_pairs(torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(4, 4), 0.1)

    @pytest.mark.shared_data
    def test_real_bunny_pair(self):
        pair = DATA / "pairs" / "pcl_bunny_bun4_bun0" / "bun4_to_bun0"
        if not (pair / "source.npy").exists():
            pytest.skip("shared data not available")
        src = torch.from_numpy(np.load(pair / "source.npy"))
        tgt = torch.from_numpy(np.load(pair / "target.npy"))
        T = torch.from_numpy(np.load(pair / "T_gt.npy"))
        radius = 0.005
        gt = positive_pairs(src, tgt, T, radius)
        assert torch.equal(gt, brute_force_pairs(src, tgt, T, radius))
        assert gt.shape[0] > 2 * positive_pairs(src, tgt, torch.eye(4, dtype=torch.float64), radius).shape[0]


class TestHardestContrastiveLoss:
    def _setup(self, seed=0, n=64, c=8):
        g = torch.Generator().manual_seed(seed)
        f0 = unit(torch.randn(n, c, generator=g, dtype=torch.float64))
        f1 = unit(torch.randn(n, c, generator=g, dtype=torch.float64))
        pairs = torch.stack([torch.arange(n), torch.arange(n)], dim=1)
        return f0, f1, pairs

    def test_decreases_when_positives_agree(self):
        f0, f1, pairs = self._setup()
        before = hardest_contrastive_loss(f0, f1, pairs, generator=torch.Generator().manual_seed(0))
        after = hardest_contrastive_loss(f0, f0.clone(), pairs, generator=torch.Generator().manual_seed(0))
        assert after < before
        terms = hardest_contrastive_terms(f0, f0.clone(), pairs, generator=torch.Generator().manual_seed(0))
        assert terms.positive == 0.0

    def test_gradient_descent_reduces_loss(self):
        f0, f1, pairs = self._setup(seed=1, n=32, c=32)
        f1 = f1.clone().requires_grad_(True)
        losses, positives = [], []
        for _ in range(30):
            terms = hardest_contrastive_terms(f0, unit(f1), pairs, generator=torch.Generator().manual_seed(0))
            (g,) = torch.autograd.grad(terms.loss, f1)
            losses.append(float(terms.loss.detach()))
            positives.append(float(terms.positive.detach()))
            with torch.no_grad():
                f1 -= 0.5 * g
        # Only cloud 1 moves, so the negatives among the fixed random f0 cannot all clear the margin.
        assert losses[-1] < 0.75 * losses[0]
        assert positives[-1] < 0.5 * positives[0]

    def test_false_negatives_are_dropped(self):
        f0 = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
        f1 = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=torch.float64)
        # Positive (0, 0) only. Direction 0→1: the hardest negative of f0[0] is f1[1] (distance 0), a true
        # negative, kept. Direction 1→0: the hardest of f1[0] is f0[0], i.e. the positive itself, dropped.
        terms = hardest_contrastive_terms(f0, f1, torch.tensor([[0, 0]]))
        assert terms.num_negatives == 1
        torch.testing.assert_close(terms.negative, torch.tensor(0.5 * 1.4**2, dtype=torch.float64), atol=1e-3,
                                   rtol=0)
        # Once (0, 1) is a ground-truth positive too (within the positive radius), f1[1] is a false negative:
        # every hardest negative is now a positive pair and nothing is pushed apart.
        terms = hardest_contrastive_terms(f0, f1, torch.tensor([[0, 0], [0, 1]]))
        assert terms.num_negatives == 0
        assert terms.negative == 0.0 and torch.isfinite(terms.loss)

    def test_seeded_sampling_is_deterministic(self):
        f0, f1, pairs = self._setup(n=200)
        a = hardest_contrastive_loss(f0, f1, pairs, num_pos=20, num_hn_samples=30,
                                     generator=torch.Generator().manual_seed(5))
        b = hardest_contrastive_loss(f0, f1, pairs, num_pos=20, num_hn_samples=30,
                                     generator=torch.Generator().manual_seed(5))
        assert a == b

    def test_second_order_gradients(self):
        f0, f1, pairs = self._setup(n=6, c=3)
        f0 = f0.clone().requires_grad_(True)
        f1 = f1.clone().requires_grad_(True)
        fn = lambda a, b: hardest_contrastive_loss(a, b, pairs, neg_margin=3.0)  # noqa: E731
        assert torch.autograd.gradgradcheck(fn, (f0, f1))

    def test_bad_input(self):
        f0, f1, pairs = self._setup(n=4)
        with pytest.raises(ValueError, match="empty"):
            hardest_contrastive_loss(f0, f1, torch.zeros(0, 2, dtype=torch.int64))
        with pytest.raises(TypeError, match="int64"):
            hardest_contrastive_loss(f0, f1, pairs.float())
        with pytest.raises(ValueError, match="outside"):
            hardest_contrastive_loss(f0, f1, pairs + 10)
        with pytest.raises(ValueError, match="shape"):
            hardest_contrastive_loss(f0, f1[:, :2], pairs)
        with pytest.raises(ValueError, match="dtype"):
            hardest_contrastive_loss(f0, f1.float(), pairs)


def test_positive_pairs_refuses_coordinates_beyond_exact_cell_indices():
    """Hashing 1e12 m coordinates into 5 cm cells would merge distinct cells: a named error instead."""
    from pcr_tta.backbones.losses import positive_pairs

    pts = torch.rand(10, 3) * 1e12  # finite distances, but 2e13 cells: beyond float32's exact 2^24
    with pytest.raises(ValueError, match="voxels"):
        positive_pairs(pts, pts, torch.eye(4, dtype=torch.float64), 0.05)
