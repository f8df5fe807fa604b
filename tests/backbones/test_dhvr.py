"""Specification of the DHVR-style backbone (pcr_tta.backbones.dhvr)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import CoordEncoder, seeded
from torch import nn

from pcr_tta.backbones.dhvr import (
    DHVRConfig,
    DHVRModel,
    HoughRefiner,
    bin_centres,
    hough_vote,
    matrix_to_axis_angle,
    sample_triplets,
    transform_to_params,
    triplet_edge_mask,
    triplet_transforms,
)
from pcr_tta.geometry import (
    InsufficientPointsError,
    apply_transform,
    axis_angle_to_matrix,
    random_transform,
)
from pcr_tta.metrics import rotation_error, translation_error


def outlier_correspondences(k=400, outlier_ratio=0.6, seed=0, dtype=torch.float32):
    """Synthetic correspondences: (1 - outlier_ratio) exact under a random motion, the rest random targets."""
    g = torch.Generator().manual_seed(seed)
    src = (torch.rand(k, 3, generator=g) * 2.0).to(dtype)
    T = random_transform(g, max_translation=0.5, dtype=dtype)
    tgt = apply_transform(T, src)
    n_out = int(k * outlier_ratio)
    tgt[:n_out] = (torch.rand(n_out, 3, generator=g) * 2.0).to(dtype) + T[:3, 3]
    corr = torch.stack([torch.arange(k), torch.arange(k)], 1)
    return src, tgt, corr, T, n_out


class TestTripletEdgeMask:
    def test_rigid_triplet_passes(self):
        tri = torch.tensor([[[0.0, 0, 0], [0.2, 0, 0], [0, 0.2, 0]]])
        T = random_transform(torch.Generator().manual_seed(0))
        assert bool(triplet_edge_mask(tri, apply_transform(T, tri), min_edge=0.075, max_edge_diff=0.15)[0])

    def test_rejects_stretched_short_and_repeated(self):
        base = torch.tensor([[0.0, 0, 0], [0.2, 0, 0], [0, 0.2, 0]])
        stretched = base.clone()
        stretched[1, 0] = 0.5  # edge 0-1 grows by 0.3 m > 0.15
        short = torch.tensor([[0.0, 0, 0], [0.05, 0, 0], [0, 0.2, 0]])  # 5 cm edge < 7.5 cm
        repeated = torch.stack([base[0], base[0], base[2]])
        src = torch.stack([base, short, repeated])
        tgt = torch.stack([stretched, short, repeated])
        assert triplet_edge_mask(src, tgt, min_edge=0.075, max_edge_diff=0.15).tolist() == [False, False, False]

    def test_shape_check(self):
        with pytest.raises(ValueError, match="src_tri"):
            triplet_edge_mask(torch.zeros(4, 3), torch.zeros(4, 3), min_edge=0.1, max_edge_diff=0.1)


class TestSampleTriplets:
    def test_survivors_pass_checks_and_are_capped(self):
        src, tgt, corr, _, _ = outlier_correspondences()
        tri = sample_triplets(src, tgt, corr, 500, voxel_size=0.05, generator=torch.Generator().manual_seed(0))
        assert 0 < tri.shape[0] <= 500 and tri.dtype == torch.long
        ok = triplet_edge_mask(src[corr[tri, 0]], tgt[corr[tri, 1]], min_edge=0.075, max_edge_diff=0.15)
        assert bool(ok.all())

    def test_survivors_are_the_draws_passing_the_edge_mask_in_order(self):
        """Reference: draw, gather all nine coordinates of every triplet, keep ``triplet_edge_mask``'s rows. The
        sampler checks one edge at a time instead; the survivors must be the same rows in the same order."""
        src, tgt, corr, _, _ = outlier_correspondences()
        n = 4000
        draws = torch.randint(corr.shape[0], (n * 5, 3), generator=torch.Generator().manual_seed(2))
        keep = triplet_edge_mask(src[corr[draws, 0]], tgt[corr[draws, 1]], min_edge=0.075, max_edge_diff=0.15)
        tri = sample_triplets(src, tgt, corr, n, voxel_size=0.05, generator=torch.Generator().manual_seed(2))
        assert keep.sum() <= n  # no subsampling here, so the order is the draws'
        assert torch.equal(tri, draws[keep])

    def test_outlier_triplets_are_filtered(self):
        # Edge checks enrich all-inlier triplets far above the 0.4^3 = 6.4% of uniform draws.
        src, tgt, corr, _, n_out = outlier_correspondences()
        tri = sample_triplets(src, tgt, corr, 5000, voxel_size=0.05, generator=torch.Generator().manual_seed(1))
        all_inlier = (tri >= n_out).all(dim=1).float().mean()
        assert float(all_inlier) > 0.2

    def test_deterministic_given_generator(self):
        src, tgt, corr, _, _ = outlier_correspondences()
        a = sample_triplets(src, tgt, corr, 100, voxel_size=0.05, generator=torch.Generator().manual_seed(3))
        b = sample_triplets(src, tgt, corr, 100, voxel_size=0.05, generator=torch.Generator().manual_seed(3))
        assert torch.equal(a, b)

    def test_exceptions(self):
        src, tgt, corr, _, _ = outlier_correspondences(10)
        with pytest.raises(InsufficientPointsError):
            sample_triplets(src, tgt, corr[:2], 10, voxel_size=0.05)
        with pytest.raises(ValueError, match="num_trial"):
            sample_triplets(src, tgt, corr, 0, voxel_size=0.05)


class TestTripletTransforms:
    def test_recovers_motion_float64(self):
        g = torch.Generator().manual_seed(0)
        T = random_transform(g, dtype=torch.float64)
        tri = torch.rand(8, 3, 3, generator=g, dtype=torch.float64)
        Ts = triplet_transforms(tri, apply_transform(T, tri))
        assert Ts.shape == (8, 4, 4) and Ts.dtype == torch.float64
        assert torch.allclose(Ts, T.expand(8, 4, 4), atol=1e-8)

    def test_empty(self):
        assert triplet_transforms(torch.zeros(0, 3, 3), torch.zeros(0, 3, 3)).shape == (0, 4, 4)


class TestMatrixToAxisAngle:
    def test_round_trip_random(self):
        g = torch.Generator().manual_seed(0)
        aa = torch.randn(200, 3, generator=g, dtype=torch.float64)
        aa = aa / aa.norm(dim=1, keepdim=True) * torch.rand(200, 1, generator=g, dtype=torch.float64) * math.pi
        R = axis_angle_to_matrix(aa)
        assert torch.allclose(axis_angle_to_matrix(matrix_to_axis_angle(R)), R, atol=1e-9)
        assert torch.allclose(matrix_to_axis_angle(R), aa, atol=1e-7)

    @pytest.mark.parametrize("angle", [0.0, 1e-9, math.pi - 1e-5, math.pi])
    def test_edge_angles(self, angle):
        aa = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
        aa = aa / aa.norm() * angle
        R = axis_angle_to_matrix(aa)
        assert torch.allclose(axis_angle_to_matrix(matrix_to_axis_angle(R)), R, atol=1e-7)

    def test_shape_check(self):
        with pytest.raises(ValueError, match="3, 3"):
            matrix_to_axis_angle(torch.eye(4))


class TestHoughVote:
    def test_counts_and_coords(self):
        params = torch.tensor([[0.001] * 6, [0.005] * 6, [0.03] * 6], dtype=torch.float64)
        votes = hough_vote(params, 0.02, 0.02)
        assert votes.coords.shape == (2, 6) and float(votes.counts.sum()) == 3
        top = int(votes.counts.argmax())
        assert votes.counts[top] == 2 and votes.coords[top].tolist() == [0] * 6
        assert torch.equal(votes.coords[votes.inverse], torch.floor(params / 0.02).long())
        assert torch.allclose(bin_centres(votes, torch.tensor([top]))[0], torch.full((6,), 0.01, dtype=torch.float64))

    def test_separate_rotation_and_translation_bins(self):
        params = torch.tensor([[0.05, 0, 0, 0.05, 0, 0]])
        votes = hough_vote(params, r_binsize=0.1, t_binsize=0.01)
        assert votes.coords[0].tolist() == [0, 0, 0, 5, 0, 0]

    def test_huge_range_falls_back(self):
        params = torch.tensor([[0.0] * 6, [1e4] * 6, [0.0] * 6], dtype=torch.float64)
        votes = hough_vote(params, 1e-3, 1e-3)  # span 1e7 per axis: 1e42 keys would overflow int64
        assert sorted(votes.counts.tolist()) == [1.0, 2.0]

    def test_exceptions(self):
        with pytest.raises(ValueError, match="positive"):
            hough_vote(torch.zeros(2, 6), 0.0, 0.02)
        with pytest.raises(ValueError, match="at least one"):
            hough_vote(torch.zeros(0, 6))
        with pytest.raises(ValueError, match="NaN"):
            hough_vote(torch.full((2, 6), float("nan")))


class TestHoughRefiner:
    def test_untrained_equals_log_votes(self):
        coords = torch.tensor([[0] * 6, [1] + [0] * 5, [5] * 6])
        counts = torch.tensor([3.0, 10.0, 1.0])
        out = seeded(HoughRefiner)(coords, counts)
        assert torch.allclose(out, torch.log1p(counts))

    def test_gradient_reaches_parameters(self):
        refiner = seeded(lambda: HoughRefiner(channels=8))
        nn.init.normal_(refiner.head.weight)  # leave the zero init so the body receives gradient
        coords = torch.randint(0, 5, (30, 6), generator=torch.Generator().manual_seed(0))
        counts = torch.rand(30, generator=torch.Generator().manual_seed(1)) * 10
        refiner(coords, counts).sum().backward()
        assert refiner.stem.weight.grad is not None and refiner.stem.weight.grad.abs().sum() > 0

    def test_smoothing_lifts_neighbours(self):
        coords = torch.tensor([[0] * 6, [1] + [0] * 5, [9] * 6])
        counts = torch.tensor([5.0, 5.0, 5.0])
        out = seeded(lambda: HoughRefiner(smoothing=True))(coords, counts)
        assert out[0] > out[2] and out[1] > out[2]

    def test_max_bins_keeps_baseline_for_the_rest(self):
        coords = torch.arange(10).unsqueeze(1).repeat(1, 6)
        counts = torch.arange(1.0, 11.0)
        refiner = seeded(lambda: HoughRefiner(max_bins=4))
        assert torch.allclose(refiner(coords, counts), torch.log1p(counts))

    def test_single_bin_and_float64(self):
        out = seeded(HoughRefiner).double()(torch.zeros(1, 6, dtype=torch.long), torch.ones(1, dtype=torch.float64))
        assert out.shape == (1,) and out.dtype == torch.float64

    def test_exceptions(self):
        with pytest.raises(ValueError, match="coords"):
            HoughRefiner()(torch.zeros(3, 5, dtype=torch.long), torch.ones(3))
        with pytest.raises(ValueError):
            HoughRefiner(k=1)


class TestDHVRConfig:
    @pytest.mark.parametrize("field", ["num_trial", "r_binsize", "inlier_threshold"])
    def test_rejects_non_positive(self, field):
        with pytest.raises(ValueError, match=field):
            DHVRConfig(**{field: 0})


class TestDHVRModel:
    def test_hough_finds_true_transform_with_60_percent_outliers(self):
        src, tgt, corr, T, n_out = outlier_correspondences(400, 0.6)
        model = DHVRModel(CoordEncoder(), seeded(HoughRefiner), voxel_size=0.05, config=DHVRConfig(num_trial=5000))
        out = model.hough(src, tgt, corr, torch.Generator().manual_seed(0))
        assert out["solver"] == "hough"
        assert float(rotation_error(out["peak_transform"], T)) < 2.0  # within a bin or two
        assert float(rotation_error(out["transform"], T)) < 0.05 and float(translation_error(out["transform"], T)) < 1e-3
        agree = out["agree"]
        assert bool(agree[n_out:].all()) and float(agree[:n_out].float().mean()) < 0.05
        logits = out["inlier_logits"]
        assert float(logits[n_out:].min()) > 0 and float((logits[:n_out] < 0).float().mean()) > 0.95

    def test_forward_smoke_and_determinism(self):
        src, tgt, corr, T, _ = outlier_correspondences(300, 0.0)
        model = DHVRModel(CoordEncoder(), seeded(HoughRefiner), config=DHVRConfig(num_trial=2000))
        a, b = model(src, src.clone()), model(src, src.clone())
        assert torch.equal(a.transform, b.transform)
        assert a.transform.shape == (4, 4) and a.inlier_logits.shape == (a.correspondences.shape[0],)
        assert float(rotation_error(a.transform, torch.eye(4))) < 0.05
        assert a.extras["num_triplets"] > 0 and a.extras["bin_logits"].shape == a.extras["votes"].counts.shape

    def test_what_is_differentiable(self):
        src, tgt, corr, T, _ = outlier_correspondences(300, 0.3)
        refiner = seeded(lambda: HoughRefiner(channels=8))
        model = DHVRModel(CoordEncoder(), refiner, config=DHVRConfig(num_trial=2000))
        res = model(src, src.clone())
        assert res.extras["bin_logits"].requires_grad  # refiner output
        assert not res.inlier_logits.requires_grad and not res.transform.requires_grad
        loss = model.primary_loss(src, src, res, torch.eye(4, dtype=torch.float64))
        loss.backward()
        assert refiner.head.weight.grad is not None and refiner.head.weight.grad.abs().sum() > 0
        assert model.encoder.scale.grad is None

    def test_loss_target_is_nearest_bin_and_skips_far(self):
        src, _, _, _, _ = outlier_correspondences(300, 0.0)
        model = DHVRModel(CoordEncoder(), seeded(HoughRefiner), config=DHVRConfig(num_trial=2000))
        res = model(src, src.clone())
        target, dist = model.hough_target(res, torch.eye(4, dtype=torch.float64))
        assert target is not None and dist < 1.5
        far = torch.eye(4, dtype=torch.float64)
        far[:3, 3] = 1.0  # 50 bins away from every vote
        assert model.hough_target(res, far)[0] is None
        skipped = model.primary_loss(src, src, res, far)
        assert float(skipped.detach()) == 0.0 and skipped.requires_grad
        assert float(model.primary_loss(src, src, res, torch.eye(4, dtype=torch.float64)).detach()) > 0

    def test_balanced_bin_loss_weighs_the_positive_as_all_negatives_together(self):
        src, _, _, _, _ = outlier_correspondences(300, 0.0)
        model = DHVRModel(CoordEncoder(), seeded(HoughRefiner), config=DHVRConfig(num_trial=2000))
        res = model(src, src.clone())
        eye = torch.eye(4, dtype=torch.float64)
        target, _ = model.hough_target(res, eye)
        logits = res.extras["bin_logits"]
        labels = torch.zeros_like(logits)
        labels[target] = 1.0
        expected = torch.nn.functional.binary_cross_entropy_with_logits(
            logits, labels, pos_weight=torch.tensor(float(logits.numel() - 1)))
        balanced = DHVRModel(CoordEncoder(), model.refiner, config=DHVRConfig(num_trial=2000, bin_pos_weight="balanced"))
        assert torch.allclose(balanced.primary_loss(src, src, res, eye), expected)
        assert logits.numel() > 2 and not torch.allclose(model.primary_loss(src, src, res, eye), expected)
        half = DHVRModel(CoordEncoder(), model.refiner, config=DHVRConfig(num_trial=2000, bin_pos_weight=0.5))
        assert torch.allclose(half.primary_loss(src, src, res, eye), torch.nn.functional.binary_cross_entropy_with_logits(
            logits, labels, pos_weight=torch.tensor(0.5)))  # a numeric weight is used as given
        for bad in ("equal", 0.0):
            with pytest.raises(ValueError, match="bin_pos_weight must be positive or 'balanced'"):
                DHVRConfig(bin_pos_weight=bad)

    def test_float64(self):
        src, _, _, _, _ = outlier_correspondences(200, 0.0, dtype=torch.float64)
        model = DHVRModel(CoordEncoder(), seeded(HoughRefiner), config=DHVRConfig(num_trial=1000)).double()
        assert model(src, src.clone()).transform.dtype == torch.float64

    def test_parameter_groups(self):
        groups = DHVRModel(CoordEncoder()).parameter_groups()
        assert groups["shared"] == ["encoder.scale"]
        assert groups["primary"] and all(n.startswith("refiner.") for n in groups["primary"])

    def test_exceptions(self):
        with pytest.raises(TypeError, match="encoder"):
            DHVRModel(lambda x: x)
        with pytest.raises(ValueError, match="voxel_size"):
            DHVRModel(CoordEncoder(), voxel_size=-1.0)
        with pytest.raises(InsufficientPointsError, match="voxel"):
            DHVRModel(CoordEncoder())(torch.zeros(10, 3), torch.zeros(10, 3))


class TestTransformToParams:
    def test_layout(self):
        aa = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3] = axis_angle_to_matrix(aa)
        T[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
        assert torch.allclose(transform_to_params(T), torch.tensor([0.1, -0.2, 0.3, 1, 2, 3], dtype=torch.float64))
