"""Synthetic registration pairs from procedural scenes and simulated range sensors.

A pair is two scans of one procedural scene (:mod:`pcr_tta.data.scenes`) taken by a simulated depth camera or
LiDAR (:mod:`pcr_tta.data.sensors`) from two viewpoints. Each cloud is expressed in its own sensor frame
(metres), and ``T_target_source`` (4x4 float64, column convention ``y = R x + t``) maps source points into the
target frame, so ``apply_transform(T_target_source, source)`` lands on ``target``.

Everything is configured by a frozen :class:`DomainConfig`; :data:`DOMAINS` holds named domains (indoor RGB-D,
outdoor LiDAR, single objects and shifted variants) and :func:`shift` derives new ones. :func:`make_pair` is a pure
function of ``(domain, seed)``: the same arguments give bit-identical pairs, and no global RNG is touched.

Pipeline of :func:`make_pair`:

1. build (or reuse, see ``pairs_per_scene``) the scene from a generator seeded by ``seed // pairs_per_scene``;
2. place the target sensor, then try up to ``max_view_tries`` source viewpoints whose motion is drawn from
   ``view_rotation_deg`` / ``view_translation_m`` until the noise-free overlap lies in ``overlap_range`` (else the
   closest try is used);
3. per cloud: range noise along each ray, partial crop, voxel downsampling, random subsampling to ``num_points``,
   then a fraction ``outlier_ratio`` of the points is replaced by uniform outliers in the cloud's bounding box;
4. optionally move the source by an extra random rigid motion (``max_rotation_deg``, ``max_translation_m``);
5. measure the overlap of the final clouds under the ground truth and store it in ``meta["overlap"]``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch.utils.data import Dataset

from ..types import RegistrationPair
from .dataset import PairFileError, load_pair_npz, save_pair_npz
from .preprocessing import voxel_downsample
from .scenes import SCENE_KINDS, Scene, build_scene, ground_height
from .sensors import (PinholeCamera, RangeScan, SpinningLidar, biased_ring_directions, cast_scan, lidar_pose,
                      look_at_camera, quantize_depth)

__all__ = [
    "DomainConfig",
    "DOMAINS",
    "shift",
    "get_domain",
    "make_pair",
    "measure_overlap",
    "SyntheticPairs",
    "GENERATOR_VERSION",
    "PairGenerationError",
    "valid_pairs",
]

class PairGenerationError(RuntimeError):
    """A seed's scene and sensor settings yield no valid pair (no viewpoint sees enough points, or corruption left
    too few). Deterministic for a given (config, seed): callers that need many pairs skip that seed."""


#: Bumped whenever the generator's output for a given (config, seed) changes; part of the cache key.
GENERATOR_VERSION = 1

SENSOR_KINDS = ("pinhole", "lidar")


def _range_pair(value: Any, name: str, lo: float = 0.0, hi: float = math.inf) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (min, max) pair of numbers, got {value!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if not lo <= a <= b <= hi:
        raise ValueError(f"{name} must satisfy {lo} <= min <= max <= {hi}, got {value!r}")
    return (a, b)


@dataclass(frozen=True)
class DomainConfig:
    """A synthetic domain: scene kind, sensor model, sampling and the shift knobs. Units are metres and degrees.

    Construct variants with :func:`shift` (``dataclasses.replace`` plus a derived name); every field is validated
    on construction and invalid values raise ``ValueError`` naming the field.

    Attributes:
        name: domain name (used in ``meta["domain"]`` and cache file names).
        scene: ``"indoor"`` (room with furniture), ``"outdoor"`` (street) or ``"object"`` (single object).
        sensor: ``"pinhole"`` (RGB-D-like depth camera) or ``"lidar"`` (spinning multi-ring LiDAR).
        image_width: pinhole image width, pixels.
        image_height: pinhole image height, pixels.
        fov_deg: pinhole horizontal field of view, degrees.
        lidar_rings: number of LiDAR rings.
        lidar_columns: LiDAR azimuth samples per revolution (360 / horizontal resolution in degrees).
        lidar_vertical_fov_deg: ``(lowest, highest)`` ring elevation, degrees.
        min_range: closest valid measurement (depth for pinhole, range for LiDAR), metres.
        max_range: farthest valid measurement, metres.
        noise_std: range noise standard deviation at 1 m, metres.
        noise_depth_power: noise grows as ``(depth / 1 m) ** power`` (2: Kinect-like, 0: constant LiDAR noise).
        voxel_size: voxel edge for :func:`~pcr_tta.data.preprocessing.voxel_downsample`, metres, or ``None``.
        num_points: keep at most this many points per cloud (uniform random subset after voxelisation), or ``None``.
        outlier_ratio: fraction in ``[0, 1)`` of each final cloud replaced by uniform outliers in its bounding box.
        partiality: fraction in ``[0, 0.9]`` of each cloud cut away by a random half-space (independently per cloud).
        view_rotation_deg: ``(min, max)`` rotation between the two views, degrees: the yaw change for indoor and
            outdoor scenes, the orbit angle around the object for object scenes.
        view_translation_m: ``(min, max)`` baseline between the two sensor positions, metres (indoor/outdoor; object
            views are placed by the orbit angle and ``object_distance_factor``).
        overlap_range: ``(min, max)`` accepted noise-free overlap of the two views, fractions in ``[0, 1]``.
        overlap_radius: neighbour radius for overlap, metres; ``None`` = 1.5 x max(voxel size, median point spacing).
        max_view_tries: source viewpoints tried to meet ``overlap_range``.
        max_rotation_deg: extra random rotation of the source cloud about its centroid, angle uniform in
            ``[0, max]``, degrees (0 = off); makes the ground truth harder than the sensor motion alone.
        rotation_axis: axis of that extra rotation, either sense: ``"random"`` (uniform on the sphere),
            ``"vertical"`` (the world's up direction in the source's sensor frame, so ``max_rotation_deg=180`` is a
            uniform heading: a gravity-aligned scan in an unknown heading, for any sensor), or ``"z"`` (the sensor
            frame's z axis: the vertical for a LiDAR frame, up to its ~1 deg of tilt, but the *optical axis* of a
            pinhole frame, x right, y down, z forward, so a roll there). ``"up"`` is the former name of ``"z"``,
            kept so that configurations and records made with it reproduce; it is the vertical only for LiDAR
            frames. The same random draws for every axis, so they differ only in the axis.
        max_translation_m: extra random translation of the source, norm uniform in ``[0, max]``, metres.
        object_scale_m: ``(min, max)`` object diameter, metres (object scenes).
        object_distance_factor: ``(min, max)`` camera distance as a multiple of the distance at which the object
            just fills the vertical field of view (object scenes).
        ceiling_probability: probability that a room has a ceiling (indoor scenes).
        pairs_per_scene: consecutive seeds ``k * pairs_per_scene ... (k + 1) * pairs_per_scene - 1`` share one
            scene (built once and cached), which speeds up generation when scene building dominates.
        min_points: fewest points a view may have after voxelisation before the viewpoint is rejected.
        scene_detail: 0 (original scenes) or 1 (richer scenes: indoor walls with door/window openings, sofas,
            beds, clutter; outdoor sloped cambered roads with kerbs, vegetation, varied and moving vehicles).
        dropout_ratio: fraction in ``[0, 0.9]`` of valid returns randomly lost (dark/specular surfaces, packet
            loss), before voxelisation.
        depth_quantization: disparity quantisation of a structured-light camera: depth is rounded to steps of
            ``depth_quantization * (depth / 1 m) ** 2`` metres (Kinect v1: about 0.003), 0 = off (pinhole only).
        lidar_ring_bias_deg: standard deviation of a per-ring elevation calibration error, degrees, drawn per
            scan: rays are cast along the biased beams but reconstructed along the nominal ones (LiDAR only).
        strict_overlap: also redraw the target view (up to ``max_view_tries`` rounds) until the *measured* overlap
            of the final clouds lies in ``overlap_range``; ``meta["overlap_in_range"]`` says whether it does.
    """

    name: str
    scene: str
    sensor: str
    image_width: int = 160
    image_height: int = 120
    fov_deg: float = 58.0
    lidar_rings: int = 64
    lidar_columns: int = 1024
    lidar_vertical_fov_deg: tuple[float, float] = (-24.8, 2.0)
    min_range: float = 0.2
    max_range: float = 4.0
    noise_std: float = 0.0
    noise_depth_power: float = 0.0
    voxel_size: float | None = 0.05
    num_points: int | None = None
    outlier_ratio: float = 0.0
    partiality: float = 0.0
    view_rotation_deg: tuple[float, float] = (10.0, 60.0)
    view_translation_m: tuple[float, float] = (0.2, 1.5)
    overlap_range: tuple[float, float] = (0.3, 1.0)
    overlap_radius: float | None = None
    max_view_tries: int = 12
    max_rotation_deg: float = 0.0
    max_translation_m: float = 0.0
    object_scale_m: tuple[float, float] = (0.1, 0.5)
    object_distance_factor: tuple[float, float] = (1.15, 1.6)
    ceiling_probability: float = 0.7
    pairs_per_scene: int = 1
    min_points: int = 64
    scene_detail: int = 0
    dropout_ratio: float = 0.0
    depth_quantization: float = 0.0
    lidar_ring_bias_deg: float = 0.0
    strict_overlap: bool = False
    rotation_axis: str = "random"

    def __post_init__(self) -> None:
        def setf(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        if self.scene not in SCENE_KINDS:
            raise ValueError(f"scene must be one of {SCENE_KINDS}, got {self.scene!r}")
        if self.sensor not in SENSOR_KINDS:
            raise ValueError(f"sensor must be one of {SENSOR_KINDS}, got {self.sensor!r}")
        for name, low in (("image_width", 4), ("image_height", 4), ("lidar_rings", 1), ("lidar_columns", 4),
                          ("max_view_tries", 1), ("pairs_per_scene", 1), ("min_points", 3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
            setf(name, int(v))
        if self.num_points is not None:
            v = self.num_points
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 3:
                raise ValueError(f"num_points must be None or an integer >= 3, got {v!r}")
            setf("num_points", int(v))

        def real(name: str, lo: float, hi: float = math.inf, *, lo_open: bool = False, hi_open: bool = False,
                 optional: bool = False) -> None:
            v = getattr(self, name)
            if v is None and optional:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ValueError(f"{name} must be a number, got {v!r}")
            v = float(v)
            ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
            if not ok:
                lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
                raise ValueError(f"{name} must lie in {lb}{lo}, {hi}{rb}, got {getattr(self, name)!r}")
            setf(name, v)

        real("fov_deg", 0.0, 170.0, lo_open=True)
        real("min_range", 0.0)
        real("max_range", 0.0, lo_open=True)
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range ({self.max_range})")
        real("noise_std", 0.0, 1.0)
        real("noise_depth_power", 0.0, 4.0)
        real("voxel_size", 0.0, lo_open=True, optional=True)
        real("outlier_ratio", 0.0, 1.0, hi_open=True)
        real("partiality", 0.0, 0.9)
        real("overlap_radius", 0.0, lo_open=True, optional=True)
        real("max_rotation_deg", 0.0, 180.0)
        real("max_translation_m", 0.0)
        real("ceiling_probability", 0.0, 1.0)
        real("dropout_ratio", 0.0, 0.9)
        real("depth_quantization", 0.0, 0.1)
        real("lidar_ring_bias_deg", 0.0, 5.0)
        if isinstance(self.scene_detail, bool) or self.scene_detail not in (0, 1):
            raise ValueError(f"scene_detail must be 0 or 1, got {self.scene_detail!r}")
        setf("scene_detail", int(self.scene_detail))
        if self.rotation_axis not in ROTATION_AXES:
            raise ValueError(f"rotation_axis must be one of {ROTATION_AXES}, got {self.rotation_axis!r}")
        if not isinstance(self.strict_overlap, bool):
            raise ValueError(f"strict_overlap must be True or False, got {self.strict_overlap!r}")
        setf("lidar_vertical_fov_deg", _range_pair(self.lidar_vertical_fov_deg, "lidar_vertical_fov_deg", -90, 90))
        setf("view_rotation_deg", _range_pair(self.view_rotation_deg, "view_rotation_deg", 0.0, 180.0))
        setf("view_translation_m", _range_pair(self.view_translation_m, "view_translation_m"))
        setf("overlap_range", _range_pair(self.overlap_range, "overlap_range", 0.0, 1.0))
        scale = _range_pair(self.object_scale_m, "object_scale_m")
        if scale[0] <= 0:
            raise ValueError(f"object_scale_m must be positive, got {self.object_scale_m!r}")
        setf("object_scale_m", scale)
        setf("object_distance_factor", _range_pair(self.object_distance_factor, "object_distance_factor", 1.0))

    def make_sensor(self) -> PinholeCamera | SpinningLidar:
        """The sensor model this domain simulates."""
        if self.sensor == "pinhole":
            return PinholeCamera(self.image_width, self.image_height, self.fov_deg, self.min_range, self.max_range)
        return SpinningLidar(self.lidar_rings, self.lidar_columns, self.lidar_vertical_fov_deg, self.min_range,
                             self.max_range)

    def fingerprint(self) -> str:
        """A short hash of every field and :data:`GENERATOR_VERSION` (cache validation).

        Fields added after version 1 enter the hash only when they differ from their defaults, so configs that
        do not use them keep their fingerprints (and their cache files).
        """
        data = dataclasses.asdict(self)
        for name, default in _LATER_DEFAULTS.items():
            if data[name] == default:
                del data[name]
        blob = json.dumps([GENERATOR_VERSION, data], sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


#: Axes of the extra source rotation (:attr:`DomainConfig.rotation_axis`); ``"up"`` is the former name of ``"z"``.
ROTATION_AXES = ("random", "vertical", "z", "up")

_LATER_DEFAULTS = {"scene_detail": 0, "dropout_ratio": 0.0, "depth_quantization": 0.0, "lidar_ring_bias_deg": 0.0,
                   "strict_overlap": False, "rotation_axis": "random"}

_INDOOR = dict(scene="indoor", sensor="pinhole", image_width=160, image_height=120, fov_deg=58.0, min_range=0.3,
               max_range=4.5, noise_std=0.0015, noise_depth_power=2.0, voxel_size=0.05,
               view_rotation_deg=(5.0, 45.0), view_translation_m=(0.1, 1.0), overlap_range=(0.3, 1.0),
               min_points=500)
_OUTDOOR = dict(scene="outdoor", sensor="lidar", lidar_rings=64, lidar_columns=1024,
                lidar_vertical_fov_deg=(-24.8, 2.0), min_range=2.5, max_range=80.0, noise_std=0.02,
                noise_depth_power=0.0, voxel_size=0.3, view_rotation_deg=(0.0, 15.0),
                view_translation_m=(2.0, 12.0), overlap_range=(0.3, 1.0))
_OBJECT = dict(scene="object", sensor="pinhole", image_width=192, image_height=144, fov_deg=50.0, min_range=0.05,
               max_range=3.0, noise_std=0.002, noise_depth_power=2.0, voxel_size=0.0025, num_points=2048,
               view_rotation_deg=(10.0, 60.0), overlap_range=(0.5, 1.0), min_points=200)


def _domain(name: str, base: dict[str, Any], **overrides: Any) -> DomainConfig:
    return DomainConfig(name=name, **{**base, **overrides})


#: Named domains. Base domains mimic 3DMatch (``indoor-rgbd``), KITTI (``outdoor-lidar``) and single-object scans
#: (``object``); the others are shifted variants for domain-shift experiments.
DOMAINS: dict[str, DomainConfig] = {
    d.name: d
    for d in [
        _domain("indoor-rgbd", _INDOOR),
        _domain("indoor-lomatch", _INDOOR, view_rotation_deg=(30.0, 110.0), view_translation_m=(0.5, 2.5),
                overlap_range=(0.1, 0.3), max_view_tries=24),
        _domain("indoor-noisy", _INDOOR, noise_std=0.0045, outlier_ratio=0.05),
        _domain("outdoor-lidar", _OUTDOOR),
        _domain("outdoor-lidar32", _OUTDOOR, lidar_rings=32, lidar_vertical_fov_deg=(-30.0, 10.0),
                noise_std=0.03),
        _domain("outdoor-lomatch", _OUTDOOR, view_translation_m=(20.0, 40.0), view_rotation_deg=(0.0, 30.0),
                overlap_range=(0.1, 0.35), max_view_tries=8),
        _domain("object", _OBJECT),
        _domain("object-noisy", _OBJECT, noise_std=0.006, outlier_ratio=0.05),
        _domain("object-sparse", _OBJECT, voxel_size=0.012, num_points=512, min_points=48),
        _domain("object-partial", _OBJECT, partiality=0.3),
        _domain("object-lomatch", _OBJECT, view_rotation_deg=(90.0, 150.0), overlap_range=(0.1, 0.4),
                max_view_tries=24),
        _domain("object-rotated", _OBJECT, max_rotation_deg=180.0),
        # Training domains of the shipped models: richer scenes, sensor artefacts, overlap held in 30-90 %.
        _domain("indoor-varied", _INDOOR, scene_detail=1, overlap_range=(0.3, 0.9), strict_overlap=True,
                dropout_ratio=0.03, depth_quantization=0.003, outlier_ratio=0.01, max_view_tries=16),
        _domain("outdoor-varied", _OUTDOOR, scene_detail=1, overlap_range=(0.3, 0.9), strict_overlap=True,
                dropout_ratio=0.05, lidar_ring_bias_deg=0.05, noise_std=0.03, max_view_tries=12),
    ]
}


def get_domain(domain: str | DomainConfig) -> DomainConfig:
    """Resolve a domain name from :data:`DOMAINS` (or pass a :class:`DomainConfig` through).

    Raises:
        ValueError: unknown name (the message lists the known ones).
        TypeError: neither a string nor a :class:`DomainConfig`.
    """
    if isinstance(domain, DomainConfig):
        return domain
    if isinstance(domain, str):
        if domain not in DOMAINS:
            raise ValueError(f"unknown synthetic domain {domain!r}; known domains: {sorted(DOMAINS)}")
        return DOMAINS[domain]
    raise TypeError(f"domain must be a name or a DomainConfig, got {type(domain).__name__}")


def _fmt(v: Any) -> str:
    if isinstance(v, (tuple, list)):
        return "(" + ",".join(_fmt(x) for x in v) + ")"
    return f"{v:g}" if isinstance(v, float) else str(v)


def shift(config: str | DomainConfig, **knobs: Any) -> DomainConfig:
    """A copy of ``config`` with some knobs changed, validated like any :class:`DomainConfig`.

    Unless ``name`` is among the knobs, the new name records the change, e.g.
    ``shift("object", noise_std=0.006).name == "object+noise_std=0.006"``.

    Args:
        config: a domain name or :class:`DomainConfig`.
        **knobs: field names of :class:`DomainConfig` and their new values.

    Returns:
        The shifted (frozen) config.

    Raises:
        ValueError: an unknown knob name (the valid ones are listed) or an invalid value.
    """
    base = get_domain(config)
    fields = {f.name for f in dataclasses.fields(DomainConfig)}
    unknown = sorted(set(knobs) - fields)
    if unknown:
        raise ValueError(f"unknown DomainConfig knob(s) {unknown}; valid knobs: {sorted(fields)}")
    if "name" not in knobs and knobs:
        knobs["name"] = base.name + "+" + ",".join(f"{k}={_fmt(v)}" for k, v in sorted(knobs.items()))
    return dataclasses.replace(base, **knobs)


# ----------------------------------------------------------------------------------------------------------------
# Scene and sensor caches. Both are pure memoisation of deterministic functions, so results never depend on them.

_SCENE_CACHE: "OrderedDict[tuple, Scene]" = OrderedDict()
_SCENE_CACHE_SIZE = 4


def _scene_for(cfg: DomainConfig, scene_seed: int) -> Scene:
    key = (cfg.scene, cfg.object_scale_m, cfg.ceiling_probability, cfg.scene_detail, scene_seed, GENERATOR_VERSION)
    scene = _SCENE_CACHE.get(key)
    if scene is not None:
        _SCENE_CACHE.move_to_end(key)
        return scene
    rng = np.random.default_rng([scene_seed, 0x5CE7E])
    kwargs: dict[str, Any] = {}
    if cfg.scene == "object":
        kwargs["scale_range"] = cfg.object_scale_m
    elif cfg.scene == "indoor":
        kwargs["ceiling_probability"] = cfg.ceiling_probability
    if cfg.scene_detail and cfg.scene != "object":
        kwargs["detail"] = cfg.scene_detail
    scene = build_scene(cfg.scene, rng, **kwargs)
    if cfg.pairs_per_scene > 1:
        _SCENE_CACHE[key] = scene
        while len(_SCENE_CACHE) > _SCENE_CACHE_SIZE:
            _SCENE_CACHE.popitem(last=False)
    return scene


@lru_cache(maxsize=16)
def _directions(sensor: PinholeCamera | SpinningLidar) -> np.ndarray:
    d = sensor.directions()
    d.setflags(write=False)
    return d


# ----------------------------------------------------------------------------------------------------------------
# Viewpoint sampling (world frame, z up).


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _indoor_free(scene: Scene, p: np.ndarray, margin: float = 0.35) -> bool:
    W, D, _ = scene.info["size"]
    if not (margin <= p[0] <= W - margin and margin <= p[1] <= D - margin):
        return False
    return not any(x0 - 0.25 <= p[0] <= x1 + 0.25 and y0 - 0.25 <= p[1] <= y1 + 0.25
                   for x0, y0, x1, y1 in scene.info["obstacles"])


def _indoor_camera(eye: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    return look_at_camera(eye, eye + fwd, roll=roll)


def _first_view(cfg: DomainConfig, scene: Scene, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, Any]]:
    if cfg.scene == "indoor":
        W, D, _ = scene.info["size"]
        eye = np.array([W / 2, D / 2, 1.5])
        for _ in range(64):
            p = np.array([rng.uniform(0.35, W - 0.35), rng.uniform(0.35, D - 0.35), rng.uniform(1.2, 1.8)])
            if _indoor_free(scene, p):
                eye = p
                break
        # Look roughly into the room, as a scanning operator does, rather than at the nearest wall.
        to_center = math.atan2(D / 2 - eye[1], W / 2 - eye[0])
        yaw, pitch = to_center + np.radians(rng.uniform(-70.0, 70.0)), np.radians(rng.uniform(-35.0, -5.0))
        return _indoor_camera(eye, yaw, pitch, np.radians(rng.normal(0, 2.0))), {"eye": eye, "yaw": yaw}
    if cfg.scene == "outdoor":
        lane = max(scene.info["road_half_width"] - 2.4, 0.3)
        pos = np.array([rng.uniform(-20.0, 20.0), rng.uniform(-lane, lane), 1.73])
        pos[2] += float(ground_height(scene.info, pos[0], pos[1]))  # 0 on flat streets
        yaw = (0.0 if rng.random() < 0.5 else np.pi) + np.radians(rng.normal(0, 5.0))
        T = lidar_pose(pos, yaw, np.radians(rng.normal(0, 1.0)), np.radians(rng.normal(0, 1.0)))
        return T, {"eye": pos, "yaw": yaw, "lane": lane}
    direction = _object_direction(rng)
    return _object_camera(cfg, scene, direction, rng), {"direction": direction}


def _object_direction(rng: np.random.Generator) -> np.ndarray:
    az, el = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(-20.0, 70.0))
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _object_camera(cfg: DomainConfig, scene: Scene, direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    diameter = scene.info["diameter"]
    half_v = math.atan(math.tan(math.radians(cfg.fov_deg) / 2) * cfg.image_height / cfg.image_width)
    dist = (diameter / 2) / math.sin(half_v) * rng.uniform(*cfg.object_distance_factor)
    look = rng.normal(0.0, 0.05 * diameter, size=3)
    return look_at_camera(direction * dist, look, roll=np.radians(rng.uniform(-30.0, 30.0)))


def _second_view(cfg: DomainConfig, scene: Scene, first: dict[str, Any], rng: np.random.Generator) -> np.ndarray | None:
    angle = np.radians(rng.uniform(*cfg.view_rotation_deg)) * (1.0 if rng.random() < 0.5 else -1.0)
    baseline = rng.uniform(*cfg.view_translation_m)
    if cfg.scene == "indoor":
        for _ in range(16):
            heading = rng.uniform(-np.pi, np.pi)
            eye = first["eye"] + baseline * np.array([np.cos(heading), np.sin(heading), 0.0])
            eye[2] = np.clip(eye[2] + rng.normal(0, 0.1), 1.0, 2.0)
            if _indoor_free(scene, eye):
                pitch = np.radians(rng.uniform(-35.0, -5.0))
                return _indoor_camera(eye, first["yaw"] + angle, pitch, np.radians(rng.normal(0, 2.0)))
        return None
    if cfg.scene == "outdoor":
        yaw0 = first["yaw"]
        sign = 1.0 if rng.random() < 0.5 else -1.0
        pos = first["eye"] + sign * baseline * np.array([np.cos(yaw0), np.sin(yaw0), 0.0])
        pos[1] = np.clip(pos[1] + rng.normal(0, 0.5), -first["lane"], first["lane"])
        pos[2] = 1.73 + float(ground_height(scene.info, pos[0], pos[1]))
        return lidar_pose(pos, yaw0 + angle, np.radians(rng.normal(0, 1.0)), np.radians(rng.normal(0, 1.0)))
    d0 = first["direction"]
    axis = _unit(np.cross(d0, _unit(rng.normal(size=3))))
    d1 = d0 * np.cos(angle) + np.cross(axis, d0) * np.sin(angle)  # Rodrigues, axis ⟂ d0
    return _object_camera(cfg, scene, _unit(d1), rng)


# ----------------------------------------------------------------------------------------------------------------
# Overlap.


def _spacing(points: np.ndarray, tree: cKDTree) -> float:
    k = min(2, points.shape[0])
    if k < 2:
        return 0.0
    d, _ = tree.query(points[:: max(1, points.shape[0] // 512)], k=2)
    return float(np.median(d[:, 1]))


def _radius(cfg: DomainConfig, target: np.ndarray, tree: cKDTree) -> float:
    if cfg.overlap_radius is not None:
        return cfg.overlap_radius
    return 1.5 * max(cfg.voxel_size or 0.0, _spacing(target, tree))


def measure_overlap(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, radius: float) -> float:
    """Fraction of source points with a target neighbour within ``radius`` under ``T_target_source``.

    Args:
        source: ``(N, 3)`` source points, source frame, metres.
        target: ``(M, 3)`` target points, target frame, metres.
        T_target_source: ``(4, 4)`` transform mapping source into the target frame (``y = R x + t``).
        radius: neighbour radius, metres (> 0).

    Returns:
        The overlap in ``[0, 1]``.
    """
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    source, target = np.asarray(source, dtype=np.float64), np.asarray(target, dtype=np.float64)
    T = np.asarray(T_target_source, dtype=np.float64)
    if source.shape[0] == 0 or target.shape[0] == 0:
        return 0.0
    moved = source @ T[:3, :3].T + T[:3, 3]
    d, _ = cKDTree(target).query(moved, k=1, distance_upper_bound=radius)
    return float(np.mean(d <= radius))


def _voxelise(points: np.ndarray, voxel: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-downsample ``(K, 3)`` float64 points; returns the kept points and their indices.

    Same rule and output as :func:`~pcr_tta.data.preprocessing.voxel_downsample` (first point per voxel, in input
    order; the tests check they agree), but voxel coordinates are packed into one int64 key so a 1-D
    ``np.unique`` replaces ``torch.unique(dim=0)``, which dominated generation time (about 0.1 s per LiDAR scan).
    """
    if voxel is None or points.shape[0] == 0:
        return points, np.arange(points.shape[0])
    coords = np.floor(points / voxel).astype(np.int64)
    coords -= coords.min(0)
    extent = coords.max(0) + 1
    if float(np.prod(extent.astype(np.float64))) >= 2.0**62:  # key would overflow: use the reference routine
        _, idx_t = voxel_downsample(torch.from_numpy(points), voxel, return_index=True)
        idx = idx_t.numpy()
    else:
        key = (coords[:, 0] * extent[1] + coords[:, 1]) * extent[2] + coords[:, 2]
        _, first = np.unique(key, return_index=True)
        idx = np.sort(first)
    return points[idx], idx


# ----------------------------------------------------------------------------------------------------------------
# Per-cloud corruption: noise, partiality, density, outliers.


def _finalize(cfg: DomainConfig, scan: RangeScan, rng: np.random.Generator) -> np.ndarray:
    ranges = scan.ranges
    if cfg.noise_std > 0:
        depth = ranges * scan.directions[:, 2] if cfg.sensor == "pinhole" else ranges
        sigma = cfg.noise_std * np.power(np.maximum(depth, 1e-6), cfg.noise_depth_power)
        ranges = ranges + rng.standard_normal(ranges.shape[0]) * sigma
    if cfg.depth_quantization > 0 and cfg.sensor == "pinhole":
        cos = scan.directions[:, 2]
        ranges = quantize_depth(ranges * cos, cfg.depth_quantization) / cos
    pts = scan.points(ranges)
    if cfg.dropout_ratio > 0 and pts.shape[0] > 0:
        pts = pts[rng.random(pts.shape[0]) >= cfg.dropout_ratio]
    if cfg.partiality > 0 and pts.shape[0] > 0:
        u = _unit(rng.normal(size=3))
        proj = pts @ u
        pts = pts[proj <= np.quantile(proj, 1.0 - cfg.partiality)]
    pts, _ = _voxelise(pts, cfg.voxel_size)
    if cfg.num_points is not None and pts.shape[0] > cfg.num_points:
        pts = pts[np.sort(rng.choice(pts.shape[0], cfg.num_points, replace=False))]
    if cfg.outlier_ratio > 0 and pts.shape[0] > 0:
        k = int(round(cfg.outlier_ratio * pts.shape[0]))
        if k > 0:
            lo, hi = pts.min(0), pts.max(0)
            idx = rng.choice(pts.shape[0], k, replace=False)
            pts = pts.copy()
            pts[idx] = lo + rng.random((k, 3)) * (hi - lo)
    return pts


def _random_motion(cfg: DomainConfig, centroid: np.ndarray, rng: np.random.Generator,
                   up: np.ndarray) -> np.ndarray:
    """``(4, 4)`` extra motion of the source: rotation about its centroid, then a translation.

    ``up`` is the world's up direction in the source's sensor frame (unit ``(3,)``), the axis of
    ``rotation_axis="vertical"``. Every axis uses the same draws: the sense comes from the sign of the random
    axis's component along the chosen one."""
    A = np.eye(4)
    if cfg.max_rotation_deg > 0:
        axis = _unit(rng.normal(size=3))
        if cfg.rotation_axis in ("z", "up"):
            axis = np.array([0.0, 0.0, 1.0 if axis[2] >= 0 else -1.0])
        elif cfg.rotation_axis == "vertical":
            axis = up if axis @ up >= 0 else -up
        angle = np.radians(rng.uniform(0.0, cfg.max_rotation_deg))
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        A[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)
    t = np.zeros(3)
    if cfg.max_translation_m > 0:
        t = _unit(rng.normal(size=3)) * rng.uniform(0.0, cfg.max_translation_m)
    A[:3, 3] = centroid - A[:3, :3] @ centroid + t
    return A


def _cast(cfg: DomainConfig, raycaster: Any, sensor: Any, T: np.ndarray, dirs: np.ndarray,
          rng: np.random.Generator) -> RangeScan:
    if cfg.lidar_ring_bias_deg > 0 and isinstance(sensor, SpinningLidar):
        offsets = rng.normal(0.0, cfg.lidar_ring_bias_deg, size=sensor.rings)
        return cast_scan(raycaster, sensor, T, biased_ring_directions(sensor, offsets), measured_directions=dirs)
    return cast_scan(raycaster, sensor, T, dirs)


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def make_pair(domain: str | DomainConfig, seed: int) -> RegistrationPair:
    """Generate one synthetic registration pair, deterministically from ``(domain, seed)``.

    Args:
        domain: a name from :data:`DOMAINS` or a :class:`DomainConfig`.
        seed: non-negative integer; the same seed gives a bit-identical pair, different seeds different pairs.

    Returns:
        A :class:`~pcr_tta.types.RegistrationPair` with ``source`` ``(N, 3)`` and ``target`` ``(M, 3)`` float32
        clouds in their own sensor frames (metres; pinhole: x right, y down, z forward; LiDAR: x forward, y left,
        z up), ``T_target_source`` ``(4, 4)`` float64 mapping source into the target frame (``y = R x + t``), and
        ``meta`` with ``name``, ``domain``, ``seed``, ``scene``, ``sensor``, ``overlap`` (measured on the final
        clouds under the ground truth), ``overlap_radius`` (metres), ``scene_seed`` and ``config_hash``.

    Raises:
        ValueError: unknown domain name or a bad seed.
        RuntimeError: no viewpoint produced enough points (``min_points``) after ``max_view_tries`` tries.
    """
    cfg = get_domain(domain)
    seed = _check_seed(seed)
    scene_seed = seed // cfg.pairs_per_scene
    scene = _scene_for(cfg, scene_seed)
    raycaster = scene.raycaster
    sensor = cfg.make_sensor()
    dirs = _directions(sensor)
    rng_view = np.random.default_rng([seed, 0x71E3])
    rng_noise = np.random.default_rng([seed, 0x2015E])
    rounds = cfg.max_view_tries if cfg.strict_overlap else 1
    best_pair: tuple[float, RegistrationPair] | None = None
    for _ in range(rounds):
        pair = _one_pair(cfg, seed, scene, raycaster, sensor, dirs, rng_view, rng_noise, scene_seed)
        lo, hi = cfg.overlap_range
        miss = max(lo - pair.meta["overlap"], pair.meta["overlap"] - hi, 0.0)
        if best_pair is None or miss < best_pair[0]:
            best_pair = (miss, pair)
        if miss == 0.0:
            break
    assert best_pair is not None
    if cfg.strict_overlap:
        best_pair[1].meta["overlap_in_range"] = best_pair[0] == 0.0
    return best_pair[1]


def _one_pair(cfg: DomainConfig, seed: int, scene: Scene, raycaster: Any, sensor: Any, dirs: np.ndarray,
              rng_view: np.random.Generator, rng_noise: np.random.Generator, scene_seed: int) -> RegistrationPair:
    """One draw of views, scans and corruption (the body of :func:`make_pair`; strict overlap repeats it)."""
    target_scan: RangeScan | None = None
    first: dict[str, Any] = {}
    for _ in range(cfg.max_view_tries):
        T_world_target, first = _first_view(cfg, scene, rng_view)
        scan = _cast(cfg, raycaster, sensor, T_world_target, dirs, rng_noise)
        tgt_world, _ = _voxelise(scan.world_points(), cfg.voxel_size)
        if tgt_world.shape[0] >= cfg.min_points:
            target_scan = scan
            break
    if target_scan is None:
        raise PairGenerationError(f"{cfg.name} seed {seed}: no target viewpoint saw >= {cfg.min_points} points "
                           f"(after voxelisation) in {cfg.max_view_tries} tries")
    tgt_tree = cKDTree(tgt_world)
    radius = _radius(cfg, tgt_world, tgt_tree)

    lo, hi = cfg.overlap_range
    best: tuple[float, RangeScan] | None = None
    for _ in range(cfg.max_view_tries):
        T_world_source = _second_view(cfg, scene, first, rng_view)
        if T_world_source is None:
            continue
        scan = _cast(cfg, raycaster, sensor, T_world_source, dirs, rng_noise)
        src_world, _ = _voxelise(scan.world_points(), cfg.voxel_size)
        if src_world.shape[0] < cfg.min_points:
            continue
        d, _ = tgt_tree.query(src_world, k=1, distance_upper_bound=radius)
        ov = float(np.mean(d <= radius))
        miss = max(lo - ov, ov - hi, 0.0)
        if best is None or miss < best[0]:
            best = (miss, scan)
        if miss == 0.0:
            break
    if best is None:
        raise PairGenerationError(f"{cfg.name} seed {seed}: no source viewpoint saw >= {cfg.min_points} points "
                           f"(after voxelisation) in {cfg.max_view_tries} tries")
    source_scan = best[1]

    target = _finalize(cfg, target_scan, rng_noise)
    source = _finalize(cfg, source_scan, rng_noise)
    for name, cloud in (("target", target), ("source", source)):
        if cloud.shape[0] < 3:
            raise PairGenerationError(f"{cfg.name} seed {seed}: {name} cloud has {cloud.shape[0]} points after corruption")
    T = np.linalg.inv(target_scan.T_world_sensor) @ source_scan.T_world_sensor
    if cfg.max_rotation_deg > 0 or cfg.max_translation_m > 0:
        up = source_scan.T_world_sensor[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # world z in the source frame
        A = _random_motion(cfg, source.mean(0), rng_view, up / np.linalg.norm(up))
        source = source @ A[:3, :3].T + A[:3, 3]
        T = T @ np.linalg.inv(A)
    T[3] = (0.0, 0.0, 0.0, 1.0)

    final_tree = cKDTree(target)
    final_radius = _radius(cfg, target, final_tree)
    overlap = measure_overlap(source, target, T, final_radius)
    meta = {
        "name": f"{cfg.name}-{seed}",
        "domain": cfg.name,
        "seed": seed,
        "scene": cfg.scene,
        "sensor": cfg.sensor,
        "overlap": overlap,
        "overlap_radius": final_radius,
        "scene_seed": scene_seed,
        "config_hash": cfg.fingerprint(),
    }
    return RegistrationPair(
        source=torch.from_numpy(source.astype(np.float32)),
        target=torch.from_numpy(target.astype(np.float32)),
        T_target_source=torch.from_numpy(T),
        meta=meta,
    )


# ----------------------------------------------------------------------------------------------------------------
# Dataset.

_UNSAFE = re.compile(r"[^A-Za-z0-9._+=,()-]")


class SyntheticPairs(Dataset):
    """A map-style dataset of synthetic pairs: item ``i`` is ``make_pair(domain, seed * 1_000_003 + i)``.

    Args:
        domain: a name from :data:`DOMAINS` or a :class:`DomainConfig`.
        length: number of pairs (>= 0).
        seed: non-negative dataset seed; datasets with different seeds draw disjoint pair seeds for
            ``length < 1_000_003``.
        cache_dir: optional folder for an NPZ cache (``<domain>-<seed>-<i>.npz``). A hit is loaded instead of
            regenerated; a corrupt file, or one written by another config or generator version, is regenerated
            and overwritten (with a warning for corrupt files).

    Items are :class:`~pcr_tta.types.RegistrationPair`; use :func:`~pcr_tta.data.dataset.collate_pairs` as the
    DataLoader ``collate_fn``.
    """

    STRIDE = 1_000_003

    def __init__(self, domain: str | DomainConfig, length: int, seed: int = 0,
                 cache_dir: str | os.PathLike[str] | None = None) -> None:
        self.config = get_domain(domain)
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 0:
            raise ValueError(f"length must be a non-negative integer, got {length!r}")
        self.length = int(length)
        self.seed = _check_seed(seed)
        self.cache_dir = None if cache_dir is None else Path(cache_dir)

    def __len__(self) -> int:
        return self.length

    def pair_seed(self, index: int) -> int:
        """The :func:`make_pair` seed of item ``index`` (after negative-index normalisation)."""
        return self.seed * self.STRIDE + self._index(index)

    def _index(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index must be an integer, got {type(index).__name__}")
        i = int(index) + (self.length if index < 0 else 0)
        if not 0 <= i < self.length:
            raise IndexError(f"index {index} out of range for SyntheticPairs of length {self.length}")
        return i

    def cache_path(self, index: int) -> Path | None:
        """Where item ``index`` is cached, or ``None`` without a cache."""
        if self.cache_dir is None:
            return None
        return self.cache_dir / f"{_UNSAFE.sub('_', self.config.name)}-{self.seed}-{self._index(index)}.npz"

    def __getitem__(self, index: int) -> RegistrationPair:
        i = self._index(index)
        seed = self.seed * self.STRIDE + i
        path = self.cache_path(i)
        if path is not None and path.exists():
            try:
                pair = load_pair_npz(path)
            except PairFileError as exc:
                warnings.warn(f"regenerating corrupt cache file: {exc}", RuntimeWarning, stacklevel=2)
            else:
                if pair.meta.get("config_hash") == self.config.fingerprint() and pair.meta.get("seed") == seed:
                    return pair
        pair = make_pair(self.config, seed)
        if path is not None:
            save_pair_npz(pair, path)
        return pair


def valid_pairs(domain: str | DomainConfig, n: int, seed: int = 0) -> tuple[list[RegistrationPair], int]:
    """The first ``n`` items of ``SyntheticPairs(domain, ., seed)`` that the generator can produce.

    Returns:
        ``(pairs, skipped)``: the pairs, in item order, and how many seeds on the way yielded none
        (:class:`PairGenerationError`; deterministic for a given domain and seed).

    Raises:
        RuntimeError: fewer than ``n`` pairs among the first ``2 n + 16`` items (the domain rarely yields a pair).
    """
    pool = SyntheticPairs(domain, 2 * n + 16, seed=seed)
    pairs: list[RegistrationPair] = []
    skipped = 0
    for i in range(len(pool)):
        if len(pairs) == n:
            break
        try:
            pairs.append(pool[i])
        except PairGenerationError:
            skipped += 1
    if len(pairs) < n:
        raise RuntimeError(f"only {len(pairs)} of {n} pairs could be generated for {pool.config.name} (seed {seed})")
    return pairs, skipped
