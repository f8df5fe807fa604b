"""Point-cloud preprocessing shared by readers, generators and models (pure torch)."""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import check_points

__all__ = ["voxel_downsample", "voxel_coordinates", "DEFAULT_VOXEL_SIZE"]

#: Voxel sizes used by DGR / FCGF / PointDSC: 5 cm for indoor RGB-D, 30 cm for outdoor LiDAR.
DEFAULT_VOXEL_SIZE = {"indoor": 0.05, "outdoor": 0.30}


def voxel_coordinates(points: Tensor, voxel_size: float) -> Tensor:
    """Integer voxel coordinates ``(N, 3)`` int64 of points ``(N, 3)`` (metres): ``floor(p / voxel_size)``."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    return torch.floor(points / voxel_size).to(torch.int64)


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
    """
    check_points(points, "points", min_points=1)
    coords = voxel_coordinates(points, voxel_size)
    # One int64 key per voxel: a 1-D unique is several times faster than torch.unique(dim=0) on rows.
    coords = coords - coords.min(dim=0).values
    extent = coords.max(dim=0).values + 1
    keys = (coords[:, 0] * extent[1] + coords[:, 1]) * extent[2] + coords[:, 2]
    _, inverse = torch.unique(keys, return_inverse=True)
    n = points.shape[0]
    order = torch.arange(n, device=points.device)
    first = torch.full((int(inverse.max()) + 1,), n, dtype=torch.long, device=points.device)
    first = first.scatter_reduce(0, inverse, order, reduce="amin")
    index = first.sort().values
    out = points[index]
    return (out, index) if return_index else out
