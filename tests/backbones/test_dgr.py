"""Specification of the DGR-style backbone (pcr_tta.backbones.dgr)."""

from __future__ import annotations

import pytest
import torch
from helpers import CoordEncoder, seeded
from torch import nn

from pcr_tta.backbones.dgr import (
    DGRConfig,
    DGRInlierNet,
    DGRModel,
    FPFHEncoder,
    correspondence_coordinates,
    icp_point_to_point,
    knn_graph,
    ransac_on_correspondences,
    rotation_error_rad,
)
from pcr_tta.geometry import InsufficientPointsError, apply_transform, pairwise_distances, random_transform
from pcr_tta.metrics import rotation_error, translation_error


class PointMLP(nn.Module):
    """Tiny encoder for tests: per-point MLP on the coordinates."""

    def __init__(self, out: int = 8) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, out))

    def forward(self, x):
        return self.net(x)




class ConstantLogits(nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = nn.Parameter(torch.tensor(value))

    def forward(self, coords):
        return self.value.expand(coords.shape[0]).to(coords.dtype)




def make_pair(n=300, seed=0, dtype=torch.float32, max_angle=30.0):
    g = torch.Generator().manual_seed(seed)
    src = (torch.rand(n, 3, generator=g) * 1.5).to(dtype)
    T = random_transform(g, max_angle_deg=max_angle, max_translation=0.3, dtype=dtype)
    return src, apply_transform(T, src), T


class TestKnnGraph:
    def test_includes_self_and_shape(self):
        x = torch.randn(50, 6, generator=torch.Generator().manual_seed(0))
        idx = knn_graph(x, 5)
        assert idx.shape == (50, 5)
        assert torch.equal(idx[:, 0], torch.arange(50))

    def test_k_capped_by_rows(self):
        assert knn_graph(torch.randn(3, 6), 10).shape == (3, 3)

    def test_bad_k(self):
        with pytest.raises(ValueError, match="k must be"):
            knn_graph(torch.randn(4, 6), 0)

    @pytest.mark.parametrize(
        ("low", "high", "dtype"),
        [(-3, 3, torch.float32),  # dense lattice: ties at almost every rank
         (-830, 830, torch.float32),  # just inside the exact matrix-product range (4 * 6 * 830² < 2**24)
         (-900, 900, torch.float32),  # just outside it: the exact-difference path
         (-3, 3, torch.float64)],
    )
    def test_lattice_rows_get_the_neighbours_of_exact_distances_ties_included(self, low, high, dtype):
        """Integer rows (Hough bins) go through the matrix-product form; it must rank exactly as the distances."""
        x = torch.randint(low, high, (700, 6), generator=torch.Generator().manual_seed(1)).to(dtype)
        x = torch.cat([x, torch.full((1, 6), float(high - 1), dtype=dtype)])  # the extreme value is present
        reference = pairwise_distances(x, x).topk(16, dim=1, largest=False).indices
        assert torch.equal(knn_graph(x, 16, chunk=128), reference)

    def test_non_integer_rows_use_exact_differences(self):
        x = torch.randint(-3, 3, (300, 6), generator=torch.Generator().manual_seed(2)).float() + 0.5e-3
        reference = pairwise_distances(x, x).topk(8, dim=1, largest=False).indices
        assert torch.equal(knn_graph(x, 8), reference)


class TestCorrespondenceCoordinates:
    def test_centred_in_voxels(self):
        src, tgt, _ = make_pair(20)
        corr = torch.stack([torch.arange(20), torch.arange(20)], 1)
        c = correspondence_coordinates(src, tgt, corr, 0.05)
        assert c.shape == (20, 6)
        assert torch.allclose(c.mean(0), torch.zeros(6), atol=1e-4)
        assert torch.allclose(c[1, :3] - c[0, :3], (src[1] - src[0]) / 0.05, atol=1e-4)

    def test_bad_voxel(self):
        with pytest.raises(ValueError, match="voxel_size"):
            correspondence_coordinates(torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3, 2, dtype=torch.long), 0.0)


class TestDGRInlierNet:
    def test_shape_and_float64(self):
        net = DGRInlierNet().double()
        out = net(torch.randn(40, 6, dtype=torch.float64))
        assert out.shape == (40,) and out.dtype == torch.float64

    def test_rejects_wrong_width(self):
        with pytest.raises(ValueError, match=r"\(K, 6\)"):
            DGRInlierNet()(torch.randn(10, 5))

    def test_rejects_single_row(self):
        with pytest.raises(ValueError, match="at least 2"):
            DGRInlierNet()(torch.randn(1, 6))

    def test_bad_hyperparameters(self):
        with pytest.raises(ValueError):
            DGRInlierNet(k=1)

    def test_second_order_gradient(self):
        net = seeded(lambda: DGRInlierNet(channels=8, num_layers=2, k=6).double())
        coords = torch.randn(30, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        params = list(net.parameters())
        loss = torch.sigmoid(net(coords)).pow(2).sum()
        grads = torch.autograd.grad(loss, params, create_graph=True)
        second = torch.autograd.grad(sum((g * g).sum() for g in grads), params, allow_unused=True)
        assert any(s is not None and bool(s.abs().sum() > 0) for s in second)

    def test_learns_to_separate_inliers(self):
        # 150 correspondences on a rigid motion, 150 random: a few Adam steps must rank inliers above outliers.
        g = torch.Generator().manual_seed(0)
        src, tgt, T = make_pair(150, seed=3)
        out_s, out_t = torch.rand(150, 3, generator=g) * 1.5, torch.rand(150, 3, generator=g) * 1.5
        s, t = torch.cat([src, out_s]), torch.cat([tgt, out_t])
        corr = torch.stack([torch.arange(300), torch.arange(300)], 1)
        labels = torch.cat([torch.ones(150), torch.zeros(150)])
        coords = correspondence_coordinates(s, t, corr, 0.05)
        net = seeded(lambda: DGRInlierNet(channels=16, num_layers=2, k=8))
        opt = torch.optim.Adam(net.parameters(), lr=1e-2)
        for _ in range(30):
            loss = nn.functional.binary_cross_entropy_with_logits(net(coords), labels)
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        logits = net(coords).detach()
        assert float((logits[:150] > logits[150:].max()).float().mean()) > 0.8


class TestDGRConfig:
    @pytest.mark.parametrize("field,value", [("weight_threshold", 1.0), ("min_weight_sum", -1.0), ("ransac_n", 2),
                                             ("label_multiplier", 0.0)])
    def test_rejects_bad_values(self, field, value):
        with pytest.raises(ValueError, match=field):
            DGRConfig(**{field: value})


class TestDGRModel:
    def test_smoke_procrustes_path(self):
        src, tgt, T = make_pair()
        model = DGRModel(CoordEncoder(), ConstantLogits(3.0), voxel_size=0.05, config=DGRConfig(min_weight_sum=5))
        # Identity motion so coordinate features match perfectly.
        res = model(src, src.clone())
        assert res.extras["solver"] == "procrustes"
        assert res.transform.shape == (4, 4) and res.transform.dtype == torch.float32
        assert float(rotation_error(res.transform.detach(), torch.eye(4))) < 1e-2
        assert res.correspondences.shape[1] == 2 and res.inlier_logits.shape == (res.correspondences.shape[0],)

    def test_one_way_matching_keeps_every_source_point(self):
        src, tgt, _ = make_pair()
        model = DGRModel(PointMLP(), voxel_size=0.05, config=DGRConfig(min_weight_sum=0))
        res = model(src, tgt)
        assert res.correspondences.shape[0] == res.source_points.shape[0]

    def test_weights_below_threshold_are_zeroed(self):
        model = DGRModel(PointMLP(), voxel_size=0.05)
        logits = torch.logit(torch.tensor([0.01, 0.049, 0.05, 0.5, 0.9]))
        w = model.prune_weights(logits)
        assert torch.equal(w[:2], torch.zeros(2))
        assert torch.allclose(w[2:], torch.tensor([0.05, 0.5, 0.9]), atol=1e-6)

    def test_weight_sum_threshold_follows_dgr(self):
        model = DGRModel(PointMLP())
        assert model.weight_sum_threshold(1000) == 200.0
        assert model.weight_sum_threshold(10000) == 500.0

    def test_guard_triggers_safeguard_on_few_inliers(self):
        src, tgt, T = make_pair(300, seed=1, max_angle=60.0)
        # Low weights everywhere: sum(w) ~ 0.27 K < 200, so DGR's guard must hand over to RANSAC.
        cfg = DGRConfig(ransac_max_iteration=2000)
        model = DGRModel(CoordEncoder(), ConstantLogits(-1.0), voxel_size=0.05, config=cfg)
        corr_model = DGRModel(CoordEncoder(), ConstantLogits(-1.0), voxel_size=0.05)
        src_d = model.preprocess(src)
        corr = torch.stack([torch.arange(src_d.shape[0])] * 2, 1)
        T_rs, fitness = corr_model.safeguard(src_d, apply_transform(T, src_d), corr)
        assert fitness > 0.9
        assert float(rotation_error(T_rs, T)) < 1.0 and float(translation_error(T_rs, T)) < 0.02
        res = model.eval()(src, tgt)
        assert res.extras["solver"] == "safeguard_ransac"
        assert res.extras["weight_sum"] < res.extras["weight_sum_threshold"]
        assert not res.transform.requires_grad

    def test_training_never_runs_the_safeguard(self, monkeypatch):
        # Upstream's trainer has no RANSAC: in training the guard's failure leaves the (constant-free) fallback.
        src, tgt, _ = make_pair(300, seed=1, max_angle=60.0)
        model = DGRModel(CoordEncoder(), ConstantLogits(-1.0), voxel_size=0.05)

        def no_ransac(*args, **kwargs):
            raise AssertionError("safeguard RANSAC ran in training mode")

        monkeypatch.setattr(model, "safeguard", no_ransac)
        res = model.train()(src, tgt)
        assert res.extras["solver"] == "procrustes_fallback"
        assert res.extras["weight_sum"] < res.extras["weight_sum_threshold"]

    def test_guard_passes_with_small_cloud_threshold(self):
        src, tgt, _ = make_pair()
        model = DGRModel(CoordEncoder(), ConstantLogits(-1.0), config=DGRConfig(min_weight_sum=10, min_weight_ratio=0))
        assert model(src, src.clone()).extras["solver"] == "procrustes"

    def test_no_safeguard_falls_back_to_procrustes(self):
        src, _, _ = make_pair()
        model = DGRModel(CoordEncoder(), ConstantLogits(-1.0), config=DGRConfig(safeguard=False))
        assert model(src, src.clone()).extras["solver"] == "procrustes_fallback"

    def test_primary_loss_backpropagates_to_inlier_net(self):
        src, tgt, T = make_pair()
        model = DGRModel(PointMLP(), DGRInlierNet(channels=8, num_layers=1, k=6), config=DGRConfig(min_weight_sum=0))
        res = model(src, tgt)
        loss = model.primary_loss(src, tgt, res, T.double())
        loss.backward()
        assert loss.ndim == 0 and torch.isfinite(loss)
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.inlier_net.parameters())
        # One-way NN matching is index-only: the encoder gets no gradient from the registration path (as in DGR).
        assert all(p.grad is None for p in model.encoder.parameters())

    def test_primary_loss_adds_pose_terms_only_for_procrustes(self):
        src, tgt, T = make_pair()
        far = torch.eye(4)
        far[:3, 3] = 5.0
        model = DGRModel(CoordEncoder(), ConstantLogits(3.0), config=DGRConfig(min_weight_sum=0))
        res = model(src, src.clone())
        bce_only = nn.functional.binary_cross_entropy_with_logits(
            res.inlier_logits, torch.zeros_like(res.inlier_logits))
        loss = model.primary_loss(src, src, res, far)
        assert float(loss.detach()) > float(bce_only.detach()) + 5.0  # translation error of ~8.7 m is included
        res.extras["solver"] = "safeguard_ransac"
        assert float(model.primary_loss(src, src, res, far).detach()) == pytest.approx(float(bce_only.detach()), rel=1e-5)

    def test_second_order_gradient_through_procrustes(self):
        src, tgt, T = make_pair(120, dtype=torch.float64)
        model = seeded(lambda: DGRModel(CoordEncoder(), DGRInlierNet(channels=8, num_layers=1, k=6),
                                        config=DGRConfig(min_weight_sum=0)).double())
        res = model(src, src.clone())
        assert res.extras["solver"] == "procrustes"
        loss = model.primary_loss(src, src, res, T)
        params = list(model.inlier_net.parameters())
        grads = torch.autograd.grad(loss, params, create_graph=True)
        second = torch.autograd.grad(sum((g * g).sum() for g in grads), params, allow_unused=True)
        assert any(s is not None and bool(torch.isfinite(s).all()) and bool(s.abs().sum() > 0) for s in second)

    def test_icp_refine_outside_graph(self):
        src, _, _ = make_pair()
        model = DGRModel(CoordEncoder(), ConstantLogits(3.0), config=DGRConfig(min_weight_sum=0))
        res = model(src, src.clone())
        perturbed = res.transform.detach().clone()
        perturbed[:3, 3] += 0.02
        res.transform = perturbed
        refined = model.refine(res)
        assert refined.extras["icp_refined"] and not refined.transform.requires_grad
        assert float(translation_error(refined.transform, torch.eye(4))) < 0.005
        assert torch.equal(refined.extras["transform_before_icp"], perturbed)

    def test_icp_flag_only_in_eval_mode(self):
        src, _, _ = make_pair()
        model = DGRModel(CoordEncoder(), ConstantLogits(3.0), config=DGRConfig(min_weight_sum=0, icp_refine=True))
        assert "icp_refined" not in model.train()(src, src.clone()).extras
        assert model.eval()(src, src.clone()).extras["icp_refined"]

    def test_float64(self):
        src, _, _ = make_pair(dtype=torch.float64)
        model = DGRModel(CoordEncoder(), ConstantLogits(3.0), config=DGRConfig(min_weight_sum=0)).double()
        assert model(src, src.clone()).transform.dtype == torch.float64

    def test_exceptions(self):
        with pytest.raises(TypeError, match="encoder"):
            DGRModel(lambda x: x)
        with pytest.raises(ValueError, match="voxel_size"):
            DGRModel(PointMLP(), voxel_size=0)
        model = DGRModel(PointMLP())
        with pytest.raises(ValueError, match="source"):
            model(torch.zeros(10, 2), torch.zeros(10, 3))
        with pytest.raises(InsufficientPointsError, match="voxel"):
            model(torch.zeros(10, 3), torch.zeros(10, 3))  # everything lands in one voxel

    def test_bad_encoder_output(self):
        class Bad(nn.Module):
            def forward(self, x):
                return x[:-1]

        src, _, _ = make_pair()
        with pytest.raises(ValueError, match="encoder must return"):
            DGRModel(Bad())(src, src)

    def test_parameter_groups(self):
        groups = DGRModel(PointMLP()).parameter_groups()
        assert groups["shared"] and all(n.startswith("encoder.") for n in groups["shared"])
        assert groups["primary"] and all(n.startswith("inlier_net.") for n in groups["primary"])


class TestRansacOnCorrespondences:
    def test_too_few(self):
        with pytest.raises(InsufficientPointsError, match="ransac_n"):
            ransac_on_correspondences(torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3, 2, dtype=torch.long), 0.1)


class TestIcpPointToPoint:
    def test_rejects_bad_init(self):
        with pytest.raises(ValueError, match="T_init"):
            icp_point_to_point(torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(4, 4), 0.1)


class TestRotationErrorRad:
    def test_value_and_gradient(self):
        from pcr_tta.geometry import axis_angle_to_matrix, make_transform

        aa = torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64, requires_grad=True)
        T = make_transform(axis_angle_to_matrix(aa), torch.zeros(3, dtype=torch.float64))
        err = rotation_error_rad(T, torch.eye(4, dtype=torch.float64))
        assert float(err.detach()) == pytest.approx(0.3, abs=1e-6)
        err.backward()
        assert torch.isfinite(aa.grad).all()


class TestFPFHEncoder:
    def test_shape_and_identity_projection(self):
        src, _, _ = make_pair(200)
        enc = FPFHEncoder(voxel_size=0.1)
        f = enc(src)
        assert f.shape == (200, 33)
        assert torch.allclose(f.norm(dim=1)[f.norm(dim=1) > 0], torch.ones(1), atol=1e-4)

    def test_matches_under_rigid_motion(self):
        # FPFH is rotation invariant up to the arbitrary sign of estimated normals: most NN matches are exact.
        src, tgt, _ = make_pair(200)
        enc = FPFHEncoder(voxel_size=0.1)
        nn_idx = torch.cdist(enc(src), enc(tgt)).argmin(dim=1)
        assert float((nn_idx == torch.arange(200)).float().mean()) > 0.5

    def test_bad_voxel(self):
        with pytest.raises(ValueError, match="voxel_size"):
            FPFHEncoder(voxel_size=-1)
