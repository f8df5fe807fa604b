"""The few Open3D building blocks pcr-tta uses, in one place (Open3D is imported lazily: it is slow to import and
only the classical methods, the DGR safeguard and the synthetic sensors need it)."""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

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


def fpfh(pcd: Any, *, normal_radius: float | None, feature_radius: float) -> Any:
    """Return Open3D's 33-D FPFH ``Feature`` of ``pcd``; radii in metres (the usual choice is 2 and 5 voxels).

    With ``normal_radius`` the normals are first estimated in place (hybrid search, 30 neighbours); with
    ``None`` the cloud's existing normals are used (callers that already estimated them, with the same radius,
    must not pay for a second k-NN pass).

    Raises:
        ValueError: ``normal_radius`` is ``None`` and ``pcd`` has no normals.
    """
    o3d = open3d()
    if normal_radius is not None:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    elif not pcd.has_normals():
        raise ValueError("fpfh(normal_radius=None) needs a cloud with normals")
    return o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_radius, max_nn=100)
    )


@contextlib.contextmanager
def single_threaded() -> Iterator[bool]:
    """Run the block with Open3D limited to one thread; yields whether the limit could be applied.

    Open3D parallelises with TBB (``OMP_NUM_THREADS`` has no effect), and its RANSAC threads draw from one shared
    RNG in whatever order they are scheduled: with a fixed seed, a 3DMatch pair gave two different transforms in
    10 calls with two threads and one transform with one. Open3D versions without ``set_max_threads`` yield
    ``False`` and run with their default threads.
    """
    utility = open3d().utility
    if not hasattr(utility, "set_max_threads"):
        yield False
        return
    previous = utility.get_max_threads()
    utility.set_max_threads(1)
    try:
        yield True
    finally:
        utility.set_max_threads(previous)
