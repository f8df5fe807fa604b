"""Specification of the native PointDSC (pcr_tta.backbones.pointdsc) and its protocol wrapper PointDSCModel."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from pcr_tta.backbones.pointdsc import (
    NonLocalBlock,
    PointDSC,
    PointDSCModel,
    make_corr_pos,
    pointdsc_loss,
    power_iteration,
    spatial_compatibility,
    spectral_matching,
)
from pcr_tta.geometry import InsufficientPointsError, apply_transform, pairwise_distances, random_transform
from pcr_tta.metrics import rotation_error, translation_error
from pcr_tta.protocol import RegistrationModel
from pcr_tta.types import RegistrationResult


# ------------------------------------------------------------------------------------------------ fixtures
def synthetic_correspondences(n=200, inlier_ratio=0.5, noise=0.005, seed=0, dtype=torch.float32):
    """Correspondences over a 2 m cube: the first ``inlier_ratio * n`` follow T, the rest are random."""
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(n, 3, generator=g, dtype=torch.float64) * 2.0
    T = random_transform(g, dtype=torch.float64)
    tgt = apply_transform(T, src) + noise * torch.randn(n, 3, generator=g, dtype=torch.float64)
    n_in = int(n * inlier_ratio)
    tgt[n_in:] = torch.rand(n - n_in, 3, generator=g, dtype=torch.float64) * 2.0 + T[:3, 3]
    return src.to(dtype), tgt.to(dtype), T, n_in


def batch(src, tgt):
    return {"corr_pos": make_corr_pos(src, tgt)[None], "src_keypts": src[None], "tgt_keypts": tgt[None]}


class KnnDistanceEncoder(nn.Module):
    """Rigid-motion-invariant toy descriptor: an MLP over the sorted distances to the k nearest neighbours."""

    def __init__(self, k: int = 8, channels: int = 16) -> None:
        super().__init__()
        self.k = k
        self.mlp = nn.Sequential(nn.Linear(k, 32), nn.ReLU(), nn.Linear(32, channels))
        g = gen(123)
        with torch.no_grad():
            for p in self.mlp.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)

    def forward(self, points):
        d = torch.cdist(points, points).topk(self.k + 1, largest=False).values[:, 1:]
        return self.mlp(d / 0.1)


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def small_pointdsc(**kw):
    kw.setdefault("num_layers", 2)
    kw.setdefault("num_channels", 32)
    kw.setdefault("generator", gen())
    return PointDSC(**kw)


# ------------------------------------------------------------------------------------------ pure functions
class TestSpatialCompatibility:
    def test_inliers_fully_compatible_outliers_not(self):
        src, tgt, _, n_in = synthetic_correspondences(60, noise=0.0, dtype=torch.float64)
        C = spatial_compatibility(src[None], tgt[None], 0.10)[0]
        assert C.shape == (60, 60)
        assert torch.allclose(C[:n_in, :n_in], torch.ones(n_in, n_in, dtype=torch.float64), atol=1e-9)
        assert C[:n_in, n_in:].mean() < 0.2
        assert bool((C >= 0).all()) and bool((C <= 1).all())

    def test_length_mismatch_at_sigma_is_zero(self):
        s = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
        t = torch.tensor([[[0.0, 0, 0], [1.1, 0, 0]]])
        C = spatial_compatibility(s, t, 0.10)
        assert C[0, 0, 1].item() == pytest.approx(0.0, abs=1e-5)
        C = spatial_compatibility(s, t, 0.20)
        assert C[0, 0, 1].item() == pytest.approx(1 - 0.25, abs=1e-5)

    def test_precomputed_source_distances_give_the_same_block_and_stay_unchanged(self):
        src, tgt, _, _ = synthetic_correspondences(40, noise=0.01)
        src_dist = pairwise_distances(src[None], src[None])
        kept = src_dist.clone()
        C = spatial_compatibility(src[None], tgt[None], 0.10, src_dist=src_dist)
        assert torch.equal(C, spatial_compatibility(src[None], tgt[None], 0.10))
        assert torch.equal(src_dist, kept)
        with pytest.raises(ValueError, match="src_dist"):
            spatial_compatibility(src[None], tgt[None], 0.10, src_dist=src_dist[:, :-1])


class TestPowerIteration:
    def test_matches_eigh_leading_vector(self):
        g = torch.Generator().manual_seed(1)
        A = torch.rand(3, 20, 20, generator=g, dtype=torch.float64)
        A = A + A.transpose(1, 2)
        v = power_iteration(A, num_iterations=200)
        ref = torch.linalg.eigh(A).eigenvectors[..., -1].abs()
        assert torch.allclose(v, ref, atol=1e-5)


class TestSpectralMatching:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_recovers_inlier_set_with_half_outliers(self, dtype):
        src, tgt, _, n_in = synthetic_correspondences(300, inlier_ratio=0.5, dtype=dtype)
        w = spectral_matching(src, tgt, sigma_d=0.10)
        assert w.dtype == dtype and w.shape == (300,)
        assert set(w.topk(n_in).indices.tolist()) == set(range(n_in))
        assert w.sum().item() == pytest.approx(1.0, abs=1e-4)

    def test_feature_similarity_can_veto(self):
        src, tgt, _, n_in = synthetic_correspondences(40, inlier_ratio=1.0)
        gamma = torch.ones(40, 40)
        gamma[:, :20] = 0.0
        gamma[:20, :] = 0.0
        w = spectral_matching(src, tgt, feature_similarity=gamma)
        assert float(w[:20].max()) < 1e-3 < float(w[20:].min())

    def test_shape_mismatch(self):
        with pytest.raises(ValueError, match="src_keypts and tgt_keypts"):
            spectral_matching(torch.zeros(5, 3), torch.zeros(6, 3))


class TestMakeCorrPos:
    def test_mean_centred_six_channels(self):
        src, tgt, _, _ = synthetic_correspondences(30)
        p = make_corr_pos(src, tgt)
        assert p.shape == (30, 6)
        assert torch.allclose(p.mean(0), torch.zeros(6), atol=1e-5)
        assert torch.allclose(p[:, :3], src - src.mean(0))


class TestPointDSCLoss:
    def test_near_zero_for_perfect_prediction_and_larger_for_wrong(self):
        labels = torch.tensor([1.0, 1.0, 0.0, 1.0, 0.0])
        gt_M = (labels[:, None] * labels[None]) * (1 - torch.eye(5))
        good = pointdsc_loss(40 * (2 * labels - 1), gt_M, labels)
        bad = pointdsc_loss(-40 * (2 * labels - 1), 1 - gt_M, labels)
        assert good.item() < 1e-6
        assert bad.item() > 10

    def test_balanced_and_batched(self):
        g = torch.Generator().manual_seed(0)
        logits, M = torch.randn(2, 6, generator=g), torch.rand(2, 6, 6, generator=g)
        labels = (torch.rand(2, 6, generator=g) > 0.7).float()
        a, b = pointdsc_loss(logits, M, labels), pointdsc_loss(logits, M, labels, balanced=True)
        assert a.dim() == 0 and torch.isfinite(b) and not torch.isclose(a, b)

    @pytest.mark.parametrize("balanced", [False, True])
    def test_matches_official_loss_formulas(self, balanced):
        # libs/loss.py (b009d53): ClassificationLoss + SpectralMatchingLoss, weights 1 and 1 in the release.
        g = gen(9)
        logits, M = torch.randn(3, 12, generator=g, dtype=torch.float64), torch.rand(3, 12, 12, generator=g, dtype=torch.float64)
        labels = (torch.rand(3, 12, generator=g) > 0.6).double()
        labels[2] = 0  # an item without inliers: the balanced denominators must not blow up
        pos = torch.relu(labels.sum() - 1) + 1
        neg = torch.relu((1 - labels).sum() - 1) + 1
        bce = nn.functional.binary_cross_entropy_with_logits(logits, labels, pos_weight=neg / pos if balanced else None)
        gt_M = ((labels[:, None, :] + labels[:, :, None]) == 2).double()
        gt_M = gt_M * (1 - torch.eye(12, dtype=torch.float64))
        if balanced:
            p = ((M - 1) ** 2 * gt_M).sum((1, 2)) / (torch.relu(gt_M.sum((1, 2)) - 1) + 1)
            n = (M**2 * (1 - gt_M)).sum((1, 2)) / (torch.relu((1 - gt_M).sum((1, 2)) - 1) + 1)
            sm = (0.5 * p + 0.5 * n).mean()
        else:
            sm = ((M - gt_M) ** 2).mean()
        got = pointdsc_loss(logits, M, labels, balanced=balanced)
        assert torch.allclose(got, bce + sm, atol=1e-12, rtol=0)

    def test_shape_errors(self):
        with pytest.raises(ValueError, match="M must have shape"):
            pointdsc_loss(torch.zeros(5), torch.zeros(4, 4), torch.zeros(5))
        with pytest.raises(ValueError, match="labels must have the shape"):
            pointdsc_loss(torch.zeros(5), torch.zeros(5, 5), torch.zeros(4))


# --------------------------------------------------------------------------------------------- modules
class TestNonLocalBlock:
    def test_residual_shape_and_attention_mask(self):
        block = NonLocalBlock(16).eval()  # weights from the global RNG: the property holds for any
        feat = torch.randn(2, 16, 10, generator=torch.Generator().manual_seed(0))
        out = block(feat, torch.ones(2, 10, 10))
        assert out.shape == (2, 16, 10)
        # Zero compatibility gives uniform attention: every correspondence receives the same message.
        out0 = block(feat, torch.zeros(2, 10, 10)) - feat
        assert torch.allclose(out0, out0[..., :1].expand_as(out0), atol=1e-5)


class TestOfficialKeys:
    """Key names and shapes follow the official models/PointDSC.py, so released state_dicts load strictly."""

    def test_one_layer_key_set(self):
        sd = PointDSC(num_layers=1).state_dict()
        bn = ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]
        expected = {"sigma", "sigma_spat", "encoder.layer0.weight", "encoder.layer0.bias"}
        expected |= {f"encoder.blocks.PointCN_layer_0.0.{p}" for p in ("weight", "bias")}
        expected |= {f"encoder.blocks.PointCN_layer_0.1.{p}" for p in bn}
        nl = "encoder.blocks.NonLocal_layer_0"
        for i in (0, 3, 6):
            expected |= {f"{nl}.fc_message.{i}.weight", f"{nl}.fc_message.{i}.bias"}
        for i in (1, 4):
            expected |= {f"{nl}.fc_message.{i}.{p}" for p in bn}
        for q in "qkv":
            expected |= {f"{nl}.projection_{q}.weight", f"{nl}.projection_{q}.bias"}
        for i in (0, 2, 4):
            expected |= {f"classification.{i}.weight", f"classification.{i}.bias"}
        assert set(sd) == expected

    def test_release_shapes(self):
        sd = PointDSC().state_dict()
        assert sum(k.endswith("PointCN_layer_11.0.weight") for k in sd) == 1
        assert "encoder.blocks.PointCN_layer_12.0.weight" not in sd
        assert sd["encoder.layer0.weight"].shape == (128, 6, 1)
        assert sd["encoder.blocks.NonLocal_layer_3.fc_message.0.weight"].shape == (64, 128, 1)
        assert sd["classification.4.weight"].shape == (1, 32, 1)
        assert sd["sigma"].tolist() == [1.0] and sd["sigma_spat"].tolist() == pytest.approx([0.10])
        assert not PointDSC().sigma_spat.requires_grad


class TestPointDSC:
    def test_training_mode_outputs(self):
        src, tgt, _, _ = synthetic_correspondences(80)
        out = small_pointdsc().train()(batch(src, tgt))
        assert out["final_trans"].shape == (1, 4, 4)
        assert out["final_labels"].shape == (1, 80) and out["final_labels"].requires_grad
        assert out["M"].shape == (1, 80, 80)
        assert torch.equal(out["final_labels"], out["confidence"])
        assert torch.all(out["M"].diagonal(dim1=1, dim2=2) == 0)

    def test_testing_mode_outputs(self):
        src, tgt, _, _ = synthetic_correspondences(80)
        out = small_pointdsc().train()({**batch(src, tgt), "testing": True})
        assert out["M"] is None
        assert set(out["final_labels"].unique().tolist()) <= {0.0, 1.0}
        assert out["seeds"].shape == (1, 8)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_recovers_transform_with_half_outliers(self, dtype):
        src, tgt, T, n_in = synthetic_correspondences(300, inlier_ratio=0.5, dtype=dtype)
        model = PointDSC(generator=gen()).to(dtype).train()  # untrained: BatchNorm on batch statistics
        with torch.no_grad():
            out = model({**batch(src, tgt), "testing": True})
        assert out["final_trans"].dtype == dtype
        T_est = out["final_trans"][0]
        assert rotation_error(T_est, T).item() < 1.0
        assert translation_error(T_est, T).item() < 0.02
        labels = out["final_labels"][0]
        assert labels[:n_in].mean() > 0.95 and labels[n_in:].mean() < 0.1

    def test_batched(self):
        a, b = synthetic_correspondences(100, seed=1), synthetic_correspondences(100, seed=2)
        data = {k: torch.cat([batch(a[0], a[1])[k], batch(b[0], b[1])[k]]) for k in ("corr_pos", "src_keypts", "tgt_keypts")}
        out = small_pointdsc().train()({**data, "testing": True})
        for i, (_, _, T, _) in enumerate((a, b)):
            assert rotation_error(out["final_trans"][i], T).item() < 1.0

    def test_gradgrad_through_confidence(self):
        g = torch.Generator().manual_seed(3)
        src, tgt, _, _ = synthetic_correspondences(10, dtype=torch.float64)
        model = PointDSC(num_layers=1, num_channels=8, generator=gen()).double().train()
        corr_pos = make_corr_pos(src, tgt)[None].detach().requires_grad_(True)
        noise = torch.randn(10, 6, generator=g, dtype=torch.float64) * 0.1

        def confidence(p):
            data = {"corr_pos": p + noise, "src_keypts": src[None], "tgt_keypts": tgt[None]}
            return model(data)["final_labels"]

        assert torch.autograd.gradgradcheck(confidence, (corr_pos,), atol=1e-5)
        # Second order with respect to the parameters too (the MAML / TTA case).
        loss = (confidence(corr_pos) ** 2).sum()
        # sigma only enters M and the hypotheses, not the confidence.
        params = [p for n, p in model.named_parameters() if p.requires_grad and n != "sigma"]
        grads = torch.autograd.grad(loss, params, create_graph=True)
        gg = torch.autograd.grad(sum((gr**2).sum() for gr in grads), params, allow_unused=True)
        assert any(x is not None and x.abs().sum() > 0 for x in gg)

    def test_memory_cap(self):
        src, tgt, _, _ = synthetic_correspondences(50)
        with pytest.raises(ValueError, match="max_correspondences=40.*O\\(N²\\)"):
            small_pointdsc(max_correspondences=40)(batch(src, tgt))
        small_pointdsc(max_correspondences=50)(batch(src, tgt))

    def test_input_errors(self):
        src, tgt, _, _ = synthetic_correspondences(20)
        model = small_pointdsc()
        with pytest.raises(ValueError, match="testing=False"):
            model({**batch(src, tgt), "testing": False})
        with pytest.raises(ValueError, match="lacks \\['corr_pos'\\]"):
            model({"src_keypts": src[None], "tgt_keypts": tgt[None]})
        with pytest.raises(TypeError, match="takes a dict"):
            model(src)
        with pytest.raises(ValueError, match="corr_pos must have shape"):
            model({**batch(src, tgt), "corr_pos": torch.zeros(1, 20, 3)})
        with pytest.raises(TypeError, match="float64.*model.double"):
            model(batch(src.double(), tgt.double()))
        with pytest.raises(InsufficientPointsError):
            model(batch(src[:2], tgt[:2]))
        bad = src.clone()
        bad[0, 0] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            model(batch(bad, tgt))

    def test_constructor_errors(self):
        with pytest.raises(ValueError, match="ratio"):
            PointDSC(ratio=0)
        with pytest.raises(ValueError, match="sigma_d"):
            PointDSC(sigma_d=-1)


class TestPickSeeds:
    def test_nms_ranks_by_score_times_local_max_as_officially(self):
        # Two clusters 1 m apart; in each, the best score is the local maximum and its neighbours are suppressed.
        pts = torch.tensor([[0.0, 0, 0], [0.02, 0, 0], [0.04, 0, 0], [1.0, 0, 0], [1.02, 0, 0]])
        scores = torch.tensor([[0.2, 0.9, 0.5, -0.5, -0.1]])
        seeds = small_pointdsc().pick_seeds(torch.cdist(pts, pts)[None], scores, radius=0.1, max_num=5)
        # Official ranking score * is_local_max = [0, 0.9, 0, 0, -0.1]: the positive maximum, then the suppressed
        # entries (rank 0, by index), then the negative maximum last.
        assert seeds[0].tolist() == [1, 0, 2, 3, 4]
        assert small_pointdsc().pick_seeds(torch.cdist(pts, pts)[None], scores, 0.1, max_num=2)[0].tolist() == [1, 0]

    def test_nms_batched_items_independent(self):
        pts = torch.rand(2, 30, 3, generator=gen(4))
        scores = torch.randn(2, 30, generator=gen(5))
        model = small_pointdsc()
        both = model.pick_seeds(torch.cdist(pts, pts), scores, 0.3, 6)
        for i in range(2):
            one = model.pick_seeds(torch.cdist(pts[i : i + 1], pts[i : i + 1]), scores[i : i + 1], 0.3, 6)
            assert torch.equal(both[i], one[0])


class TestPostRefinement:
    def test_improves_perturbed_transform(self):
        src, tgt, T, _ = synthetic_correspondences(200, inlier_ratio=0.6, noise=0.002, dtype=torch.float64)
        model = PointDSC(generator=gen()).double()
        dT = random_transform(torch.Generator().manual_seed(5), max_angle_deg=1.0, max_translation=0.02, dtype=torch.float64)
        T0 = (dT @ T)[None]
        refined = model.post_refinement(T0, src[None], tgt[None])[0]
        assert rotation_error(refined, T) < 0.3 * rotation_error(T0[0], T)
        assert translation_error(refined, T).item() < 0.005


# ------------------------------------------------------------------------------------------- the model
def model_and_pair(n=250, seed=0, **kw):
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(n, 3, generator=g) * 2.0
    T = random_transform(g, dtype=torch.float64)
    tgt = apply_transform(T.float(), src)
    model = PointDSCModel(KnnDistanceEncoder(), small_pointdsc(), voxel_size=0.005, **kw).train()
    return model, src, tgt, T


class TestPointDSCModel:
    def test_forward_recovers_transform(self):
        model, src, tgt, T = model_and_pair()
        result = model(src, tgt)
        assert isinstance(model, RegistrationModel) and isinstance(result, RegistrationResult)
        assert result.transform.shape == (4, 4)
        assert rotation_error(result.transform, T).item() < 1.0
        assert translation_error(result.transform, T).item() < 0.02
        K = result.correspondences.shape[0]
        assert result.inlier_logits.shape == (K,) and result.inlier_logits.requires_grad
        assert result.extras["corr_features"].shape == (K, 32)

    def test_register_given_correspondences_with_outliers(self):
        src, tgt, T, n_in = synthetic_correspondences(300, inlier_ratio=0.5)
        model = PointDSCModel(KnnDistanceEncoder(), PointDSC(generator=gen())).train()
        corr = torch.arange(300)[:, None].repeat(1, 2)
        result = model.register_correspondences(src, tgt, corr)
        assert rotation_error(result.transform, T).item() < 1.0
        assert translation_error(result.transform, T).item() < 0.02
        assert result.extras["final_labels"][:n_in].mean() > 0.95

    def test_stages_usable_separately(self):
        src, tgt, T, _ = synthetic_correspondences(150, inlier_ratio=0.6)
        model = PointDSCModel(KnnDistanceEncoder(), small_pointdsc()).eval()
        corr = torch.arange(150)[:, None].repeat(1, 2)
        logits = model.reject(src, tgt, corr)
        assert logits.shape == (150,)
        T_sep = model.procrustes(src, tgt, corr, torch.sigmoid(logits))
        T_one = model.register_correspondences(src, tgt, corr).transform
        assert torch.allclose(T_sep, T_one, atol=1e-5)
        assert model.preprocess(torch.zeros(10, 3)).shape == (1, 3)

    def test_memory_cap_respected(self):
        model, src, tgt, _ = model_and_pair(n=300, max_correspondences=60)
        result = model(src, tgt)
        assert result.correspondences.shape[0] == 60
        corr = torch.arange(100)[:, None].repeat(1, 2)
        with pytest.raises(ValueError, match="exceed max_correspondences=60"):
            model.register_correspondences(src, tgt, corr)

    def test_primary_loss_trains_pointdsc_and_is_twice_differentiable(self):
        model, src, tgt, T = model_and_pair(n=120)
        result = model(src, tgt)
        loss = model.primary_loss(src, tgt, result, T)
        assert loss.dim() == 0 and torch.isfinite(loss)
        params = [p for p in model.pointdsc.parameters() if p.requires_grad]
        grads = torch.autograd.grad(loss, params, create_graph=True)
        assert model.pointdsc.sigma in params and grads[params.index(model.pointdsc.sigma)].abs() > 0
        gg = torch.autograd.grad(sum((g**2).sum() for g in grads), params, allow_unused=True)
        assert any(x is not None and x.abs().sum() > 0 for x in gg)

    def test_primary_loss_decreases_with_training(self):
        model, src, tgt, T = model_and_pair(n=120, seed=2)
        opt = torch.optim.Adam(model.pointdsc.parameters(), lr=1e-3)
        losses = []
        for _ in range(8):
            result = model(src, tgt)
            loss = model.primary_loss(src, tgt, result, T)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert losses[-1] < losses[0]

    def test_feature_dim_from_encoder(self):
        enc = KnnDistanceEncoder(channels=16)
        model = PointDSCModel(enc)
        assert not hasattr(model, "feature_dim")
        enc.out_channels = 16
        assert model.feature_dim == 16

    def test_parameter_groups(self):
        model, *_ = model_and_pair()
        groups = model.parameter_groups()
        assert groups["shared"] and all(n.startswith("encoder.") for n in groups["shared"])
        assert "pointdsc.sigma" in groups["primary"]
        assert not any(n.startswith("encoder.") for n in groups["primary"])

    def test_float64(self):
        model, src, tgt, T = model_and_pair()
        model = model.double()
        result = model(src.double(), tgt.double())
        assert result.transform.dtype == torch.float64
        assert rotation_error(result.transform, T).item() < 1.0

    def test_errors(self):
        with pytest.raises(TypeError, match="encoder must be an nn.Module"):
            PointDSCModel(lambda p: p)
        with pytest.raises(ValueError, match="voxel_size"):
            PointDSCModel(KnnDistanceEncoder(), voxel_size=0)
        with pytest.raises(ValueError, match="match_mode"):
            PointDSCModel(KnnDistanceEncoder(), match_mode="best")
        model, src, tgt, _ = model_and_pair()
        with pytest.raises(InsufficientPointsError):
            model.register_correspondences(src, tgt, torch.zeros(2, 2, dtype=torch.long))
        with pytest.raises(TypeError, match="integer"):
            model.register_correspondences(src, tgt, torch.zeros(5, 2))
        with pytest.raises(ValueError, match="source"):
            model(src[:, :2], tgt)

        class Bad(nn.Module):
            def forward(self, p):
                return p[:1]

        with pytest.raises(ValueError, match="encoder must return"):
            PointDSCModel(Bad(), voxel_size=0.005)(src, tgt)


# --------------------------------------------------------------------------- parity with the official forward
# An independent re-implementation of the official XuyangBai/PointDSC (b009d53) forward, written from its facts
# (models/PointDSC.py, models/common.py), not from the native module: it reads the weights out of the state_dict
# and applies them with plain tensor ops, one seed at a time. The facts it encodes:
#   * β_ij = clamp(1 - (|s_i - s_j| - |t_i - t_j|)² / σ_d², 0) is the attention mask of every NonLocal block;
#   * encoder: layer0 conv; per layer conv -> BN -> ReLU, then attention softmax(β ⊙ QᵀK / sqrt(C)) over V,
#     fc_message (conv BN ReLU conv BN ReLU conv) and a residual add;
#   * the classification MLP takes the RAW encoder output; only M and the k-NN use the L2-normalised features;
#   * testing seeds: NMS within nms_radius ranked by logit · is_local_max; training seeds: top int(N · ratio);
#   * per seed: k nearest in normalised-feature space (2 - 2 uᵢ·uⱼ, the seed itself skipped), feature
#     compatibility clamp(1 - (1 - uuᵀ)/σ², 0) ⊙ spatial compatibility, zero diagonal, power iteration from ones
#     (unit-normalised with +1e-6, stop when allclose), weights / (sum + 1e-6), weighted Kabsch;
#   * the hypothesis with the most residuals < inlier_threshold wins (first on ties);
#   * testing final_labels: that hypothesis's inliers BEFORE refinement; refinement: up to 20 refits on the inliers
#     (< τ) with weights 1/(1 + (d/τ)²), stopping when the inlier count repeats; τ = 0.10 if inlier_threshold is
#     0.10, else 1.2.
def _ref_conv(sd, name, x):
    w, b = sd[f"{name}.weight"][:, :, 0], sd[f"{name}.bias"]
    return torch.einsum("oc,bcn->bon", w, x) + b[None, :, None]


def _ref_bn(sd, name, x, training):
    mean, var = sd[f"{name}.running_mean"].clone(), sd[f"{name}.running_var"].clone()
    return nn.functional.batch_norm(x, mean, var, sd[f"{name}.weight"], sd[f"{name}.bias"], training=training)


def _ref_pairwise_lengths(p):
    return ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1).sqrt()


def _ref_compat(s, t, sigma_d):
    return torch.clamp(1 - (_ref_pairwise_lengths(s) - _ref_pairwise_lengths(t)) ** 2 / sigma_d**2, min=0)


def _ref_kabsch(a, b, w):
    ca = (a * w[:, None]).sum(0) / (w.sum() + 1e-6)
    cb = (b * w[:, None]).sum(0) / (w.sum() + 1e-6)
    H = ((a - ca) * w[:, None]).T @ (b - cb)
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.T
    D = torch.diag(torch.stack([torch.ones((), dtype=a.dtype), torch.ones((), dtype=a.dtype), torch.det(V @ U.T)]))
    R = V @ D @ U.T
    T = torch.eye(4, dtype=a.dtype)
    T[:3, :3], T[:3, 3] = R, cb - R @ ca
    return T


def _ref_residuals(T, s, t):
    return (s @ T[:3, :3].T + T[:3, 3] - t).norm(dim=-1)


def reference_pointdsc(sd, cfg, corr_pos, s, t, testing):
    """Official forward for one pair: corr_pos (N, 6), s/t (N, 3) -> dict of logits, M, seeds, labels, transforms."""
    layers, training = cfg["num_layers"], not testing
    sigma, sigma_d = sd["sigma"][0], sd["sigma_spat"][0]
    beta = _ref_compat(s, t, sigma_d)
    x = _ref_conv(sd, "encoder.layer0", corr_pos.T[None])
    for i in range(layers):
        blk = f"encoder.blocks.PointCN_layer_{i}"
        x = torch.relu(_ref_bn(sd, f"{blk}.1", _ref_conv(sd, f"{blk}.0", x), training))
        nl = f"encoder.blocks.NonLocal_layer_{i}"
        q, k, v = (_ref_conv(sd, f"{nl}.projection_{n}", x)[0] for n in "qkv")  # (C, N)
        attn = torch.softmax(beta * (q.T @ k) / q.shape[0] ** 0.5, dim=-1)  # row o attends over i
        msg = (v @ attn.T)[None]
        msg = torch.relu(_ref_bn(sd, f"{nl}.fc_message.1", _ref_conv(sd, f"{nl}.fc_message.0", msg), training))
        msg = torch.relu(_ref_bn(sd, f"{nl}.fc_message.4", _ref_conv(sd, f"{nl}.fc_message.3", msg), training))
        x = x + _ref_conv(sd, f"{nl}.fc_message.6", msg)
    raw = x[0].T  # (N, C)
    unit = raw / raw.norm(dim=-1, keepdim=True)
    h = torch.relu(_ref_conv(sd, "classification.0", raw.T[None]))
    h = torch.relu(_ref_conv(sd, "classification.2", h))
    logits = _ref_conv(sd, "classification.4", h)[0, 0]
    n = s.shape[0]
    M = torch.clamp(1 - (1 - unit @ unit.T) / sigma**2, min=0, max=1) * (1 - torch.eye(n))
    num_seeds = int(n * cfg["ratio"])
    if testing:
        near = _ref_pairwise_lengths(s) < cfg["nms_radius"]
        is_max = torch.tensor([bool((logits[i] >= logits[near[i]]).all()) for i in range(n)])
        seeds = torch.argsort(logits * is_max, descending=True, stable=True)[:num_seeds]
    else:
        seeds = torch.argsort(logits, descending=True)[:num_seeds]
    k = min(cfg["k"], n - 1)
    hypotheses = []
    for seed in seeds.tolist():
        nbrs = torch.topk(2 - 2 * unit[seed] @ unit.T, k + 1, largest=False).indices[1:]
        fu, a, b = unit[nbrs], s[nbrs], t[nbrs]
        A = torch.clamp(1 - (1 - fu @ fu.T) / sigma**2, min=0) * _ref_compat(a, b, sigma_d) * (1 - torch.eye(k))
        e = last = torch.ones(k, 1, dtype=s.dtype)
        for _ in range(cfg["num_iterations"]):
            e = A @ e
            e = e / (e.norm() + 1e-6)
            if torch.allclose(e, last):
                break
            last = e
        w = e[:, 0] / (e[:, 0].sum() + 1e-6)
        hypotheses.append(_ref_kabsch(a, b, w))
    fitness = torch.stack([(_ref_residuals(T, s, t) < cfg["inlier_threshold"]).double().mean() for T in hypotheses])
    best = hypotheses[int(fitness.argmax())]
    out = {"logits": logits, "M": M, "seeds": seeds, "initial": best, "unit": unit, "raw": raw}
    out["labels"] = (_ref_residuals(best, s, t) < cfg["inlier_threshold"]).to(s.dtype)
    tau = 0.10 if cfg["inlier_threshold"] == 0.10 else 1.2
    T, previous = best, 0
    for _ in range(20):
        d = _ref_residuals(T, s, t)
        inl = d < tau
        if int(inl.sum()) == previous:
            break
        previous = int(inl.sum())
        T = _ref_kabsch(s[inl], t[inl], 1 / (1 + (d[inl] / tau) ** 2))
    out["refined"] = T
    return out


#: The two official settings: 3DMatch (test_3DMatch.py) and KITTI (test_KITTI.py: nms_radius = inlier_threshold).
UPSTREAM_SETTINGS = {
    "3dmatch": dict(inlier_threshold=0.10, sigma_d=0.10, nms_radius=0.10, scale=1.0),
    "kitti": dict(inlier_threshold=0.6, sigma_d=1.2, nms_radius=0.6, scale=8.0),
}


def randomised_pointdsc(setting: str, seed: int = 0) -> tuple[PointDSC, dict]:
    """A native float64 PointDSC with random weights *and* BatchNorm statistics/affines, plus its settings.

    float64 makes the comparison sharp (1e-8): the official code runs float32, but the arithmetic is the same.
    """
    cfg = dict(num_layers=2, num_channels=16, num_iterations=10, ratio=0.1, k=12)
    s = UPSTREAM_SETTINGS[setting]
    cfg.update(inlier_threshold=s["inlier_threshold"], sigma_d=s["sigma_d"], nms_radius=s["nms_radius"])
    # The official τ rule, spelled out for the native constructor (whose default τ is inlier_threshold).
    tau = 0.10 if s["inlier_threshold"] == 0.10 else 1.2
    model = PointDSC(**cfg, refine_threshold=tau, generator=gen(seed))
    g = gen(seed + 100)
    with torch.no_grad():
        model.sigma.fill_(0.8)
        for m in model.modules():
            if isinstance(m, nn.BatchNorm1d):
                m.running_mean.copy_(0.3 * torch.randn(m.num_features, generator=g))
                m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=g))
                m.weight.copy_(1 + 0.3 * torch.randn(m.num_features, generator=g))
                m.bias.copy_(0.2 * torch.randn(m.num_features, generator=g))
    return model.double(), cfg


def upstream_pair(setting: str, seed: int = 0, n: int = 200):
    # Noise near the inlier threshold, so that the refinement changes the inlier set (the label check needs it).
    src, tgt, T, n_in = synthetic_correspondences(n, inlier_ratio=0.7, noise=0.04, seed=seed, dtype=torch.float64)
    scale = UPSTREAM_SETTINGS[setting]["scale"]
    return src * scale, tgt * scale, T, n_in


class TestMatchesOfficialForward:
    """Same weights, same inputs: the native module reproduces the official forward's outputs.

    Tolerances (float64, no relative slack): 1e-9 on logits, features and M; 1e-7 on transforms (SVDs of small,
    noisy neighbourhoods amplify round-off). The official centroid stabiliser (sum(w) + 1e-6) alone moves the
    transforms by ~3e-7 on 3DMatch and ~3e-6 on KITTI scale, so it is resolved too.
    """

    @pytest.mark.parametrize("setting", ["3dmatch", "kitti"])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_testing_mode(self, setting, seed):
        model, cfg = randomised_pointdsc(setting, seed)
        model.eval()
        src, tgt, T_gt, _ = upstream_pair(setting, seed)
        with torch.no_grad():
            out = model({**batch(src, tgt), "testing": True})
            ref = reference_pointdsc(model.state_dict(), cfg, make_corr_pos(src, tgt), src, tgt, testing=True)
        # The checks below only mean something on a pair that registers, and where feeding normalised features to
        # the head, or taking the labels after the refinement, would change the result.
        assert rotation_error(ref["refined"], T_gt).item() < 2.0
        wrong_logits = model.confidence(ref["unit"][None])[0]
        assert (wrong_logits - ref["logits"]).abs().max() > 1e-2
        assert not torch.equal((_ref_residuals(ref["refined"], src, tgt) < cfg["inlier_threshold"]).double(),
                               ref["labels"])
        assert torch.allclose(out["confidence"][0], ref["logits"], atol=1e-9, rtol=0)
        assert torch.allclose(out["corr_features"][0], ref["raw"], atol=1e-9, rtol=0)
        assert out["seeds"][0].tolist() == ref["seeds"].tolist()
        assert torch.equal(out["final_labels"][0], ref["labels"])
        assert torch.allclose(out["final_trans"][0], ref["refined"], atol=1e-7, rtol=0)
        assert out["M"] is None

    @pytest.mark.parametrize("setting", ["3dmatch", "kitti"])
    def test_training_mode(self, setting):
        model, cfg = randomised_pointdsc(setting, 3)
        model.train()  # BatchNorm on batch statistics, as in the official training loop
        src, tgt, *_ = upstream_pair(setting, 3)
        sd = {k: v.detach().clone() for k, v in model.state_dict().items()}  # before BN updates its buffers
        out = model(batch(src, tgt))
        with torch.no_grad():
            ref = reference_pointdsc(sd, cfg, make_corr_pos(src, tgt), src, tgt, testing=False)
        assert torch.allclose(out["final_labels"][0], ref["logits"], atol=1e-9, rtol=0)
        assert torch.allclose(out["M"][0], ref["M"], atol=1e-9, rtol=0)
        assert out["seeds"][0].tolist() == ref["seeds"].tolist()
        assert torch.allclose(out["final_trans"][0], ref["initial"], atol=1e-7, rtol=0)

    def test_protocol_wrapper_gives_the_same_outputs(self):
        model, cfg = randomised_pointdsc("3dmatch", 0)
        model.eval()
        src, tgt, *_ = upstream_pair("3dmatch", 0)
        corr = torch.arange(src.shape[0])[:, None].repeat(1, 2)
        wrapper = PointDSCModel(KnnDistanceEncoder(), model, max_correspondences=None)
        with torch.no_grad():
            result = wrapper.register_correspondences(src, tgt, corr)
            ref = reference_pointdsc(model.state_dict(), cfg, make_corr_pos(src, tgt), src, tgt, testing=True)
            logits = wrapper.reject(src, tgt, corr)
            T_stage = wrapper.procrustes(src, tgt, corr, torch.sigmoid(logits))  # the protocol passes probabilities
        for got in (result.inlier_logits, logits):
            assert torch.allclose(got, ref["logits"], atol=1e-9, rtol=0)
        assert result.extras["seeds"].tolist() == ref["seeds"].tolist()
        assert torch.equal(result.extras["final_labels"], ref["labels"])
        for T in (result.transform, T_stage):
            assert torch.allclose(T, ref["refined"], atol=1e-7, rtol=0)

    def test_m_sees_feature_directions_only_the_head_sees_their_norm(self):
        # feature_similarity normalises its input (so raw or unit features give the same M); the head does not.
        model, _ = randomised_pointdsc("3dmatch", 0)
        model.eval()
        src, tgt, *_ = upstream_pair("3dmatch", 0)
        out = model(batch(src, tgt))
        unit = nn.functional.normalize(out["corr_features"], dim=-1)
        assert torch.allclose(model.feature_similarity(out["corr_features"]), out["M"])
        assert torch.allclose(model.feature_similarity(unit), out["M"], atol=1e-6)
        assert not torch.allclose(model.confidence(2 * out["corr_features"]), out["confidence"], atol=1e-3)
