"""The few Open3D building blocks pcr-tta uses, in one place (Open3D is imported lazily: it is slow to import and
only the classical methods, the DGR safeguard and the synthetic sensors need it)."""

from __future__ import annotations

from typing import Any

import numpy as np


def open3d() -> Any:
    """The ``open3d`` module, imported on first use."""
    try:
        import open3d as o3d
    except ImportError as exc:  # pragma: no cover - open3d is a core dependency
        raise ImportError(
            "this feature needs Open3D: pip install open3d (on Debian it also needs the libusb-1.0-0 package)"
        ) from exc
    return o3d


def point_cloud(points: np.ndarray) -> Any:
    """An ``open3d.geometry.PointCloud`` from ``(N, 3)`` float64 points (metres)."""
    o3d = open3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def fpfh(pcd: Any, *, normal_radius: float, feature_radius: float) -> Any:
    """Estimate normals (hybrid search, 30 neighbours) in place and return Open3D's 33-D FPFH ``Feature`` of
    ``pcd``; radii in metres (the usual choice is 2 and 5 voxels)."""
    o3d = open3d()
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    return o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_radius, max_nn=100)
    )
