"""Specification of the faithful DHVR pieces: the 6-D SimpleNetBN refiner, upstream's sampling and training target,
and the upstream settings."""

from __future__ import annotations

import pytest
import torch
from helpers import CoordEncoder, seeded

from pcr_tta.backbones.dhvr import (
    DHVRConfig,
    DHVRModel,
    DHVRSparseRefiner,
    HoughVotes,
    official_refiner_state_dict_shapes,
    sample_triplets,
    transform_to_params,
    triplet_edge_mask,
)
from pcr_tta.geometry import apply_transform, random_transform

TINY = dict(channels=(4, 4, 8), tr_channels=(4, 4, 4))


def tiny_refiner() -> DHVRSparseRefiner:
    return seeded(lambda: DHVRSparseRefiner(**TINY))


def clustered_bins(n: int = 120, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique 6-D bins clustered around a peak (as Hough votes are) and positive counts."""
    g = torch.Generator().manual_seed(seed)
    c = torch.randint(-2, 3, (4 * n, 6), generator=g) + torch.tensor([10, -5, 3, 0, 7, -9])
    c = torch.unique(c, dim=0)[:n]
    return c, torch.randint(1, 20, (c.shape[0],), generator=g).float()


def test_official_refiner_layout_names_and_shapes():
    with torch.device("meta"):
        net = DHVRSparseRefiner()
    got = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    want = official_refiner_state_dict_shapes()
    assert got == want
    assert want["conv1.kernel"] == (729, 1, 32) and want["conv3.kernel"] == (729, 64, 128)
    assert want["conv3_tr.kernel"] == (729, 128, 64) and want["conv2_tr.kernel"] == (729, 128, 32)
    assert want["conv1_tr.kernel"] == (729, 64, 32)  # kernel 3, not 1, unlike FCGF's conv1_tr
    assert want["norm1_tr.bn.weight"] == (32,) and want["final.kernel"] == (32, 1) and want["final.bias"] == (1, 1)
    assert net.norm1.bn.momentum == 0.1  # SimpleNetBase's default; DHVR's gin files do not override it


def test_logits_per_bin_depend_on_counts_and_are_shift_equivariant_on_the_stride_4_lattice():
    coords, counts = clustered_bins()
    net = tiny_refiner().eval()
    with torch.no_grad():
        out = net(coords, counts)
        assert out.shape == (coords.shape[0],)
        assert not torch.allclose(out, net(coords, counts * 3))  # the vote count is the input feature
        # Upstream feeds the integer bin indices as they are; shifting them by a multiple of the deepest stride (4)
        # maps every strided set onto itself, so the logits must not change.
        shifted = net(coords + torch.tensor([4, -8, 12, 0, 4, 400]), counts)
        torch.testing.assert_close(shifted, out)
        assert not torch.allclose(net(coords + torch.tensor([1, 0, 0, 0, 0, 0]), counts), out)


def test_kernel_maps_are_reused_for_the_same_bins():
    coords, counts = clustered_bins(60)
    net = tiny_refiner()
    net(coords, counts)
    cache = net._last[1]
    net(coords, counts + 1)
    assert net._last[1] is cache
    net(coords[1:], counts[1:])
    assert net._last[1] is not cache


def test_refiner_gradients_reach_the_first_kernel():
    coords, counts = clustered_bins(80)
    net = tiny_refiner()
    net(coords, counts).sum().backward()
    assert net.conv1.kernel.grad.abs().sum() > 0 and net.final.bias.grad.abs().sum() > 0


def test_refiner_rejects_bad_input():
    net = tiny_refiner()
    with pytest.raises(ValueError, match="coords"):
        net(torch.zeros(3, 3, dtype=torch.int64), torch.ones(3))
    with pytest.raises(ValueError, match="at least one occupied bin"):
        net(torch.zeros(0, 6, dtype=torch.int64), torch.ones(0))


def test_upstream_config():
    c = DHVRConfig.upstream()
    assert (c.num_trial, c.sample_factor, c.subsample, c.refine_iterations) == (200_000, 6, "linspace", 0)
    assert (c.r_binsize, c.t_binsize, c.min_edge, c.max_edge_diff) == (0.02, 0.02, 1.5, 3.0)
    assert (c.target_distance, c.max_target_bin_distance) == ("index_l1", 3.0)
    assert c.concatenate_matches
    with pytest.raises(ValueError, match="target_distance"):
        DHVRConfig(target_distance="cosine")


def test_linspace_subsampling_keeps_evenly_spaced_survivors():
    g = torch.Generator().manual_seed(0)
    src = torch.rand(200, 3, generator=g)
    tgt = apply_transform(random_transform(g), src)
    corr = torch.stack([torch.arange(200), torch.arange(200)], 1)
    got = sample_triplets(src, tgt, corr, 50, voxel_size=0.05, generator=torch.Generator().manual_seed(1),
                          sample_factor=6, subsample="linspace")
    draws = torch.randint(200, (300, 3), generator=torch.Generator().manual_seed(1))
    keep = triplet_edge_mask(src[draws], tgt[draws], min_edge=0.075, max_edge_diff=0.15)
    survivors = draws[keep]
    assert survivors.shape[0] > 50
    idx = torch.linspace(0, survivors.shape[0] - 1, 50, dtype=torch.float64).round().long()
    assert torch.equal(got, survivors[idx])


def test_index_l1_target_follows_dhvr():
    model = DHVRModel(CoordEncoder(), tiny_refiner(), config=DHVRConfig(target_distance="index_l1"))
    T = random_transform(torch.Generator().manual_seed(2), max_angle_deg=20, max_translation=0.3, dtype=torch.float64)
    gt_bin = torch.floor(transform_to_params(T) / 0.02).long()
    coords = torch.stack([gt_bin + torch.tensor([2, 0, 0, 0, 0, 2]), gt_bin + torch.tensor([1, 1, 0, 0, -1, 0])])
    votes = HoughVotes(coords, torch.ones(2), torch.zeros(1, dtype=torch.int64), 0.02, 0.02)

    class Result:
        extras = {"votes": votes}

    assert model.hough_target(Result, T) == (1, 3.0)  # L1 3 is still accepted (DHVR skips above 3)
    votes = HoughVotes(coords[:1] + 1, torch.ones(1), torch.zeros(1, dtype=torch.int64), 0.02, 0.02)
    Result.extras = {"votes": votes}
    assert model.hough_target(Result, T) == (None, 10.0)  # |[3, 1, 1, 1, 1, 3]|_1


def test_pipeline_with_the_sparse_refiner_returns_the_peak_bin_centre():
    g = torch.Generator().manual_seed(3)
    src = torch.rand(300, 3, generator=g)
    T = random_transform(g, max_angle_deg=25, max_translation=0.2)
    model = DHVRModel(CoordEncoder(), tiny_refiner(), voxel_size=0.05,
                      config=DHVRConfig.upstream(num_trial=3000))
    model.eval()
    with torch.no_grad():
        res = model(src, apply_transform(T, src))
    assert res.extras["solver"] == "hough"
    assert torch.equal(res.transform, res.extras["peak_transform"])  # upstream returns the bin centre as it is
    assert res.extras["bin_logits"].shape == res.extras["votes"].counts.shape
    model.train()
    res = model(src, apply_transform(T, src))
    loss = model.primary_loss(src, src, res, T.double())
    loss.backward()
    assert model.refiner.conv1.kernel.grad is not None


def test_concatenated_matches_cap_each_direction_like_two_one_way_matches():
    """With a cap, each direction keeps its ``max_correspondences`` best (smallest feature distance) matches, as two
    one-way ``match_features`` calls would; the one-pass search must give exactly those rows."""
    from pcr_tta.matching import match_features

    g = torch.Generator().manual_seed(6)
    f_src = torch.nn.functional.normalize(torch.randn(300, 16, generator=g), dim=1)
    f_tgt = torch.nn.functional.normalize(torch.randn(280, 16, generator=g), dim=1)
    model = DHVRModel(CoordEncoder(), tiny_refiner(), config=DHVRConfig(concatenate_matches=True))
    model.max_correspondences = 40
    corr = model.match(f_src, f_tgt)
    ref = torch.cat([match_features(f_src, f_tgt, mode="nn", max_correspondences=40),
                     match_features(f_tgt, f_src, mode="nn", max_correspondences=40).flip(1)])
    assert corr.shape == (80, 2) and torch.equal(corr, ref)
    assert model.match(torch.zeros(0, 16), f_tgt).shape == (0, 2)


def test_concatenated_matches_keep_mutual_pairs_twice_like_dhvr():
    g = torch.Generator().manual_seed(5)
    f_src, f_tgt = torch.randn(30, 8, generator=g), torch.randn(20, 8, generator=g)
    f_tgt[:10] = f_src[:10] + 1e-3  # ten mutual matches (i, i)
    model = DHVRModel(CoordEncoder(), tiny_refiner(), config=DHVRConfig(concatenate_matches=True))
    corr = model.match(f_src, f_tgt)
    assert corr.shape == (50, 2)
    fwd = torch.cdist(f_src, f_tgt).argmin(1)
    bwd = torch.cdist(f_tgt, f_src).argmin(1)
    assert torch.equal(corr[:30], torch.stack([torch.arange(30), fwd], 1))
    assert torch.equal(corr[30:], torch.stack([bwd, torch.arange(20)], 1))
    pairs = [tuple(r) for r in corr.tolist()]
    assert all(pairs.count((i, i)) == 2 for i in range(10))
    union = DHVRModel(CoordEncoder(), tiny_refiner()).match(f_src, f_tgt)
    assert union.shape[0] == len(set(pairs)) < 50
