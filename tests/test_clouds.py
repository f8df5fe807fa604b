"""Clouds that break voxel hashing or preprocessing are refused with clear errors, never silently merged."""

from __future__ import annotations

import pytest
import torch

from helpers import seeded, surface_pair, tiny_model
from pcr_tta import TTAWrapper
from pcr_tta.backbones.fcgf import FCGFConfig, FCGFEncoder
from pcr_tta.backbones.sparse import unique_coordinates, voxelize
from pcr_tta.data.preprocessing import voxel_coordinates, voxel_downsample
from pcr_tta.geometry import InsufficientPointsError


class TestVoxelKeyOverflow:
    def test_far_apart_voxels_are_not_merged(self):
        # 4 points in 4 distinct voxels whose bounding box has 2**120 cells: one int64 key per voxel would wrap.
        far = 2.0**40
        pts = torch.tensor([[0.0, 0, 0], [far, 0, 0], [0, far, 0], [0, 0, far]], dtype=torch.float64)
        out, idx = voxel_downsample(pts, 1.0, return_index=True)
        assert idx.tolist() == [0, 1, 2, 3]

    def test_sparse_hash_refuses_a_box_too_large_for_int64(self):
        far = 2.0**40
        pts = torch.tensor([[0.0, 0, 0], [far, 0, 0], [0, far, 0], [0, 0, far]], dtype=torch.float64)
        with pytest.raises(ValueError, match="too large to hash"):
            voxelize(pts, 1.0)

    def test_int64_extent_that_wraps_is_detected(self):
        c = torch.tensor([[-(2**62), 0, 0], [2**62, 0, 0], [0, 0, 0]])
        with pytest.raises(ValueError, match="too large to hash"):
            unique_coordinates(c)

    @pytest.mark.parametrize("fn", [voxel_downsample, voxel_coordinates, voxelize])
    def test_indices_beyond_int64_are_refused(self, fn):
        # 3 distinct voxels; casting 1e19 and 2e19 to int64 saturates both to the same value (2 were kept).
        pts = torch.tensor([[0.0, 0, 0], [1e19, 0, 0], [2e19, 0, 0]], dtype=torch.float64)
        with pytest.raises(ValueError, match="voxels of 1 m from the origin"):
            fn(pts, 1.0)

    def test_float32_precision_limit(self):
        # Beyond 2**24 voxels a float32 quotient cannot tell neighbouring voxels apart.
        pts = torch.tensor([[1e6, 0.0, 0.0], [1e6 + 0.06, 0, 0], [1e6 + 0.12, 0, 0]])
        with pytest.raises(ValueError, match="recentre the cloud"):
            voxel_downsample(pts, 0.05)
        assert voxel_downsample(pts.double(), 0.05).shape[0] == 3  # float64 resolves them

    def test_a_few_far_points_are_named_as_outliers_not_as_a_cloud_to_recentre(self):
        pts = torch.rand(500, 3)
        pts[7] = torch.tensor([1e6, 0.0, 0.0])  # one stray return
        with pytest.raises(ValueError, match="only 1 of 500 points lie that far: outliers"):
            voxel_downsample(pts, 0.05)

    @pytest.mark.parametrize("vs", [0.0, -1.0, float("nan"), float("inf")])
    def test_bad_voxel_size(self, vs):
        with pytest.raises(ValueError, match="voxel_size"):
            voxel_downsample(torch.zeros(3, 3), vs)
        with pytest.raises(ValueError, match="voxel_size"):
            voxelize(torch.zeros(3, 3), vs)
        with pytest.raises(TypeError, match="voxel_size"):
            voxel_downsample(torch.zeros(3, 3), "0.05")


class TestFCGFFarAway:
    def test_far_cloud_refused_instead_of_identical_features(self):
        enc = FCGFEncoder(FCGFConfig.tiny(voxel_size=0.05))
        g = torch.Generator().manual_seed(0)
        pts = torch.rand(50, 3, generator=g)
        with pytest.raises(ValueError, match="overflow|recentre"):
            enc(pts * 1e30)
        with pytest.raises(ValueError, match="recentre"):
            enc(pts + 1e7)  # 2e8 voxels of 5 cm: beyond float32 resolution
        assert enc(pts).shape == (50, enc.out_channels)


def _collapsing_wrapper():
    # A 1 m voxel grid turns the 0.4 m test patches into a single point.
    return seeded(lambda: TTAWrapper(tiny_model(voxel_size=1.0), steps=1, lr=1e-3))


class TestTooFewPointsAfterPreprocessing:
    """Every entry point reports a cloud that preprocessing reduced below 3 points the same way."""

    def test_trainer(self):
        from pcr_tta import MetaAuxTrainer

        tr = MetaAuxTrainer(_collapsing_wrapper(), inner_steps=1)
        rec = tr.meta_step([surface_pair(0, n=120)])
        assert tr.skipped == 1 and rec["pairs"] == 0

    @pytest.mark.parametrize("call", ["adapt", "forward"])
    def test_wrapper(self, call):
        w, pair = _collapsing_wrapper(), surface_pair(0, n=120)
        with pytest.raises(InsufficientPointsError, match="after the model's preprocessing"):
            (w.adapt if call == "adapt" else w)(pair)

    def test_model(self):
        w, pair = _collapsing_wrapper(), surface_pair(0, n=120)
        with pytest.raises(InsufficientPointsError, match="after the model's preprocessing"):
            w.model(pair.source, pair.target)
