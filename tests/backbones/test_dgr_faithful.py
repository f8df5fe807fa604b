"""Specification of the faithful DGR pieces: the 6-D ResUNetBN2C inlier network and its input, GlobalRegistration,
and the upstream settings."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import seeded

from pcr_tta.backbones.dgr import (
    DGRConfig,
    DGRModel,
    DGRSparseInlierNet,
    global_registration,
    official_inlier_state_dict_shapes,
    rotation_from_6d,
    voxel_correspondence_coordinates,
)
from pcr_tta.backbones.fcgf import FCGFConfig, FCGFEncoder, ResUNetBN2C
from pcr_tta.backbones.sparse import CoordinateCache, SparseTensor
from pcr_tta.geometry import apply_transform, random_transform

TINY = dict(channels=(4, 4, 8, 8), tr_channels=(4, 4, 4, 8))


def tiny_net(**kw) -> DGRSparseInlierNet:
    return seeded(lambda: DGRSparseInlierNet(**TINY, **kw))


def cloud_pair(n: int = 300, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(n, 3, generator=g) * torch.tensor([1.0, 1.0, 0.3])
    T = random_transform(g, max_angle_deg=20, max_translation=0.2)
    return src, apply_transform(T, src), T


# ------------------------------------------------------------------------------------------- network layout
def test_official_inlier_layout_names_and_shapes():
    with torch.device("meta"):  # the full-width 6-D network has ~236M parameters; check it without allocating
        net = DGRSparseInlierNet()
    got = {k: tuple(v.shape) for k, v in net.official_state_dict().items()}
    want = official_inlier_state_dict_shapes()
    assert got == want
    assert want["conv1.kernel"] == (729, 1, 32)
    assert want["block4.conv1.kernel"] == (729, 256, 256)
    assert want["conv4_tr.kernel"] == (729, 256, 128)
    assert want["conv1_tr.kernel"] == (96, 64) and want["final.kernel"] == (64, 1) and want["final.bias"] == (1, 1)
    assert "norm2_tr.bn.running_var" in want and "final.bn.weight" not in want


def test_from_official_state_dict_is_strict():
    sd = tiny_net().official_state_dict()
    loaded = DGRSparseInlierNet.from_official_state_dict(sd)
    assert all(torch.equal(a, b) for a, b in zip(loaded.official_state_dict().values(), sd.values()))
    broken = dict(sd)
    del broken["block2.norm1.bn.running_mean"]
    with pytest.raises(ValueError, match="missing.*block2.norm1.bn.running_mean"):
        DGRSparseInlierNet.from_official_state_dict(broken)
    three_d = ResUNetBN2C(1, 1, normalize_feature=False, conv1_kernel_size=3, **TINY).state_dict()
    with pytest.raises(ValueError, match="not k\\^6 for a 6-D network"):  # 27-offset (3-D) kernels are not 6-D
        DGRSparseInlierNet.from_official_state_dict(three_d)


def test_feature_type_and_channels_must_agree():
    with pytest.raises(ValueError, match="in_channels=6"):
        DGRSparseInlierNet(1, feature_type="coords")
    with pytest.raises(ValueError, match="'ones' or 'coords'"):
        DGRSparseInlierNet(feature_type="feats")


# ------------------------------------------------------------------------------------------- input
def test_input_is_upstreams_uncentred_voxel_indices():
    src = torch.tensor([[0.01, -0.01, 0.26], [-0.24, 0.5, 0.0]])
    tgt = torch.tensor([[1.0, 2.0, -3.01], [0.049, 0.051, 0.1]])
    corr = torch.tensor([[0, 1], [1, 0]])
    coords = voxel_correspondence_coordinates(src, tgt, corr, 0.05)
    assert coords.dtype == torch.int64
    assert coords.tolist() == [[0, -1, 5, 0, 1, 2], [-5, 10, 0, 20, 40, -61]]


def test_logits_equal_the_network_on_the_6d_sparse_tensor():
    src, tgt, _ = cloud_pair()
    corr = torch.stack([torch.arange(300), torch.randperm(300, generator=torch.Generator().manual_seed(1))], 1)
    net = tiny_net().eval()
    logits = net(src, tgt, corr, 0.1)
    coords = voxel_correspondence_coordinates(src, tgt, corr, 0.1)
    direct = net.net(SparseTensor(coords, torch.ones(300, 1))).feats.reshape(-1)  # unique rows here
    assert torch.unique(coords, dim=0).shape[0] == 300
    torch.testing.assert_close(logits, direct)


def test_duplicate_6d_sites_share_one_logit_and_order_follows_correspondences():
    src, tgt, _ = cloud_pair(50)
    corr = torch.stack([torch.arange(50), torch.arange(50)], 1)
    corr = torch.cat([corr, corr[:10]])  # ten correspondences repeated
    net = tiny_net().eval()
    logits = net(src, tgt, corr, 0.1)
    assert logits.shape == (60,)
    assert torch.equal(logits[50:], logits[:10])
    perm = torch.randperm(60, generator=torch.Generator().manual_seed(0))
    net._last = None
    torch.testing.assert_close(net(src, tgt, corr[perm], 0.1), logits[perm])


def test_coords_features_are_cosines_of_both_points():
    src, tgt, _ = cloud_pair(40)
    corr = torch.stack([torch.arange(40), torch.arange(40)], 1)
    net = tiny_net(in_channels=6, feature_type="coords").eval()
    coords = voxel_correspondence_coordinates(src, tgt, corr, 0.1)
    feats = torch.cat([torch.cos(src), torch.cos(tgt)], dim=1)
    uniq, inv = torch.unique(coords, dim=0, return_inverse=True)
    assert uniq.shape[0] == 40  # one correspondence per site, so no averaging is involved
    direct = net.net(SparseTensor(coords, feats)).feats.reshape(-1)
    torch.testing.assert_close(net(src, tgt, corr, 0.1), direct)


def test_kernel_maps_are_reused_for_unchanged_correspondences():
    src, tgt, _ = cloud_pair(80)
    corr = torch.stack([torch.arange(80), torch.arange(80)], 1)
    net = tiny_net()
    net(src, tgt, corr, 0.1)
    cache = net._last[2]
    built = cache.num_maps()
    net(src, tgt, corr, 0.1)
    assert net._last[2] is cache and cache.num_maps() == built
    net(src, tgt, corr.flip(0), 0.1)
    assert net._last[2] is not cache


def test_gradients_reach_every_kernel_and_second_order_exists():
    src, tgt, _ = cloud_pair(120)
    corr = torch.stack([torch.arange(120), torch.arange(120)], 1)
    net = tiny_net()
    loss = net(src, tgt, corr, 0.05).pow(2).mean()
    grads = torch.autograd.grad(loss, list(net.parameters()), create_graph=True)
    assert all(g is not None for g in grads)
    assert grads[0].abs().sum() > 0  # conv1.kernel
    second = torch.autograd.grad(sum(g.pow(2).sum() for g in grads), net.net.final.kernel)[0]
    assert torch.isfinite(second).all() and second.abs().sum() > 0


# ------------------------------------------------------------------------------------------- GlobalRegistration
def test_rotation_from_6d_recovers_a_rotation_from_its_first_two_columns():
    R = random_transform(torch.Generator().manual_seed(3), max_angle_deg=170)[:3, :3].double()
    torch.testing.assert_close(rotation_from_6d(torch.cat([R[:, 0], R[:, 1]]) * 2.5), R)
    raw = rotation_from_6d(torch.tensor([1.0, 0.2, 0.0, 0.3, 1.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(raw.T @ raw, torch.eye(3, dtype=torch.float64))
    assert torch.det(raw) == pytest.approx(1.0)


def test_global_registration_refines_a_perturbed_pose_and_ignores_zero_weights():
    g = torch.Generator().manual_seed(4)
    src = torch.rand(400, 3, generator=g)
    T = random_transform(g, max_angle_deg=30, max_translation=0.3)
    tgt = apply_transform(T, src)
    tgt[300:] = torch.rand(100, 3, generator=g) * 3  # gross outliers with zero weight
    w = torch.cat([torch.full((300,), 0.9), torch.zeros(100)])
    start = T.clone()
    start[:3, 3] += torch.tensor([0.03, -0.02, 0.02])
    refined, info = global_registration(src, tgt, w, start, scale=0.1)
    assert (refined[:3, 3] - T[:3, 3]).norm() < 2e-3 < (start[:3, 3] - T[:3, 3]).norm()
    assert 0 < info["iterations"] < 1000
    assert torch.det(refined[:3, :3]) == pytest.approx(1.0, abs=1e-5)


def test_global_registration_rejects_bad_scale():
    with pytest.raises(ValueError, match="scale"):
        global_registration(torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(3), torch.eye(4), scale=0.0)


# ------------------------------------------------------------------------------------------- pipeline
def test_upstream_config_matches_registers_settings():
    c = DGRConfig.upstream()
    assert (c.weight_threshold, c.min_weight_sum, c.min_weight_ratio) == (0.05, 200.0, 0.05)
    assert c.global_refine and c.icp_refine and c.safeguard
    assert (c.ransac_distance, c.ransac_n, c.ransac_max_iteration, c.ransac_confidence) == (2.0, 4, 4_000_000, 1.0)
    assert (c.global_refine_scale, c.global_refine_max_iter, c.global_refine_lr) == (2.0, 1000, 0.1)
    assert c.icp_distance == 2.0 and c.icp_max_iteration == 30
    assert DGRConfig.upstream(icp_refine=False).icp_refine is False


def faithful_model(**config) -> DGRModel:
    enc = seeded(lambda: FCGFEncoder(FCGFConfig.tiny(0.05)))
    return DGRModel(enc, tiny_net(), voxel_size=0.05, config=DGRConfig(min_weight_sum=0, weight_threshold=0.0,
                                                                       **config))


def test_pipeline_runs_procrustes_then_global_refine_in_eval_only():
    src, tgt, T = cloud_pair(400)
    model = faithful_model(global_refine=True, global_refine_max_iter=50)
    model.train()
    res = model(src, tgt)
    assert res.extras["solver"] == "procrustes" and res.transform.requires_grad
    loss = model.primary_loss(src, tgt, res, T.double())
    loss.backward()
    assert model.inlier_net.net.conv1.kernel.grad.abs().sum() > 0
    model.eval()
    with torch.no_grad():
        res = model(src, tgt)
    assert res.extras["solver"] == "procrustes+global_refine"
    assert res.extras["transform_before_global_refine"].shape == (4, 4)
    assert math.isfinite(res.extras["global_refine"]["loss"])


def test_svd_failure_gives_identity_like_upstream(monkeypatch):
    import pcr_tta.backbones.dgr as dgr

    def fail(*args, **kwargs):
        raise torch.linalg.LinAlgError("svd did not converge")

    monkeypatch.setattr(dgr, "weighted_procrustes", fail)
    src, tgt, _ = cloud_pair(200)
    res = faithful_model()(src, tgt)
    assert res.extras["solver"] == "svd_failed_identity" and torch.equal(res.transform, torch.eye(4))


def test_coordinate_cache_requires_matching_dimension():
    cache = CoordinateCache(torch.zeros(1, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="6-D but the input has 3-D"):
        tiny_net().net(SparseTensor.from_cache(torch.ones(1, 1), cache))
