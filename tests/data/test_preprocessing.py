"""Specification of voxel_downsample: the first point of each occupied voxel, in input order."""

import pytest
import torch

from pcr_tta.data.preprocessing import voxel_downsample


def reference(points, voxel):
    seen, keep = set(), []
    for i, p in enumerate(points.tolist()):
        key = tuple(int(c // voxel) for c in p)
        if key not in seen:
            seen.add(key)
            keep.append(i)
    return torch.tensor(keep)


class TestVoxelDownsample:
    @pytest.mark.parametrize("offset", [0.0, -50.0, 1e4])
    def test_matches_reference(self, offset):
        pts = torch.rand(500, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) + offset
        out, idx = voxel_downsample(pts, 0.1, return_index=True)
        assert torch.equal(idx, reference(pts, 0.1)) and torch.equal(out, pts[idx])

    def test_idempotent(self):
        pts = torch.rand(300, 3, generator=torch.Generator().manual_seed(1))
        once = voxel_downsample(pts, 0.05)
        assert torch.equal(voxel_downsample(once, 0.05), once)

    def test_errors(self):
        with pytest.raises(ValueError, match="voxel_size"):
            voxel_downsample(torch.rand(5, 3), 0.0)
        with pytest.raises(ValueError, match="NaN"):
            voxel_downsample(torch.tensor([[float("nan"), 0.0, 0.0]]), 0.1)
