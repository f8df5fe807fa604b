"""Classical registration baselines with Open3D: FPFH + RANSAC, Fast Global Registration, ICP refinement.

All functions take ``(N, 3)`` source and ``(M, 3)`` target clouds (metres; torch tensors or numpy arrays) and return
a :class:`~pcr_tta.types.RegistrationResult` whose ``transform`` is the float64 4x4 ``T_target_source`` (column
convention ``y = R x + t``, mapping source into the target frame).

Settings follow the common FPFH protocol of FCGF/DGR/PointDSC (see :data:`BASELINE_PRESETS` and ``docs/cli.md``):
voxel 5 cm indoor / 30 cm outdoor, normal radius ``2 * voxel`` (30 neighbours max), FPFH radius ``5 * voxel``
(100 neighbours max), RANSAC inlier distance ``1.5 * voxel`` indoor (FCGF's 3DMatch setting) and ``1.0 * voxel``
outdoor (so 30 cm on KITTI, well inside the 60 cm success threshold), mutual filter off.

Open3D's RANSAC and FGR (its tuple test samples correspondence triples) draw from Open3D's *global* RNG;
``seed=...`` calls ``o3d.utility.random.seed`` (which changes that global state for the whole process) right before
the call **and runs the call on one Open3D thread** (``o3d.utility.set_max_threads(1)``, restored afterwards):
Open3D's RANSAC threads share the RNG, so with several threads the draws depend on scheduling and a seeded call
still varied (2 outcomes in 10 calls on a 3DMatch pair). A seeded call is therefore repeatable and independent
of what ran before it in the process. With ``seed=None`` the global RNG is left alone, Open3D uses all its
threads, and results vary from call to call. Parallelise seeded runs over pairs instead (``--workers``).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
import torch
from torch import Tensor

from ._checks import check_points
from ._open3d import fpfh, open3d, point_cloud, single_threaded
from .types import RegistrationResult

__all__ = ["BaselineConfig", "BASELINE_PRESETS", "fpfh_ransac", "fgr", "icp_refine", "compute_fpfh", "register_fpfh"]


@dataclass(frozen=True)
class BaselineConfig:
    """Per-preset classical settings. All lengths in metres; multipliers are of ``voxel_size``.

    Attributes:
        voxel_size: voxel grid edge used before normals/FPFH.
        normal_radius_mult: normal estimation radius / voxel.
        feature_radius_mult: FPFH radius / voxel.
        ransac_distance_mult: RANSAC (and FGR) inlier distance / voxel.
        icp_distance_mult: ICP max correspondence distance / voxel.
        voxelize: downsample to the voxel grid first (``False``: use the clouds as given; ``voxel_size`` then only
            sets the length scale of the radii and distances).
        normal_orientation: the sign of each estimated normal, which FPFH's angles depend on. ``"none"`` (the
            default, the usual Open3D pipeline): the eigen-solver's sign, which is arbitrary and not covariant: a
            rotation of the cloud flips about a third of the normals, so FPFH is *not* rotation-invariant in
            practice (docs/rotation.md measures what that costs RANSAC). ``"centroid"``: towards the cloud's
            centroid, covariant under any rigid motion. ``"origin"``: towards the frame's origin, i.e. facing the
            sensor for a scan in its own sensor frame.
    """

    voxel_size: float
    normal_radius_mult: float = 2.0
    feature_radius_mult: float = 5.0
    ransac_distance_mult: float = 1.5
    icp_distance_mult: float = 1.5
    voxelize: bool = True
    normal_orientation: str = "none"

    def __post_init__(self) -> None:
        if self.normal_orientation not in NORMAL_ORIENTATIONS:
            raise ValueError(f"normal_orientation must be one of {NORMAL_ORIENTATIONS}, "
                             f"got {self.normal_orientation!r}")


#: Values of :attr:`BaselineConfig.normal_orientation`.
NORMAL_ORIENTATIONS = ("none", "centroid", "origin")


BASELINE_PRESETS: dict[str, BaselineConfig] = {
    "indoor": BaselineConfig(voxel_size=0.05, ransac_distance_mult=1.5, icp_distance_mult=1.5),
    "outdoor": BaselineConfig(voxel_size=0.30, ransac_distance_mult=1.0, icp_distance_mult=1.0),
}


def _as_numpy(points: Tensor | np.ndarray, name: str) -> np.ndarray:
    if isinstance(points, np.ndarray):
        points = torch.from_numpy(np.ascontiguousarray(points))
    if not isinstance(points, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array of shape (N, 3), got {type(points).__name__}")
    check_points(points, name)
    return points.detach().cpu().to(torch.float64).numpy()


def _check_voxel(voxel_size: float) -> float:
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, (int, float)) or not np.isfinite(voxel_size) \
            or voxel_size <= 0:
        raise ValueError(f"voxel_size must be a positive finite number of metres, got {voxel_size!r}")
    return float(voxel_size)


def _cloud(points: np.ndarray, voxel_size: float, config: BaselineConfig) -> Any:
    """Voxelised (unless ``config.voxelize`` is off) cloud with normals; the only place normals are estimated."""
    o3d = open3d()
    pcd = point_cloud(points)
    if config.voxelize:
        pcd = pcd.voxel_down_sample(voxel_size)
    pcd.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_mult * voxel_size, max_nn=30)
    )
    if config.normal_orientation != "none" and len(pcd.points):
        where = np.asarray(pcd.points).mean(axis=0) if config.normal_orientation == "centroid" else np.zeros(3)
        pcd.orient_normals_towards_camera_location(where)
    return pcd


def compute_fpfh(points: Tensor | np.ndarray, *, voxel_size: float,
                 config: BaselineConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Voxelise, estimate normals and compute 33-d FPFH descriptors.

    Args:
        points: ``(N, 3)`` cloud, metres.
        voxel_size: voxel edge in metres.
        config: radius multipliers (default: :class:`BaselineConfig` defaults).

    Returns:
        ``(points (N', 3) float64, features (N', 33) float64)`` of the voxelised cloud.
    """
    voxel_size = _check_voxel(voxel_size)
    config = config or BaselineConfig(voxel_size=voxel_size)
    pcd = _cloud(_as_numpy(points, "points"), voxel_size, config)
    feat = _fpfh(pcd, voxel_size, config)
    return np.asarray(pcd.points), np.asarray(feat.data).T.copy()


def _fpfh(pcd: Any, voxel_size: float, config: BaselineConfig) -> Any:
    # The normals come from _cloud (same radius): estimating them again would only repeat the k-NN pass.
    return fpfh(pcd, normal_radius=None, feature_radius=config.feature_radius_mult * voxel_size)


def _prepare(source: Any, target: Any, voxel_size: float, config: BaselineConfig | None) -> tuple[Any, ...]:
    voxel_size, config, src, tgt = _clouds(source, target, voxel_size, config)
    return voxel_size, config, src, tgt, _fpfh(src, voxel_size, config), _fpfh(tgt, voxel_size, config)


def _clouds(source: Any, target: Any, voxel_size: float, config: BaselineConfig | None) -> tuple[Any, ...]:
    voxel_size = _check_voxel(voxel_size)
    config = config or BaselineConfig(voxel_size=voxel_size)
    src = _cloud(_as_numpy(source, "source"), voxel_size, config)
    tgt = _cloud(_as_numpy(target, "target"), voxel_size, config)
    for name, pcd in (("source", src), ("target", tgt)):
        if len(pcd.points) < 3:
            raise ValueError(
                f"{name} has {len(pcd.points)} points after {voxel_size:g} m voxelisation; need at least 3 "
                "(is voxel_size in metres?)"
            )
    return voxel_size, config, src, tgt


def _result(o3d_result: Any, src: Any, tgt: Any, *, mark_inliers: bool, extras: dict[str, Any]) -> RegistrationResult:
    T = torch.tensor(np.array(o3d_result.transformation, dtype=np.float64))
    corr = torch.tensor(np.array(o3d_result.correspondence_set, dtype=np.int64)).reshape(-1, 2)
    logits = torch.ones(corr.shape[0], dtype=torch.float32) if mark_inliers else torch.zeros(corr.shape[0])
    extras = {"fitness": float(o3d_result.fitness), "inlier_rmse": float(o3d_result.inlier_rmse), **extras}
    return RegistrationResult(
        transform=T,
        correspondences=corr,
        inlier_logits=logits,
        source_points=torch.tensor(np.array(src.points, dtype=np.float32)),
        target_points=torch.tensor(np.array(tgt.points, dtype=np.float32)),
        extras=extras,
    )


def fpfh_ransac(
    source: Tensor | np.ndarray,
    target: Tensor | np.ndarray,
    *,
    voxel_size: float,
    max_iterations: int = 1_000_000,
    confidence: float = 0.999,
    seed: int | None = None,
    mutual_filter: bool = False,
    config: BaselineConfig | None = None,
) -> RegistrationResult:
    """FPFH feature matching + RANSAC (Open3D ``registration_ransac_based_on_feature_matching``).

    Args:
        source: ``(N, 3)`` source cloud, metres.
        target: ``(M, 3)`` target cloud, metres.
        voxel_size: voxel edge in metres (5 cm indoor, 30 cm outdoor); radii scale with it.
        max_iterations: RANSAC iterations (1M is the common setting; "4M" variants use 4_000_000).
        confidence: early-stop confidence of Open3D's RANSAC.
        seed: if given, ``o3d.utility.random.seed(seed)`` is called first (Open3D's global RNG!) and RANSAC runs on
            one Open3D thread, so the result is repeatable; ``None``: all threads, results vary.
        mutual_filter: keep only mutual nearest feature matches.
        config: radius/distance multipliers (default: :class:`BaselineConfig` defaults, i.e. indoor ones).

    Returns:
        :class:`RegistrationResult` with float64 ``(4, 4)`` ``T_target_source``, ``correspondences`` ``(K, 2)``
        int64 = RANSAC inlier set (indices into the voxelised ``source_points`` / ``target_points``),
        ``inlier_logits`` all ``+1``.

    Raises:
        ValueError: bad shapes/NaN, non-positive voxel size, too few points after voxelisation, bad iterations.
    """
    _check_ransac(max_iterations, confidence)
    prepared = _prepare(source, target, voxel_size, config)
    return _ransac(prepared, max_iterations=max_iterations, confidence=confidence, seed=seed,
                   mutual_filter=mutual_filter)


def _check_ransac(max_iterations: Any, confidence: Any) -> None:
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 1:
        raise ValueError(f"max_iterations must be a positive integer, got {max_iterations!r}")
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not 0.0 < confidence <= 1.0:
        raise ValueError(f"confidence must be in (0, 1], got {confidence!r}")


def _seed_open3d(seed: int | None) -> None:
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
            raise ValueError(f"seed must be an integer in [0, 2**31) or None, got {seed!r}")
        open3d().utility.random.seed(int(seed))


@contextlib.contextmanager
def _repeatable(seed: int | None) -> Iterator[None]:
    """Seed Open3D's global RNG and, for a seeded call, run Open3D single-threaded: its threads share that RNG,
    so with several of them the draws (and the result) depend on scheduling."""
    if seed is None:
        yield
        return
    _seed_open3d(seed)
    with single_threaded():
        yield


def _ransac(prepared: tuple[Any, ...], *, max_iterations: int, confidence: float, seed: int | None,
            mutual_filter: bool = False) -> RegistrationResult:
    o3d = open3d()
    reg = o3d.pipelines.registration
    voxel_size, config, src, tgt, fs, ft = prepared
    distance = config.ransac_distance_mult * voxel_size
    with _repeatable(seed):
        out = reg.registration_ransac_based_on_feature_matching(
            src, tgt, fs, ft, mutual_filter, distance,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
            reg.RANSACConvergenceCriteria(max_iterations, confidence),
        )
    return _result(out, src, tgt, mark_inliers=True,
                   extras={"method": "fpfh-ransac", "voxel_size": voxel_size, "max_iterations": max_iterations,
                           "confidence": confidence})


def fgr(
    source: Tensor | np.ndarray,
    target: Tensor | np.ndarray,
    *,
    voxel_size: float,
    seed: int | None = None,
    config: BaselineConfig | None = None,
) -> RegistrationResult:
    """Fast Global Registration (Zhou et al. 2016) on FPFH matches.

    Args:
        source: ``(N, 3)`` source cloud, metres.
        target: ``(M, 3)`` target cloud, metres.
        voxel_size: voxel edge in metres; the FGR maximum correspondence distance is
            ``config.ransac_distance_mult * voxel_size``.
        seed: FGR's tuple test samples random correspondence triples from Open3D's global RNG; if given,
            ``o3d.utility.random.seed(seed)`` is called first, so the result no longer depends on what ran
            earlier in the process; the call then runs on one Open3D thread. ``None`` leaves the global RNG alone
            (results vary between calls).
        config: radius/distance multipliers.

    Returns:
        :class:`RegistrationResult` with float64 ``T_target_source`` and FGR's final correspondence set (logits 0:
        FGR does not label inliers).
    """
    return _fgr(_prepare(source, target, voxel_size, config), seed=seed)


def _fgr(prepared: tuple[Any, ...], *, seed: int | None) -> RegistrationResult:
    o3d = open3d()
    reg = o3d.pipelines.registration
    voxel_size, config, src, tgt, fs, ft = prepared
    option = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=config.ransac_distance_mult * voxel_size)
    with _repeatable(seed):
        out = reg.registration_fgr_based_on_feature_matching(src, tgt, fs, ft, option)
    return _result(out, src, tgt, mark_inliers=False, extras={"method": "fgr", "voxel_size": voxel_size})


def icp_refine(
    source: Tensor | np.ndarray,
    target: Tensor | np.ndarray,
    init: Tensor | np.ndarray,
    *,
    voxel_size: float,
    point_to_plane: bool = True,
    max_iterations: int = 50,
    config: BaselineConfig | None = None,
) -> RegistrationResult:
    """Refine an initial ``T_target_source`` with ICP (point-to-plane by default) on voxelised clouds.

    Args:
        source: ``(N, 3)`` source cloud, metres.
        target: ``(M, 3)`` target cloud, metres.
        init: ``(4, 4)`` initial ``T_target_source`` (source → target, ``y = R x + t``).
        voxel_size: voxel edge in metres; max correspondence distance ``config.icp_distance_mult * voxel_size``.
        point_to_plane: point-to-plane (needs target normals, estimated here) or point-to-point.
        max_iterations: ICP iterations.
        config: multipliers.

    Returns:
        :class:`RegistrationResult` with the refined float64 transform and ICP's inlier correspondences (logits
        ``+1``).
    """
    init_np = np.asarray(init.detach().cpu().double().numpy() if isinstance(init, Tensor) else init, dtype=np.float64)
    if init_np.shape != (4, 4) or not np.isfinite(init_np).all():
        raise ValueError(f"init must be a finite (4, 4) transform, got shape {init_np.shape}")
    voxel_size = _check_voxel(voxel_size)
    config = config or BaselineConfig(voxel_size=voxel_size)
    src = _cloud(_as_numpy(source, "source"), voxel_size, config)
    tgt = _cloud(_as_numpy(target, "target"), voxel_size, config)
    return _icp(src, tgt, init_np, voxel_size, config, point_to_plane=point_to_plane, max_iterations=max_iterations)


def _icp(src: Any, tgt: Any, init_np: np.ndarray, voxel_size: float, config: BaselineConfig, *,
         point_to_plane: bool = True, max_iterations: int = 50) -> RegistrationResult:
    o3d = open3d()
    reg = o3d.pipelines.registration
    estimation = (reg.TransformationEstimationPointToPlane() if point_to_plane
                  else reg.TransformationEstimationPointToPoint(False))
    out = reg.registration_icp(src, tgt, config.icp_distance_mult * voxel_size, init_np, estimation,
                               reg.ICPConvergenceCriteria(max_iteration=max_iterations))
    return _result(out, src, tgt, mark_inliers=True, extras={"method": "icp", "voxel_size": voxel_size})


def register_fpfh(
    source: Tensor | np.ndarray,
    target: Tensor | np.ndarray,
    *,
    kind: str,
    voxel_size: float,
    config: BaselineConfig | None = None,
    seed: int | None = None,
    max_iterations: int = 1_000_000,
    confidence: float = 0.999,
    icp: bool = False,
) -> RegistrationResult:
    """FPFH + RANSAC (``kind="ransac"``) or FGR (``kind="fgr"``), optionally refined by point-to-plane ICP, with
    each cloud voxelised and its normals estimated **once** for all stages (what the CLI's classical methods run).

    Same arguments and results as :func:`fpfh_ransac` / :func:`fgr` / :func:`icp_refine`; with ``icp=True`` the
    coarse transform is kept in ``extras["coarse_transform"]``. ICP runs on the same voxelised clouds, so the
    result equals ``icp_refine(source, target, coarse, ...)`` without recomputing them.

    Raises:
        ValueError: unknown ``kind`` or any error of the functions above.
    """
    if kind not in ("ransac", "fgr"):
        raise ValueError(f"kind must be 'ransac' or 'fgr', got {kind!r}")
    if kind == "ransac":
        _check_ransac(max_iterations, confidence)
    prepared = _prepare(source, target, voxel_size, config)
    if kind == "fgr":
        result = _fgr(prepared, seed=seed)
    else:
        result = _ransac(prepared, max_iterations=max_iterations, confidence=confidence, seed=seed)
    if not icp:
        return result
    voxel_size, config, src, tgt = prepared[:4]
    coarse = result.transform
    refined = _icp(src, tgt, coarse.numpy(), voxel_size, config)
    refined.extras["coarse_transform"] = coarse
    return refined
