"""Point-cloud preprocessing shared by readers, generators and models (pure torch)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._checks import check_points, check_voxel_range

__all__ = ["voxel_downsample", "voxel_coordinates", "DEFAULT_VOXEL_SIZE"]

#: Voxel sizes used by DGR / FCGF / PointDSC: 5 cm for indoor RGB-D, 30 cm for outdoor LiDAR.
DEFAULT_VOXEL_SIZE = {"indoor": 0.05, "outdoor": 0.30}

# Voxel rows are linearised into one int64 key while the bounding box has fewer cells than this.
_MAX_KEY_SPACE = 2**62


def voxel_coordinates(points: Tensor, voxel_size: float) -> Tensor:
    """Integer voxel coordinates ``(N, 3)`` int64 of points ``(N, 3)`` (metres): ``floor(p / voxel_size)``.

    The quotient is computed in the points' dtype (as upstream FCGF/DGR do).

    Raises:
        ValueError: bad points, non-positive ``voxel_size``, or coordinates more than
            ``2**24`` voxels from the origin in float32 (``2**52`` in float64): neighbouring voxels would merge
            or the int64 indices overflow.
    """
    check_points(points, "points", min_points=1)
    check_voxel_range(points, voxel_size, "points")
    return torch.floor(points.detach() / voxel_size).to(torch.int64)


def voxel_downsample(points: Tensor, voxel_size: float, *, return_index: bool = False) -> Tensor | tuple[Tensor, Tensor]:
    """Keep one point per occupied voxel: the first one in input order (FCGF/DGR's ``sparse_quantize`` rule).

    Keeping an actual input point (rather than the voxel centroid) means downsampled indices refer back to real
    measurements, which correspondence labels and per-point features need.

    Args:
        points: ``(N, 3)`` float points, metres.
        voxel_size: voxel edge length, metres (5 cm indoor, 30 cm outdoor are the usual choices).
        return_index: also return the ``(N',)`` int64 indices of the kept points.

    Returns:
        ``(N', 3)`` points (input dtype/device), ordered by first occurrence; optionally their indices.

    Raises:
        ValueError: as :func:`voxel_coordinates`.
    """
    coords = voxel_coordinates(points, voxel_size)
    lo = coords.min(dim=0).values
    # Extents in Python integers: they cannot overflow, so a bounding box too large for one int64 key is detected
    # (and handled by a row-wise unique) instead of wrapping around and merging distinct voxels.
    extent = [int(h) - int(l) + 1 for h, l in zip(coords.max(dim=0).values.tolist(), lo.tolist())]
    if math.prod(extent) < _MAX_KEY_SPACE:
        c = coords - lo
        keys = (c[:, 0] * extent[1] + c[:, 1]) * extent[2] + c[:, 2]
        _, inverse = torch.unique(keys, return_inverse=True)
    else:
        _, inverse = torch.unique(coords, dim=0, return_inverse=True)
    n = points.shape[0]
    order = torch.arange(n, device=points.device)
    first = torch.full((int(inverse.max()) + 1,), n, dtype=torch.long, device=points.device)
    first = first.scatter_reduce(0, inverse, order, reduce="amin")
    index = first.sort().values
    out = points[index]
    return (out, index) if return_index else out
