"""Simulated range sensors: a pinhole RGB-D depth camera and a spinning multi-ring LiDAR.

Both cast rays into a scene with Open3D's tensor ``RaycastingScene`` and return points in the *sensor frame*,
metres:

* pinhole camera: OpenCV convention, x right, y down, z forward (depth = z);
* LiDAR: x forward, y left, z up.

A sensor pose is a 4x4 float64 ``T_world_sensor`` (column convention ``x_world = R x_sensor + t``).
Noise is added along each ray, as a time-of-flight or structured-light sensor errs in range, with a standard
deviation that may grow with depth (``sigma(d) = noise_std * (d / 1 m) ** noise_depth_power``; power 2 is the
Kinect-like quadratic model, 0 a LiDAR's constant range error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

__all__ = ["PinholeCamera", "SpinningLidar", "RangeScan", "cast_scan", "look_at_camera", "lidar_pose",
           "quantize_depth", "biased_ring_directions"]


@dataclass(frozen=True)
class PinholeCamera:
    """An RGB-D-like depth camera.

    Attributes:
        width: image width, pixels.
        height: image height, pixels.
        fov_deg: horizontal field of view, degrees (square pixels; the vertical fov follows from the aspect).
        min_range: closest valid depth, metres.
        max_range: farthest valid depth, metres.
        max_incidence_deg: hits whose surface is seen more obliquely than this are dropped (depth sensors lose
            grazing surfaces), degrees from the surface normal.
    """

    width: int = 160
    height: int = 120
    fov_deg: float = 58.0
    min_range: float = 0.2
    max_range: float = 4.0
    max_incidence_deg: float = 82.0

    def directions(self) -> np.ndarray:
        """``(H*W, 3)`` float64 unit ray directions in the camera frame (row-major pixel order)."""
        f = (self.width / 2.0) / np.tan(np.radians(self.fov_deg) / 2.0)
        u = np.arange(self.width) + 0.5 - self.width / 2.0
        v = np.arange(self.height) + 0.5 - self.height / 2.0
        U, V = np.meshgrid(u, v)
        d = np.stack([U / f, V / f, np.ones_like(U)], axis=-1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


@dataclass(frozen=True)
class SpinningLidar:
    """A rotating multi-beam LiDAR (Velodyne-like).

    Attributes:
        rings: number of laser rings (beams), evenly spaced in elevation.
        columns: azimuth samples per revolution (360 / horizontal resolution in degrees).
        vertical_fov_deg: ``(lowest, highest)`` beam elevation, degrees (HDL-64E: about -24.8 to +2).
        min_range: closest valid range, metres (the vehicle itself is inside it).
        max_range: farthest valid range, metres.
        max_incidence_deg: hits more oblique than this (degrees from the normal) return no echo.
    """

    rings: int = 64
    columns: int = 1024
    vertical_fov_deg: tuple[float, float] = (-24.8, 2.0)
    min_range: float = 2.5
    max_range: float = 80.0
    max_incidence_deg: float = 88.0

    def directions(self) -> np.ndarray:
        """``(rings*columns, 3)`` float64 unit ray directions in the LiDAR frame (ring-major order)."""
        lo, hi = np.radians(self.vertical_fov_deg[0]), np.radians(self.vertical_fov_deg[1])
        el = np.linspace(lo, hi, self.rings) if self.rings > 1 else np.array([(lo + hi) / 2])
        az = np.linspace(-np.pi, np.pi, self.columns, endpoint=False)
        E, A = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)


Sensor = PinholeCamera | SpinningLidar


@dataclass
class RangeScan:
    """Noise-free hits of one scan.

    Attributes:
        directions: ``(K, 3)`` float64 unit ray directions of the valid hits, sensor frame.
        ranges: ``(K,)`` float64 distances along the rays, metres.
        T_world_sensor: ``(4, 4)`` float64 pose of the sensor.
    """

    directions: np.ndarray
    ranges: np.ndarray
    T_world_sensor: np.ndarray

    def points(self, ranges: np.ndarray | None = None) -> np.ndarray:
        """``(K, 3)`` float64 points in the sensor frame, metres (optionally with perturbed ``ranges``)."""
        r = self.ranges if ranges is None else ranges
        return self.directions * r[:, None]

    def world_points(self) -> np.ndarray:
        """``(K, 3)`` float64 noise-free points in the world frame, metres."""
        T = self.T_world_sensor
        return self.points() @ T[:3, :3].T + T[:3, 3]


def cast_scan(raycaster: o3d.t.geometry.RaycastingScene, sensor: Sensor, T_world_sensor: np.ndarray,
              directions: np.ndarray | None = None, *, measured_directions: np.ndarray | None = None) -> RangeScan:
    """Cast the sensor's rays from ``T_world_sensor`` and keep valid hits (within range, not grazing).

    Args:
        raycaster: scene to cast into (world frame, metres).
        sensor: a :class:`PinholeCamera` or :class:`SpinningLidar`.
        T_world_sensor: ``(4, 4)`` float64 sensor pose.
        directions: precomputed ``sensor.directions()`` (an optimisation; computed when ``None``), or the
            physical beams of a miscalibrated sensor (:func:`biased_ring_directions`).
        measured_directions: ``(K, 3)`` directions the sensor *believes* it fired along, row for row with
            ``directions`` (the nominal ones of a miscalibrated LiDAR); the scan reports ranges along these.
            ``None``: the cast directions.

    Returns:
        The :class:`RangeScan` of valid hits.
    """
    d = sensor.directions() if directions is None else directions
    if measured_directions is not None and measured_directions.shape != d.shape:
        raise ValueError(f"measured_directions must have the shape of directions {d.shape}, "
                         f"got {measured_directions.shape}")
    R, t = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
    rays = np.empty((d.shape[0], 6), dtype=np.float32)
    rays[:, :3] = t
    rays[:, 3:] = d @ R.T
    ans = raycaster.cast_rays(o3d.core.Tensor(rays))
    r = ans["t_hit"].numpy().astype(np.float64)
    n = ans["primitive_normals"].numpy().astype(np.float64)
    # Range limits: a pinhole camera measures depth (z), a LiDAR measures range.
    depth = r * d[:, 2] if isinstance(sensor, PinholeCamera) else r
    ok = np.isfinite(r) & (depth >= sensor.min_range) & (depth <= sensor.max_range)
    cos_inc = np.abs(np.einsum("ij,ij->i", n, rays[:, 3:].astype(np.float64)))
    ok &= cos_inc >= np.cos(np.radians(sensor.max_incidence_deg))
    reported = d if measured_directions is None else measured_directions
    return RangeScan(directions=reported[ok], ranges=r[ok],
                     T_world_sensor=np.asarray(T_world_sensor, dtype=np.float64))


def quantize_depth(depth: np.ndarray, step_at_1m: float) -> np.ndarray:
    """Disparity quantisation of a structured-light / stereo depth camera.

    Disparity is proportional to ``1 / depth`` and measured in discrete steps, so depth is rounded to steps
    that grow quadratically: about ``step_at_1m * (depth / 1 m) ** 2`` metres (Kinect v1: ~3 mm at 1 m, ~2.7 cm
    at 3 m). ``depth`` in metres (positive); returns the quantised depth (same shape, float64).
    """
    if not step_at_1m > 0:
        raise ValueError(f"step_at_1m must be positive (metres), got {step_at_1m!r}")
    inv = 1.0 / np.maximum(np.asarray(depth, dtype=np.float64), 1e-9)
    return 1.0 / np.maximum(np.round(inv / step_at_1m), 1.0) / step_at_1m


def biased_ring_directions(sensor: SpinningLidar, offsets_deg: np.ndarray) -> np.ndarray:
    """Beam directions of a LiDAR whose ring ``i`` fires ``offsets_deg[i]`` degrees above its nominal elevation.

    Row for row with ``sensor.directions()`` (ring-major), so a scan cast along these and reported along the
    nominal directions simulates an elevation calibration error.
    """
    offsets = np.asarray(offsets_deg, dtype=np.float64)
    if offsets.shape != (sensor.rings,):
        raise ValueError(f"offsets_deg must have one entry per ring ({sensor.rings}), got shape {offsets.shape}")
    lo, hi = np.radians(sensor.vertical_fov_deg[0]), np.radians(sensor.vertical_fov_deg[1])
    el = np.linspace(lo, hi, sensor.rings) if sensor.rings > 1 else np.array([(lo + hi) / 2])
    el = el + np.radians(offsets)
    az = np.linspace(-np.pi, np.pi, sensor.columns, endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)


def look_at_camera(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None,
                   roll: float = 0.0) -> np.ndarray:
    """``T_world_camera`` (4x4 float64) of an OpenCV camera at ``eye`` looking at ``target`` (metres).

    ``up`` defaults to world +z; ``roll`` (radians) rotates the camera about its optical axis.
    """
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:  # looking straight along up: any perpendicular works
        r = np.cross(f, np.array([1.0, 0.0, 0.0]))
    r /= np.linalg.norm(r)
    dn = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    r, dn = c * r + s * dn, -s * r + c * dn
    T = np.eye(4)
    T[:3, :3] = np.stack([r, dn, f], axis=1)
    T[:3, 3] = eye
    return T


def lidar_pose(position: np.ndarray, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """``T_world_lidar`` (4x4 float64): LiDAR at ``position`` (metres) with yaw/pitch/roll (radians, z-y-x)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = position
    return T
