"""Multiway registration: a sequence of fragments registered pairwise, then made consistent by a pose graph.

This is the scene-reconstruction experiment of Point-TTA (after Choi, Zhou and Koltun's "Robust Reconstruction of
Indoor Scenes"): consecutive fragments give *odometry* edges, other overlapping pairs give *loop closures*, and
Open3D's global optimisation (Levenberg-Marquardt with line processes) prunes the loop closures that disagree with
the rest and spreads the odometry drift over the trajectory.

* :func:`synthetic_trajectory` scans one synthetic scene along a smooth sensor path (a :class:`Trajectory`);
* :func:`multiway_register` registers the chosen pairs with any ``RegistrationPair -> RegistrationResult``
  callable (a :func:`pcr_tta.methods.build_method` method, a :class:`~pcr_tta.TTAWrapper`'s ``register``, ...)
  and optimises the pose graph (a :class:`MultiwayResult`);
* :func:`absolute_trajectory_error` compares a trajectory with the ground truth (a :class:`TrajectoryError`).

Conventions: poses are ``T_world_fragment`` ``(F, 4, 4)`` float64, column convention ``y = R x + t``, mapping
fragment points into the world frame; an edge ``(i, j)`` with ``i < j`` registers *source* fragment ``i`` onto
*target* fragment ``j`` and stores ``T_target_source`` (``T_j_i``), as Open3D's ``PoseGraphEdge(i, j, T_j_i)``
expects. Fragments are ``(N_i, 3)`` float32 metres, each in its own sensor frame. Open3D and SciPy are imported
on first use only.
"""

from __future__ import annotations

import math
import numbers
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from ._checks import as_points_tensor, check_transform
from .metrics import rotation_error
from .types import RegistrationPair, RegistrationResult

if TYPE_CHECKING:  # the synthetic generator imports Open3D; only the annotation needs it here
    from .data.synthetic import DomainConfig

__all__ = [
    "Trajectory",
    "MultiwayEdge",
    "MultiwayResult",
    "TrajectoryError",
    "EDGE_RULES",
    "synthetic_trajectory",
    "multiway_register",
    "absolute_trajectory_error",
]

#: Named edge sets of :func:`multiway_register`.
EDGE_RULES = ("consecutive", "consecutive+loops")

Register = Callable[[RegistrationPair], RegistrationResult]


# ------------------------------------------------------------------------------------------------ trajectories


@dataclass
class Trajectory:
    """Fragments of one scene scanned along a sensor path, with their ground-truth poses.

    Attributes:
        fragments: ``F`` clouds, each ``(N_i, 3)`` float32 in its own sensor frame, metres.
        T_world_fragment: ``(F, 4, 4)`` float64 ground-truth poses (``y = R x + t``, fragment → world); the world
            is the synthetic scene's frame (z up, metres), not fragment 0.
        domain: the synthetic domain's name.
        seed: the seed the trajectory was generated from.
        overlap: ``(F, F)`` float64; ``overlap[i, j]`` is the fraction of fragment ``i``'s points with a point of
            fragment ``j`` within ``overlap_radius`` under the ground truth (``measure_overlap``; diagonal 1).
        overlap_radius: metres.
        meta: ``scene``, ``sensor``, ``config_hash`` (the domain's fingerprint) and ``scene_seed``.
    """

    fragments: list[Tensor]
    T_world_fragment: Tensor
    domain: str
    seed: int
    overlap: Tensor
    overlap_radius: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.fragments)

    def T_target_source(self, source: int, target: int) -> Tensor:
        """``(4, 4)`` float64 ground truth mapping fragment ``source`` into fragment ``target``'s frame."""
        T = self.T_world_fragment
        return torch.linalg.inv(T[target]) @ T[source]

    def pair(self, source: int, target: int) -> RegistrationPair:
        """Fragments ``source`` and ``target`` as a :class:`~pcr_tta.types.RegistrationPair` with its ground truth."""
        n = len(self.fragments)
        for name, k in (("source", source), ("target", target)):
            if isinstance(k, bool) or not isinstance(k, numbers.Integral) or not 0 <= k < n:
                raise ValueError(f"{name} must be a fragment index in [0, {n}), got {k!r}")
        return RegistrationPair(
            self.fragments[source], self.fragments[target], self.T_target_source(source, target),
            {"name": f"{self.domain}-{self.seed}:{source}->{target}", "domain": self.domain,
             "overlap": float(self.overlap[source, target]), "source_index": int(source),
             "target_index": int(target)},
        )


def _check_int(value: Any, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _check_real(value: Any, name: str, *, low: float = 0.0, high: float = math.inf, open_low: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    value = float(value)
    if not ((value > low) if open_low else (value >= low)) or value > high:
        raise ValueError(f"{name} must lie in {'(' if open_low else '['}{low:g}, {high:g}], got {value!r}")
    return value


def synthetic_trajectory(
    domain: str | DomainConfig = "indoor-varied",
    fragments: int = 6,
    seed: int = 0,
    *,
    orbit_step_deg: float | None = None,
    drive_step_m: float = 8.0,
    overlap_range: tuple[float, float] = (0.4, 0.85),
    max_tries: int = 16,
) -> Trajectory:
    """Scan one synthetic scene along a smooth sensor path, deterministically from ``(domain, fragments, seed)``.

    The scene, sensor, ray casting and per-scan corruption (range noise, quantisation, dropout, voxelisation,
    outliers) are those of :func:`pcr_tta.data.synthetic.make_pair`, so each fragment looks like one of that
    domain's scans; the scene is the one ``make_pair(domain, seed)`` scans. The path depends on the scene kind:

    * indoor: the camera walks a circle inside the room, looking across it (towards and past the circle's
      centre), ``orbit_step_deg`` (default 30) degrees along the circle per fragment, with smoothly varying
      height, pitch and roll. Non-consecutive fragments overlap too (loop closures; 12 fragments go once
      round).
    * outdoor: the LiDAR drives along the street, ``drive_step_m`` metres per fragment, weaving in its lane.
    * object: the camera orbits the object at a fixed distance and smoothly varying elevation,
      ``orbit_step_deg`` (default 45) degrees per fragment.

    Up to ``max_tries`` paths are drawn; the first whose consecutive overlaps (``overlap[k + 1, k]``) all lie in
    ``overlap_range`` is kept, else the one that misses it least. With the defaults, 6-fragment ``indoor-varied``
    trajectories (seeds 0-19) have consecutive overlaps of 41-81 % (median 62 %) and 0-7 (median 3)
    non-consecutive pairs overlapping by more than 20 % both ways; one takes about 0.1 s.

    Args:
        domain: a name from :data:`pcr_tta.data.DOMAINS` or a :class:`~pcr_tta.data.DomainConfig`.
        fragments: number of fragments ``F`` (>= 2).
        seed: non-negative integer; the same arguments give bit-identical trajectories.
        orbit_step_deg: indoor and object paths: degrees along the orbit between consecutive fragments, in
            (0, 180]; ``None``: 30 indoor, 45 object.
        drive_step_m: outdoor paths: metres driven between consecutive fragments (> 0); the whole path must fit
            in the street (160 m, 20 m margins).
        overlap_range: ``(min, max)`` wanted consecutive overlap, fractions in ``[0, 1]``.
        max_tries: paths drawn at most (>= 1).

    Returns:
        A :class:`Trajectory`.

    Raises:
        ValueError: an unknown domain or a bad argument (named in the message).
        pcr_tta.data.synthetic.PairGenerationError: no path gave every fragment the domain's ``min_points``.
    """
    from .data import synthetic as syn

    cfg = syn.get_domain(domain)
    fragments = _check_int(fragments, "fragments", 2)
    seed = syn._check_seed(seed)
    if orbit_step_deg is None:
        orbit_step_deg = 45.0 if cfg.scene == "object" else 30.0
    orbit_step = math.radians(_check_real(orbit_step_deg, "orbit_step_deg", high=180.0))
    drive_step = _check_real(drive_step_m, "drive_step_m")
    lo, hi = syn._range_pair(overlap_range, "overlap_range", 0.0, 1.0)
    max_tries = _check_int(max_tries, "max_tries", 1)

    scene = syn._scene_for(cfg, seed // cfg.pairs_per_scene)
    if cfg.scene == "outdoor":
        span = drive_step * (fragments - 1)
        if span > scene.info["length"] - 40.0:
            raise ValueError(f"an outdoor path of {fragments} fragments {drive_step:g} m apart ({span:g} m) does not "
                             f"fit the {scene.info['length']:g} m street; use fewer fragments or a smaller "
                             "drive_step_m")
    sensor = cfg.make_sensor()
    dirs = syn._directions(sensor)
    # Streams apart from make_pair's ([seed, 0x71E3], [seed, 0x2015E]): a trajectory is not a pair of that seed.
    rng_path = np.random.default_rng([seed, fragments, 0x7A3C])
    rng_noise = np.random.default_rng([seed, fragments, 0x2015F])
    best: tuple[tuple[float, float], list[np.ndarray], np.ndarray, np.ndarray, float] | None = None
    for _ in range(max_tries):
        poses = _path(cfg, scene, fragments, orbit_step, drive_step, rng_path)
        clouds = [syn._finalize(cfg, syn._cast(cfg, scene.raycaster, sensor, T, dirs, rng_noise), rng_noise)
                  for T in poses]
        # make_pair's rule (the domain's overlap_radius, else 1.5 x max(voxel, point spacing)) over all fragments.
        radius = cfg.overlap_radius or 1.5 * max(cfg.voxel_size or 0.0, max(_spacing(c) for c in clouds))
        overlap = _overlap_matrix(clouds, poses, radius)
        consecutive = np.array([overlap[k + 1, k] for k in range(fragments - 1)])
        short = sum(max(cfg.min_points - c.shape[0], 0) for c in clouds)
        miss = float(np.maximum(lo - consecutive, 0).sum() + np.maximum(consecutive - hi, 0).sum())
        score = (float(short), miss)
        if best is None or score < best[0]:
            best = (score, clouds, np.stack(poses), overlap, radius)
        if score == (0.0, 0.0):
            break
    assert best is not None
    (short, _), clouds, poses_arr, overlap, radius = best
    if short > 0:
        counts = [c.shape[0] for c in clouds]
        raise syn.PairGenerationError(f"{cfg.name} seed {seed}: no path in {max_tries} tries gave every fragment "
                                      f">= {cfg.min_points} points (best: {counts})")
    return Trajectory(
        fragments=[torch.from_numpy(c.astype(np.float32)) for c in clouds],
        T_world_fragment=torch.from_numpy(poses_arr),
        domain=cfg.name,
        seed=seed,
        overlap=torch.from_numpy(overlap),
        overlap_radius=float(radius),
        meta={"scene": cfg.scene, "sensor": cfg.sensor, "config_hash": cfg.fingerprint(),
              "scene_seed": seed // cfg.pairs_per_scene},
    )


def _spacing(points: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    if points.shape[0] < 2:
        return 0.0
    d, _ = cKDTree(points).query(points[:: max(1, points.shape[0] // 512)], k=2)
    return float(np.median(d[:, 1]))


def _overlap_matrix(clouds: list[np.ndarray], poses: list[np.ndarray], radius: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    world = [c @ T[:3, :3].T + T[:3, 3] for c, T in zip(clouds, poses)]
    trees = [cKDTree(w) for w in world]
    n = len(clouds)
    out = np.eye(n)
    for i in range(n):
        for j in range(n):
            if i != j and world[i].shape[0] and world[j].shape[0]:
                d, _ = trees[j].query(world[i], k=1, distance_upper_bound=radius)
                out[i, j] = float(np.mean(d <= radius))
    return out


def _smooth(rng: np.random.Generator, n: int, amplitude: float, rate: float) -> np.ndarray:
    """``amplitude * sin(phase + rate * k)`` for k < n: smooth per-fragment wobble with a random phase."""
    return amplitude * np.sin(rng.uniform(-np.pi, np.pi) + rate * np.arange(n))


def _path(cfg: Any, scene: Any, n: int, orbit_step: float, drive_step: float,
          rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` sensor poses ``T_world_sensor`` (4x4 float64) along one smooth path through ``scene``."""
    from .data import synthetic as syn
    from .data.scenes import ground_height
    from .data.sensors import lidar_pose, look_at_camera

    direction = 1.0 if rng.random() < 0.5 else -1.0
    if cfg.scene == "indoor":
        W, D, _ = scene.info["size"]
        theta = rng.uniform(-np.pi, np.pi) + direction * orbit_step * np.arange(n)
        height, pitch = 1.5 + _smooth(rng, n, 0.1, 0.7), np.radians(-20.0 + _smooth(rng, n, 5.0, 0.6))
        yaw_wobble, roll = _smooth(rng, n, np.radians(8.0), 0.5), np.radians(_smooth(rng, n, 2.0, 0.4))
        radius_wobble = 1.0 + _smooth(rng, n, 0.1, 0.8)
        best_eyes, best_free = None, -1
        # A circle whose every eye is in free space (not inside furniture); shrink it if the room is cluttered.
        for attempt in range(96):
            rho = rng.uniform(0.15, 0.3) * min(W, D) * (0.5 if attempt >= 48 else 1.0)
            margin = 0.35 + 1.1 * rho
            c = np.array([rng.uniform(min(margin, W / 2), max(W - margin, W / 2)),
                          rng.uniform(min(margin, D / 2), max(D - margin, D / 2))])
            eyes = np.stack([c[0] + rho * radius_wobble * np.cos(theta), c[1] + rho * radius_wobble * np.sin(theta),
                             height], axis=1)
            free = sum(syn._indoor_free(scene, e) for e in eyes)
            if free > best_free:
                best_eyes, best_free = eyes, free
            if free == n:
                break
        assert best_eyes is not None
        return [syn._indoor_camera(e, th + np.pi + yw, p, r)
                for e, th, yw, p, r in zip(best_eyes, theta, yaw_wobble, pitch, roll)]
    if cfg.scene == "outdoor":
        half = scene.info["length"] / 2 - 20.0
        span = drive_step * (n - 1)
        start = rng.uniform(-half, half - span) if span < 2 * half else -half
        xs = start + drive_step * np.arange(n)
        if direction < 0:
            xs = xs[::-1]
        lane = max(scene.info["road_half_width"] - 2.4, 0.3)
        ys = np.clip(rng.uniform(-lane, lane) * 0.5 + _smooth(rng, n, 0.5 * lane, 0.5), -lane, lane)
        yaw = (0.0 if direction > 0 else np.pi) + _smooth(rng, n, np.radians(3.0), 0.5)
        pitch, roll = np.radians(_smooth(rng, n, 0.5, 0.7)), np.radians(_smooth(rng, n, 0.5, 0.9))
        out = []
        for x, y, a, p, r in zip(xs, ys, yaw, pitch, roll):
            pos = np.array([x, y, 1.73 + float(ground_height(scene.info, x, y))])
            out.append(lidar_pose(pos, a, p, r))
        return out
    diameter = scene.info["diameter"]
    half_v = math.atan(math.tan(math.radians(cfg.fov_deg) / 2) * cfg.image_height / cfg.image_width)
    dist = (diameter / 2) / math.sin(half_v) * rng.uniform(*cfg.object_distance_factor)
    az = rng.uniform(-np.pi, np.pi) + direction * orbit_step * np.arange(n)
    el = np.radians(rng.uniform(10.0, 40.0) + _smooth(rng, n, 5.0, 0.6))
    roll = np.radians(_smooth(rng, n, 5.0, 0.5))
    views = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    return [look_at_camera(v * dist, np.zeros(3), roll=r) for v, r in zip(views, roll)]


# ------------------------------------------------------------------------------------------------ registration


@dataclass
class MultiwayEdge:
    """One registered pair of a multiway registration.

    Attributes:
        source: index of the source fragment (the smaller one).
        target: index of the target fragment.
        kind: ``"odometry"`` (consecutive fragments) or ``"loop"`` (a loop-closure candidate).
        status: ``"odometry"``; for loops ``"kept"`` (in the graph, survived the optimisation), ``"pruned"`` (in
            the graph, removed by the optimisation), ``"rejected"`` (estimated overlap below ``min_overlap``,
            never added) or ``"failed"`` (``register`` raised or returned an unusable transform; see ``error``).
        T_target_source: ``(4, 4)`` float64 pairwise estimate (source → target), ``None`` when failed.
        overlap: estimated overlap: source points of the voxelised fragments with a target point within the
            correspondence distance under the estimate, divided by the smaller fragment's point count (the loop
            test of Open3D's reconstruction system; an estimate, not the ground truth), ``nan`` when failed.
        information: ``(6, 6)`` float64 information matrix of the edge, ``None`` when failed.
        confidence: line-process weight after the optimisation, in ``[0, 1]`` (1 for odometry edges, which the
            optimisation never down-weights); ``nan`` for edges not in the final graph (pruned, rejected, failed).
        seconds: wall time of the ``register`` call.
        error: why the edge failed (empty otherwise).
    """

    source: int
    target: int
    kind: str
    status: str
    T_target_source: Tensor | None
    overlap: float
    information: Tensor | None
    seconds: float
    confidence: float = math.nan
    error: str = ""


@dataclass
class MultiwayResult:
    """Output of :func:`multiway_register`.

    Attributes:
        T_world_fragment: ``(F, 4, 4)`` float64 optimised poses (fragment → world); the world is fragment 0's
            frame, so ``T_world_fragment[0]`` is the identity.
        T_world_fragment_odometry: ``(F, 4, 4)`` float64 poses chained from the odometry edges alone (no
            optimisation, no loop closures), same world.
        edges: every registered pair, in registration order (odometry edges first).
        seconds: total wall time (registration, information matrices and optimisation).
        optimization_seconds: wall time of the pose-graph optimisation.
    """

    T_world_fragment: Tensor
    T_world_fragment_odometry: Tensor
    edges: list[MultiwayEdge]
    seconds: float
    optimization_seconds: float

    @property
    def pruned(self) -> list[tuple[int, int]]:
        """``(source, target)`` of the loop closures the optimisation pruned."""
        return [(e.source, e.target) for e in self.edges if e.status == "pruned"]

    @property
    def loop_closures(self) -> list[tuple[int, int]]:
        """``(source, target)`` of the loop closures that survived the optimisation."""
        return [(e.source, e.target) for e in self.edges if e.status == "kept"]


def _check_fragments(fragments: Any) -> list[Tensor]:
    if isinstance(fragments, (Tensor, np.ndarray)) or not isinstance(fragments, Sequence):
        raise TypeError(f"fragments must be a list of (N, 3) point clouds, got {type(fragments).__name__}")
    if len(fragments) < 2:
        raise ValueError(f"fragments must hold at least 2 point clouds, got {len(fragments)}")
    out = []
    for k, f in enumerate(fragments):
        out.append(as_points_tensor(f, f"fragments[{k}]").detach().cpu())
    return out


def _check_edges(edges: Any, n: int, max_loop_gap: int | None) -> list[tuple[int, int]]:
    if isinstance(edges, str):
        if edges not in EDGE_RULES:
            raise ValueError(f"edges must be one of {EDGE_RULES} or a list of (i, j) pairs, got {edges!r}")
        pairs = [(k, k + 1) for k in range(n - 1)]
        if edges == "consecutive+loops":
            gap = n - 1 if max_loop_gap is None else max_loop_gap
            pairs += [(i, j) for i in range(n) for j in range(i + 2, n) if j - i <= gap]
        return pairs
    if isinstance(edges, (np.ndarray, Tensor)):
        edges = edges.tolist()
    if not isinstance(edges, Sequence):
        raise TypeError(f"edges must be one of {EDGE_RULES} or a list of (i, j) pairs, got {type(edges).__name__}")
    seen: set[tuple[int, int]] = set()
    for e in edges:
        if (not isinstance(e, Sequence) or isinstance(e, str) or len(e) != 2
                or any(isinstance(v, bool) or not isinstance(v, numbers.Integral) for v in e)):
            raise ValueError(f"edges must be (i, j) pairs of fragment indices, got {e!r}")
        i, j = int(e[0]), int(e[1])
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"edge {(i, j)} is out of range: fragment indices lie in [0, {n})")
        if i == j:
            raise ValueError(f"edge {(i, j)} joins a fragment to itself")
        key = (min(i, j), max(i, j))
        if key in seen:
            raise ValueError(f"edge {key} is given twice (edges are undirected: (i, j) and (j, i) are one pair)")
        seen.add(key)
    missing = [(k, k + 1) for k in range(n - 1) if (k, k + 1) not in seen]
    if missing:
        raise ValueError(f"edges must include every consecutive pair (k, k + 1), the odometry chain; missing "
                         f"{missing[:5]}{' ...' if len(missing) > 5 else ''}")
    # Odometry first: a failure there is fatal and should surface before the loops' work is spent.
    return sorted(seen, key=lambda e: (e[1] - e[0] != 1, e))


def _orthonormalise(T: Tensor) -> Tensor:
    # float32 solvers return rotations orthonormal to ~1e-6; chained over many fragments the error would grow.
    # (check_transform has refused reflections, so the nearest orthogonal matrix U Vh is a rotation.)
    U, _, Vh = torch.linalg.svd(T[:3, :3])
    out = T.clone()
    out[:3, :3] = U @ Vh
    out[3] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype)
    return out


def _estimate(register: Register, pair: RegistrationPair) -> Tensor:
    result = register(pair)
    T = getattr(result, "transform", None)
    if not isinstance(T, Tensor):
        raise TypeError(f"register must return a RegistrationResult (with a (4, 4) .transform tensor), got "
                        f"{type(result).__name__}")
    T = T.detach().to(device="cpu", dtype=torch.float64)
    check_transform(T, "register(...).transform")
    return _orthonormalise(T)


def multiway_register(
    fragments: Sequence[Tensor | np.ndarray],
    register: Register,
    *,
    edges: str | Sequence[tuple[int, int]] = "consecutive+loops",
    voxel_size: float = 0.05,
    max_correspondence_distance: float | None = None,
    min_overlap: float = 0.3,
    max_loop_gap: int | None = None,
    edge_prune_threshold: float = 0.25,
    preference_loop_closure: float = 1.0,
    name: str = "fragments",
    progress: bool = False,
) -> MultiwayResult:
    """Register fragments pairwise with ``register`` and make the poses consistent with a pose graph.

    Every chosen pair ``(i, j)``, ``i < j``, is registered as ``register(RegistrationPair(fragments[i],
    fragments[j]))`` (source ``i``, target ``j``; no ground truth; ``meta`` holds ``name`` =
    ``"{name}:{i}->{j}"``, ``source_index``, ``target_index`` and ``edge_kind``). Consecutive pairs become
    odometry edges; the others are loop-closure candidates, added as *uncertain* edges when their estimated
    overlap reaches ``min_overlap``. Information matrices come from
    ``o3d.pipelines.registration.get_information_matrix_from_point_clouds`` on the fragments voxelised at
    ``voxel_size``; the graph is optimised by ``global_optimization`` (Levenberg-Marquardt, default convergence
    criteria) with fragment 0 as the reference node, which prunes loop closures whose line-process weight falls
    below ``edge_prune_threshold``.

    Args:
        fragments: ``F >= 2`` clouds ``(N_i, 3)`` (tensors or numpy arrays, metres), each in its own frame.
        register: any ``RegistrationPair -> RegistrationResult`` callable, e.g. ``build_method("fpfh-ransac")``
            or ``build_method("pointdsc-indoor", tta=True)``; its ``transform`` must be ``T_target_source``.
        edges: ``"consecutive+loops"`` (default: consecutive pairs plus every pair at most ``max_loop_gap``
            apart), ``"consecutive"`` (odometry only) or an explicit list of ``(i, j)`` pairs, which must include
            every ``(k, k + 1)``.
        voxel_size: voxel for the information matrices and overlap estimates, metres (5 cm indoor, 30 cm outdoor).
        max_correspondence_distance: correspondence distance of the information matrices, overlap estimates and
            the optimisation, metres; ``None``: ``1.5 * voxel_size`` (Open3D's multiway tutorial).
        min_overlap: a loop-closure candidate joins the graph when its estimated overlap is at least this, in
            ``[0, 1]`` (0: every candidate that registered).
        max_loop_gap: with ``"consecutive+loops"``, only pairs with ``j - i <= max_loop_gap`` are candidates
            (``None``: all pairs; registration cost grows as ``F^2``).
        edge_prune_threshold: line-process weight below which the optimisation prunes a loop closure, in (0, 1).
        preference_loop_closure: weight of the loop closures against the odometry in the optimisation (> 0).
        name: prefix of the pairs' names (classical methods derive their per-pair seeds from names).
        progress: show a tqdm bar over the pairwise registrations.

    Returns:
        A :class:`MultiwayResult`. A loop-closure candidate on which ``register`` raises, or returns a non-finite
        or non-rigid transform, is recorded with status ``"failed"`` and left out.

    Raises:
        TypeError / ValueError: bad fragments (fewer than 2, wrong shape, NaN), edges (out of range, duplicated,
            missing a consecutive pair) or settings, each named in the message.
        RuntimeError: registering an odometry edge failed (the chain cannot be built); the cause is chained.
    """
    from ._open3d import open3d, point_cloud

    started = time.perf_counter()
    clouds = _check_fragments(fragments)
    n = len(clouds)
    if not callable(register):
        raise TypeError(f"register must be a callable RegistrationPair -> RegistrationResult, got "
                        f"{type(register).__name__}")
    voxel_size = _check_real(voxel_size, "voxel_size")
    distance = (1.5 * voxel_size if max_correspondence_distance is None
                else _check_real(max_correspondence_distance, "max_correspondence_distance"))
    min_overlap = _check_real(min_overlap, "min_overlap", high=1.0, open_low=False)
    if max_loop_gap is not None:
        max_loop_gap = _check_int(max_loop_gap, "max_loop_gap", 2)
    edge_prune_threshold = _check_real(edge_prune_threshold, "edge_prune_threshold", high=1.0)
    preference_loop_closure = _check_real(preference_loop_closure, "preference_loop_closure")
    if not isinstance(name, str):
        raise TypeError(f"name must be a string, got {type(name).__name__}")
    pairs = _check_edges(edges, n, max_loop_gap)

    o3d = open3d()
    reg = o3d.pipelines.registration
    pcds = [point_cloud(c.double().numpy()).voxel_down_sample(voxel_size) for c in clouds]

    from tqdm.auto import tqdm

    records: list[MultiwayEdge] = []
    for i, j in tqdm(pairs, desc=f"{name}: pairwise", disable=not progress, dynamic_ncols=True):
        kind = "odometry" if j == i + 1 else "loop"
        pair = RegistrationPair(clouds[i], clouds[j], None, {"name": f"{name}:{i}->{j}", "source_index": i,
                                                            "target_index": j, "edge_kind": kind})
        t0 = time.perf_counter()
        try:
            T = _estimate(register, pair)
        except Exception as exc:  # noqa: BLE001 - one bad loop closure must not end the reconstruction
            seconds = time.perf_counter() - t0
            if kind == "odometry":
                raise RuntimeError(f"registering odometry edge ({i}, {j}) failed: {type(exc).__name__}: {exc}") from exc
            records.append(MultiwayEdge(i, j, kind, "failed", None, math.nan, None, seconds,
                                        error=f"{type(exc).__name__}: {exc}"))
            continue
        seconds = time.perf_counter() - t0
        info = np.asarray(reg.get_information_matrix_from_point_clouds(pcds[i], pcds[j], distance, T.numpy()))
        # info[5, 5] counts the correspondences within `distance`.
        overlap = float(info[5, 5]) / max(min(len(pcds[i].points), len(pcds[j].points)), 1)
        status = "odometry" if kind == "odometry" else ("kept" if overlap >= min_overlap else "rejected")
        records.append(MultiwayEdge(i, j, kind, status, T, overlap, torch.from_numpy(info.copy()), seconds))

    # Chain the odometry: T_world_{k+1} = T_world_k @ inv(T_{k+1,k}).
    odometry = [torch.eye(4, dtype=torch.float64)]
    by_pair = {(e.source, e.target): e for e in records}
    for k in range(n - 1):
        step = by_pair[(k, k + 1)].T_target_source
        assert step is not None
        odometry.append(odometry[-1] @ torch.linalg.inv(step))
    T_odometry = torch.stack(odometry)

    graph = reg.PoseGraph()
    for T in T_odometry:
        graph.nodes.append(reg.PoseGraphNode(T.numpy().copy()))
    in_graph = [e for e in records if e.status in ("odometry", "kept")]
    for e in in_graph:
        assert e.T_target_source is not None and e.information is not None
        graph.edges.append(reg.PoseGraphEdge(e.source, e.target, e.T_target_source.numpy().copy(),
                                             e.information.numpy().copy(), uncertain=e.kind == "loop"))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=distance,
                                          edge_prune_threshold=edge_prune_threshold,
                                          preference_loop_closure=preference_loop_closure, reference_node=0)
    t0 = time.perf_counter()
    # Open3D logs every LM iteration at Info/Debug level; callers want the result, not the log.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    optimization_seconds = time.perf_counter() - t0
    # global_optimization drops the pruned loop closures from the graph it returns.
    remaining = {(int(e.source_node_id), int(e.target_node_id)): float(e.confidence) for e in graph.edges}
    for e in in_graph:
        if (e.source, e.target) in remaining:
            e.confidence = remaining[(e.source, e.target)]
        else:
            e.status = "pruned"
    poses = torch.from_numpy(np.stack([np.asarray(node.pose) for node in graph.nodes]))
    # The reference node is held fixed, but re-anchoring makes "fragment 0 = world" exact, not approximate.
    poses = torch.linalg.inv(poses[0]) @ poses
    return MultiwayResult(T_world_fragment=poses, T_world_fragment_odometry=T_odometry, edges=records,
                          seconds=time.perf_counter() - started, optimization_seconds=optimization_seconds)


# ------------------------------------------------------------------------------------------------ evaluation


@dataclass
class TrajectoryError:
    """Absolute trajectory error of an estimate against the ground truth (see :func:`absolute_trajectory_error`).

    Attributes:
        translation_rmse: root mean square of the per-fragment position errors, metres.
        rotation_mean_deg: mean of the per-fragment rotation errors, degrees.
        translation_errors: ``(F,)`` float64 position error of each fragment, metres.
        rotation_errors: ``(F,)`` float64 rotation error of each fragment, degrees.
        align: the alignment used, ``"first"`` or ``"umeyama"``.
    """

    translation_rmse: float
    rotation_mean_deg: float
    translation_errors: Tensor
    rotation_errors: Tensor
    align: str


def _as_poses(T: Any, name: str) -> Tensor:
    if isinstance(T, np.ndarray):
        if T.dtype.kind not in "fiu":
            raise TypeError(f"{name} must be a numeric array, got dtype {T.dtype}")
        T = torch.from_numpy(np.asarray(T, dtype=np.float64))
    if not isinstance(T, Tensor):
        raise TypeError(f"{name} must be a (F, 4, 4) tensor or numpy array, got {type(T).__name__}")
    if T.dim() != 3 or tuple(T.shape[1:]) != (4, 4):
        raise ValueError(f"{name} must have shape (F, 4, 4), got {tuple(T.shape)}")
    if T.shape[0] == 0:
        raise ValueError(f"{name} holds no poses")
    T = T.detach().to(device="cpu", dtype=torch.float64)
    for k in range(T.shape[0]):
        check_transform(T[k], f"{name}[{k}]")
    return T


def absolute_trajectory_error(T_est: Tensor | np.ndarray, T_gt: Tensor | np.ndarray, *,
                              align: str = "first") -> TrajectoryError:
    """Absolute trajectory error (ATE) of estimated poses against ground-truth poses.

    The two trajectories may live in different world frames (a multiway result's world is fragment 0, a
    synthetic trajectory's is the scene), so the estimate is first aligned to the ground truth:

    * ``align="first"`` (default): by the first pose, ``A = T_gt[0] @ inv(T_est[0])``; equivalently both
      sequences are expressed relative to fragment 0, so fragment 0's errors are 0 by construction and the
      errors measure drift from it.
    * ``align="umeyama"``: by the rigid transform (rotation and translation, no scale; Umeyama / Kabsch) that
      best fits the estimated sensor positions to the true ones in the least-squares sense, as in the TUM RGB-D
      benchmark; it needs at least 3 poses, and positions on one line leave the rotation about it arbitrary.

    Then, per fragment ``k``: position error ``||t(A T_est[k]) - t(T_gt[k])||`` (metres) and rotation error (the
    geodesic angle of :func:`pcr_tta.metrics.rotation_error`, degrees); ``translation_rmse`` is the RMS of the
    position errors and ``rotation_mean_deg`` the mean rotation error, both over all ``F`` fragments.

    Args:
        T_est: ``(F, 4, 4)`` estimated ``T_world_fragment`` (tensor or numpy; any float dtype).
        T_gt: ``(F, 4, 4)`` ground-truth ``T_world_fragment``.
        align: ``"first"`` or ``"umeyama"``.

    Returns:
        A :class:`TrajectoryError` (float64).

    Raises:
        TypeError / ValueError: bad shapes, different lengths, non-rigid or non-finite poses, unknown ``align``.
    """
    if align not in ("first", "umeyama"):
        raise ValueError(f"align must be 'first' or 'umeyama', got {align!r}")
    est, gt = _as_poses(T_est, "T_est"), _as_poses(T_gt, "T_gt")
    if est.shape[0] != gt.shape[0]:
        raise ValueError(f"T_est has {est.shape[0]} poses but T_gt has {gt.shape[0]}")
    if align == "first":
        A = gt[0] @ torch.linalg.inv(est[0])
    else:
        if est.shape[0] < 3:
            raise ValueError(f"align='umeyama' needs at least 3 poses, got {est.shape[0]}")
        p, q = est[:, :3, 3], gt[:, :3, 3]
        mp, mq = p.mean(0), q.mean(0)
        U, _, Vh = torch.linalg.svd((p - mp).T @ (q - mq))
        S = torch.eye(3, dtype=torch.float64)
        S[2, 2] = torch.sign(torch.det(Vh.T @ U.T))
        R = Vh.T @ S @ U.T
        A = torch.eye(4, dtype=torch.float64)
        A[:3, :3], A[:3, 3] = R, mq - R @ mp
    aligned = A @ est
    te = (aligned[:, :3, 3] - gt[:, :3, 3]).norm(dim=1)
    re = rotation_error(aligned, gt)
    return TrajectoryError(translation_rmse=float(te.pow(2).mean().sqrt()), rotation_mean_deg=float(re.mean()),
                           translation_errors=te, rotation_errors=re, align=align)
