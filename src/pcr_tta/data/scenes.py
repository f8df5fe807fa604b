"""Procedural scenes for the synthetic registration generator, as Open3D triangle meshes.

Three scene kinds mimic the three benchmark families: an indoor room (3DMatch-like: floor, walls, optional
ceiling, furniture), an outdoor street (KITTI-like: ground, building facades, poles, parked cars, trees) and a
single object (ModelNet/bunny-like: a superquadric body with attached parts, 0.1-0.5 m across).

Meshes are assembled in numpy (a few hundred triangles per primitive) and wrapped once as an
``o3d.t.geometry.TriangleMesh``; this is much faster than composing legacy Open3D meshes. All coordinates are in a
z-up world frame, metres. Randomness comes only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d

__all__ = [
    "Scene",
    "MeshBuilder",
    "build_scene",
    "build_indoor_scene",
    "build_outdoor_scene",
    "build_object_scene",
    "ground_height",
    "SCENE_KINDS",
]

SCENE_KINDS = ("indoor", "outdoor", "object")


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    # Uniform on SO(3) from a uniform unit quaternion.
    w, x, y, z = rng.normal(size=4) / 1.0
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class MeshBuilder:
    """Accumulates primitives (vertices ``(V, 3)`` float, triangles ``(F, 3)`` int) into one mesh."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._count = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray, R: np.ndarray | None = None,
            t: np.ndarray | None = None) -> None:
        """Add a primitive given in its local frame, placed by ``x_world = R x_local + t`` (metres)."""
        v = np.asarray(vertices, dtype=np.float64)
        if R is not None:
            v = v @ np.asarray(R, dtype=np.float64).T
        if t is not None:
            v = v + np.asarray(t, dtype=np.float64)
        self._vertices.append(v)
        self._triangles.append(np.asarray(triangles, dtype=np.int64) + self._count)
        self._count += v.shape[0]

    def box(self, size: Any, center: Any, R: np.ndarray | None = None) -> None:
        """Axis-aligned (before ``R``) box with edge lengths ``size`` (metres) centred at ``center``."""
        sx, sy, sz = (float(s) / 2.0 for s in size)
        v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
        # Corner index = 4*ix + 2*iy + iz; two triangles per face.
        f = np.array(
            [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
             [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
        )
        self.add(v, f, R, np.asarray(center, dtype=np.float64))

    def cylinder(self, radius: float, height: float, base: Any, R: np.ndarray | None = None,
                 segments: int = 16) -> None:
        """Closed cylinder along local +z from ``base`` (bottom centre), metres."""
        a = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
        ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
        bottom = np.concatenate([ring, np.zeros((segments, 1))], axis=1)
        top = np.concatenate([ring, np.full((segments, 1), height)], axis=1)
        v = np.concatenate([bottom, top, [[0.0, 0.0, 0.0], [0.0, 0.0, height]]])
        i = np.arange(segments)
        j = (i + 1) % segments
        cb, ct = 2 * segments, 2 * segments + 1
        side = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
        caps = np.concatenate([np.stack([np.full(segments, cb), j, i], 1),
                               np.stack([np.full(segments, ct), i + segments, j + segments], 1)])
        self.add(v, np.concatenate([side, caps]), R, np.asarray(base, dtype=np.float64))

    def superquadric(self, axes: Any, e1: float, e2: float, center: Any, R: np.ndarray | None = None,
                     n_u: int = 16, n_v: int = 24, taper: float = 0.0) -> None:
        """Superquadric with semi-axes ``axes`` (metres) and shape exponents ``e1`` (latitude), ``e2`` (longitude).

        ``e1 = e2 = 1`` is an ellipsoid, small exponents tend to a box, 2 gives an octahedron-like shape.
        ``taper`` in ``[-1, 1]`` shrinks x/y linearly along z, which breaks the mirror symmetry about z = 0.
        """
        a, b, c = (float(x) for x in axes)
        eta = np.linspace(-np.pi / 2, np.pi / 2, n_u)
        omega = np.linspace(-np.pi, np.pi, n_v, endpoint=False)
        E, W = np.meshgrid(eta, omega, indexing="ij")

        def f(w: np.ndarray, m: float) -> np.ndarray:
            return np.sign(w) * np.abs(w) ** m

        z = c * f(np.sin(E), e1)
        scale = 1.0 + taper * z / max(c, 1e-9)
        x = a * f(np.cos(E), e1) * f(np.cos(W), e2) * scale
        y = b * f(np.cos(E), e1) * f(np.sin(W), e2) * scale
        v = np.stack([x, y, z], axis=-1).reshape(-1, 3)
        r, s = np.meshgrid(np.arange(n_u - 1), np.arange(n_v), indexing="ij")
        p00 = r * n_v + s
        p01 = r * n_v + (s + 1) % n_v
        p10 = (r + 1) * n_v + s
        p11 = (r + 1) * n_v + (s + 1) % n_v
        f_ = np.concatenate([np.stack([p00, p10, p11], -1).reshape(-1, 3),
                             np.stack([p00, p11, p01], -1).reshape(-1, 3)])
        self.add(v, f_, R, np.asarray(center, dtype=np.float64))

    def sphere(self, radius: float, center: Any, n_u: int = 10, n_v: int = 16) -> None:
        """Sphere of ``radius`` metres (a superquadric with unit exponents)."""
        self.superquadric((radius, radius, radius), 1.0, 1.0, center, n_u=n_u, n_v=n_v)

    @property
    def vertices(self) -> np.ndarray:
        """``(V, 3)`` float64 vertices, metres."""
        return np.concatenate(self._vertices) if self._vertices else np.zeros((0, 3))

    @property
    def triangles(self) -> np.ndarray:
        """``(F, 3)`` int64 vertex indices."""
        return np.concatenate(self._triangles) if self._triangles else np.zeros((0, 3), dtype=np.int64)

    def to_open3d(self) -> o3d.t.geometry.TriangleMesh:
        """The accumulated primitives as one Open3D tensor triangle mesh (float32 vertices, int32 triangles)."""
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(self.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(self.triangles.astype(np.int32))
        return mesh


@dataclass
class Scene:
    """A procedural scene plus what the sensor placement needs to know about it.

    Attributes:
        kind: ``"indoor"``, ``"outdoor"`` or ``"object"``.
        vertices: ``(V, 3)`` float32 mesh vertices, world frame (z up), metres.
        triangles: ``(F, 3)`` int32 triangle indices.
        bounds: ``(2, 3)`` float64 axis-aligned bounds ``[min, max]``, metres.
        info: kind-specific layout: room size and obstacle footprints (indoor), road half-width and extent
            (outdoor), object centre and diameter (object).
    """

    kind: str
    vertices: np.ndarray
    triangles: np.ndarray
    bounds: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    _raycaster: Any = field(default=None, init=False, repr=False, compare=False)

    @property
    def mesh(self) -> o3d.t.geometry.TriangleMesh:
        """The scene as an ``o3d.t.geometry.TriangleMesh`` (built on each access)."""
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(self.vertices)
        mesh.triangle.indices = o3d.core.Tensor(self.triangles)
        return mesh

    @property
    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        """An ``o3d.t.geometry.RaycastingScene`` holding the mesh, built once and reused for every ray cast."""
        if self._raycaster is None:
            rs = o3d.t.geometry.RaycastingScene()
            rs.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._raycaster = rs
        return self._raycaster


def _finish(kind: str, builder: MeshBuilder, info: dict[str, Any]) -> Scene:
    v = builder.vertices
    return Scene(
        kind=kind,
        vertices=v.astype(np.float32),
        triangles=builder.triangles.astype(np.int32),
        bounds=np.stack([v.min(0), v.max(0)]),
        info=info,
    )


def _table(b: MeshBuilder, rng: np.random.Generator, cx: float, cy: float, yaw: float) -> tuple[float, float]:
    w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.78)
    R = _rot_z(yaw)
    b.box((w, d, 0.04), (cx, cy, h - 0.02), R)
    leg = 0.05
    for sx in (-1, 1):
        for sy in (-1, 1):
            off = R @ np.array([sx * (w / 2 - leg), sy * (d / 2 - leg), 0.0])
            b.box((leg, leg, h - 0.04), (cx + off[0], cy + off[1], (h - 0.04) / 2), R)
    return w, d


def _chair(b: MeshBuilder, rng: np.random.Generator, cx: float, cy: float, yaw: float) -> tuple[float, float]:
    s, h = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    R = _rot_z(yaw)
    b.box((s, s, 0.05), (cx, cy, h), R)
    back = R @ np.array([0.0, -s / 2 + 0.02, 0.0])
    b.box((s, 0.04, 0.45), (cx + back[0], cy + back[1], h + 0.25), R)
    for sx in (-1, 1):
        for sy in (-1, 1):
            off = R @ np.array([sx * (s / 2 - 0.03), sy * (s / 2 - 0.03), 0.0])
            b.cylinder(0.018, h, (cx + off[0], cy + off[1], 0.0), segments=8)
    return s, s


def build_indoor_scene(rng: np.random.Generator, *, ceiling_probability: float = 0.7, detail: int = 0) -> Scene:
    """A rectangular room (3.5-8 x 3-6 x 2.4-3 m) with furniture along the walls and in the middle.

    The room spans ``[0, W] x [0, D]`` with the floor at ``z = 0``. ``info["obstacles"]`` holds ``(x0, y0, x1,
    y1)`` footprints (metres) the camera must stay out of.

    ``detail=1`` builds a richer room (:func:`_build_detailed_room`): walls with door and window openings,
    sofas, beds, desks, wall pictures and clutter on the furniture. ``detail=0`` is the original room, draw for
    draw (existing domains keep their pairs).
    """
    if detail:
        return _build_detailed_room(rng, ceiling_probability)
    W, D, H = rng.uniform(3.5, 8.0), rng.uniform(3.0, 6.0), rng.uniform(2.4, 3.0)
    b = MeshBuilder()
    t = 0.1  # wall thickness
    b.box((W + 2 * t, D + 2 * t, t), (W / 2, D / 2, -t / 2))
    b.box((t, D, H), (-t / 2, D / 2, H / 2))
    b.box((t, D, H), (W + t / 2, D / 2, H / 2))
    b.box((W, t, H), (W / 2, -t / 2, H / 2))
    b.box((W, t, H), (W / 2, D + t / 2, H / 2))
    has_ceiling = bool(rng.random() < ceiling_probability)
    if has_ceiling:
        b.box((W + 2 * t, D + 2 * t, t), (W / 2, D / 2, H + t / 2))
    # A skirting board and a door frame give the walls some structure beyond flat planes.
    b.box((W, 0.02, 0.08), (W / 2, 0.01, 0.04))
    door_x = rng.uniform(0.6, W - 0.6)
    b.box((0.9, 0.06, 2.05), (door_x, D - 0.03, 1.025))
    obstacles: list[tuple[float, float, float, float]] = []

    def footprint(cx: float, cy: float, w: float, d: float, yaw: float) -> tuple[float, float, float, float]:
        c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
        hw, hd = (w * c + d * s) / 2, (w * s + d * c) / 2
        return (cx - hw, cy - hd, cx + hw, cy + hd)

    # Wall-side furniture: cabinets, shelves, beds/sofas (boxes), pushed against a random wall.
    for _ in range(int(rng.integers(3, 7))):
        w, d, h = rng.uniform(0.4, 2.0), rng.uniform(0.3, 0.9), rng.uniform(0.4, 2.1)
        wall = int(rng.integers(4))
        if wall in (0, 1):
            along = rng.uniform(w / 2, max(W - w / 2, w / 2 + 1e-3))
            cx, cy, yaw = along, (d / 2 if wall == 0 else D - d / 2), 0.0
        else:
            along = rng.uniform(w / 2, max(D - w / 2, w / 2 + 1e-3))
            cx, cy, yaw = (d / 2 if wall == 2 else W - d / 2), along, np.pi / 2
        b.box((w, d, h), (cx, cy, h / 2), _rot_z(yaw))
        if h > 1.2 and rng.random() < 0.5:  # shelves: horizontal boards sticking out of the front
            for k in range(1, int(h / 0.4)):
                off = _rot_z(yaw) @ np.array([0.0, d / 2 * (1 if wall in (0, 2) else -1), 0.0])
                b.box((w, 0.05, 0.02), (cx + off[0], cy + off[1], k * 0.4), _rot_z(yaw))
        obstacles.append(footprint(cx, cy, w, d, yaw))
    # Free-standing furniture: tables with chairs, round bins/plant pots/lamps (cylinders + spheres).
    for _ in range(int(rng.integers(1, 4))):
        cx, cy, yaw = rng.uniform(0.8, W - 0.8), rng.uniform(0.8, D - 0.8), rng.uniform(0, np.pi)
        kind = rng.random()
        if kind < 0.5:
            w, d = _table(b, rng, cx, cy, yaw)
            obstacles.append(footprint(cx, cy, w, d, yaw))
            for side in (-1, 1):
                if rng.random() < 0.7:
                    off = _rot_z(yaw) @ np.array([0.0, side * (d / 2 + 0.3), 0.0])
                    _chair(b, rng, cx + off[0], cy + off[1], yaw + (np.pi if side > 0 else 0.0))
                    obstacles.append(footprint(cx + off[0], cy + off[1], 0.5, 0.5, yaw))
        elif kind < 0.75:
            _chair(b, rng, cx, cy, yaw)
            obstacles.append(footprint(cx, cy, 0.5, 0.5, yaw))
        else:
            r, h = rng.uniform(0.12, 0.3), rng.uniform(0.3, 1.6)
            b.cylinder(r, h, (cx, cy, 0.0))
            if rng.random() < 0.5:
                b.sphere(rng.uniform(0.15, 0.35), (cx, cy, h + 0.15))
            obstacles.append(footprint(cx, cy, 2 * r + 0.3, 2 * r + 0.3, 0.0))
    info = {"size": (W, D, H), "ceiling": has_ceiling, "obstacles": obstacles}
    return _finish("indoor", b, info)


def build_outdoor_scene(rng: np.random.Generator, *, detail: int = 0) -> Scene:
    """A straight street along x (about 160 m long): road, kerbs, building facades, poles, cars and trees.

    The road is centred on ``y = 0``; ``info["road_half_width"]`` (metres) bounds where a vehicle LiDAR may go.

    ``detail=1`` builds a richer street (:func:`_build_detailed_street`): a sloped, cambered road surface with
    kerbs, vegetation (bushes, hedges, multi-blob and conical trees), varied vehicles (cars, vans, some in the
    lanes) and facade relief. Its ground height is :func:`ground_height`. ``detail=0`` is the original street.
    """
    if detail:
        return _build_detailed_street(rng)
    L = 160.0
    road = rng.uniform(3.5, 6.0)  # half-width of the carriageway
    walk = rng.uniform(2.0, 4.0)  # sidewalk width
    b = MeshBuilder()
    b.box((L, 2 * (road + walk) + 60.0, 0.2), (0.0, 0.0, -0.1))
    for side in (-1, 1):
        b.box((L, walk, 0.15), (0.0, side * (road + walk / 2), 0.075))  # raised sidewalk
        # Facades: a row of blocks of different widths, heights and set-backs, with occasional gaps.
        x = -L / 2
        while x < L / 2:
            w = rng.uniform(6.0, 22.0)
            if rng.random() < 0.15:
                x += w * 0.5
                continue
            h, d = rng.uniform(4.0, 22.0), rng.uniform(8.0, 15.0)
            setback = rng.uniform(0.0, 3.0)
            y0 = side * (road + walk + setback + d / 2)
            b.box((w, d, h), (x + w / 2, y0, h / 2))
            if rng.random() < 0.5:  # balconies / awnings stick out of the facade
                face = side * (road + walk + setback)
                for k in range(int(rng.integers(1, 4))):
                    z = rng.uniform(2.5, max(h - 1.0, 2.6))
                    b.box((rng.uniform(1.5, 4.0), 0.8, 0.15), (x + rng.uniform(2, w - 2), face - side * 0.4, z))
            x += w + rng.uniform(0.0, 1.5)
        # Street furniture on the sidewalk: poles (lamps/signs) and trees.
        x = -L / 2 + rng.uniform(0, 10)
        while x < L / 2:
            y = side * (road + rng.uniform(0.4, 1.0))
            if rng.random() < 0.5:
                h = rng.uniform(4.0, 8.0)
                b.cylinder(rng.uniform(0.06, 0.15), h, (x, y, 0.0), segments=10)
                if rng.random() < 0.5:
                    b.box((1.5, 0.1, 0.1), (x, y - side * 0.75, h - 0.1))
            else:
                h = rng.uniform(1.5, 3.5)
                b.cylinder(rng.uniform(0.1, 0.25), h, (x, y, 0.0), segments=10)
                r = rng.uniform(1.0, 2.5)
                b.sphere(r, (x, y, h + r * 0.8))
            x += rng.uniform(8.0, 25.0)
        # Parked cars along the kerb: body box plus a smaller cabin box.
        x = -L / 2 + rng.uniform(0, 8)
        while x < L / 2:
            if rng.random() < 0.6:
                cl, cw, ch = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.95), rng.uniform(0.7, 0.9)
                y = side * (road - cw / 2 - 0.2)
                b.box((cl, cw, ch), (x + cl / 2, y, 0.3 + ch / 2))
                b.box((cl * 0.55, cw * 0.9, 0.55), (x + cl * 0.45, y, 0.3 + ch + 0.27))
                for wx in (0.8, cl - 0.8):
                    for wy in (-1, 1):
                        b.cylinder(0.32, 0.2, (x + wx, y + wy * cw / 2, 0.32),
                                   R=np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float), segments=10)
                x += cl + rng.uniform(1.0, 3.0)
            else:
                x += rng.uniform(5.0, 15.0)
    info = {"road_half_width": road, "length": L}
    return _finish("outdoor", b, info)


def build_object_scene(rng: np.random.Generator, *, scale_range: tuple[float, float] = (0.1, 0.5)) -> Scene:
    """A single asymmetric object centred at the origin, diameter uniform in ``scale_range`` (metres).

    The body is a tapered superquadric; one to three parts (boxes, cylinders, small superquadrics) are attached at
    random places on it so the shape has no exact symmetry, which would make the ground truth ambiguous.
    """
    b = MeshBuilder()
    axes = rng.uniform(0.5, 1.0, size=3)
    e1, e2 = rng.uniform(0.3, 1.6), rng.uniform(0.3, 1.6)
    taper = rng.uniform(-0.5, 0.5)
    b.superquadric(axes, e1, e2, (0.0, 0.0, 0.0), taper=taper, n_u=18, n_v=28)
    for _ in range(int(rng.integers(1, 4))):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        anchor = d * axes * 0.85
        R = _random_rotation(rng)
        kind = rng.random()
        if kind < 0.35:
            b.box(rng.uniform(0.15, 0.6, size=3), anchor, R)
        elif kind < 0.7:
            b.cylinder(rng.uniform(0.06, 0.25), rng.uniform(0.3, 0.9), anchor, R, segments=12)
        else:
            b.superquadric(rng.uniform(0.15, 0.4, size=3), rng.uniform(0.4, 1.4), rng.uniform(0.4, 1.4),
                           anchor, R, n_u=10, n_v=14)
    v = b.vertices
    center = (v.min(0) + v.max(0)) / 2
    diameter = float(np.linalg.norm(v.max(0) - v.min(0)))
    target = rng.uniform(*scale_range)
    out = MeshBuilder()
    out.add((v - center) * (target / diameter), b.triangles)
    info = {"center": (0.0, 0.0, 0.0), "diameter": float(target)}
    return _finish("object", out, info)


# ------------------------------------------------------------------------------------------ detailed scenes
def _footprint(cx: float, cy: float, w: float, d: float, yaw: float) -> tuple[float, float, float, float]:
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    hw, hd = (w * c + d * s) / 2, (w * s + d * c) / 2
    return (cx - hw, cy - hd, cx + hw, cy + hd)


def _wall(b: MeshBuilder, length: float, H: float, t: float, openings: list[tuple[float, float, float, float]],
          place: Any) -> None:
    """A wall of ``length`` x ``H`` (thickness ``t``) with rectangular holes ``(u0, u1, z0, z1)`` along it.

    The wall is cut into boxes: full-height pieces between openings, and pieces below and above each opening.
    ``place(u, z_size..)`` maps a box given by its span along the wall ``(u0, u1)`` and height ``(z0, z1)``.
    """
    u = 0.0
    for u0, u1, z0, z1 in sorted(openings):
        if u0 > u:
            place(b, u, u0, 0.0, H, t)
        if z0 > 0:
            place(b, u0, u1, 0.0, z0, t)
        if z1 < H:
            place(b, u0, u1, z1, H, t)
        u = u1
    if u < length:
        place(b, u, length, 0.0, H, t)


def _openings(rng: np.random.Generator, length: float, door: bool) -> list[tuple[float, float, float, float]]:
    """Non-overlapping door (0.8-1 m x 2.05 m) and windows (0.6-1.8 m wide, sill 0.8-1.0 m) along a wall."""
    out: list[tuple[float, float, float, float]] = []
    wanted = ([("door", rng.uniform(0.8, 1.0))] if door else []) + [
        ("window", rng.uniform(0.6, 1.8)) for _ in range(int(rng.integers(0, 3)))]
    for kind, width in wanted:
        for _ in range(8):
            u0 = rng.uniform(0.3, max(length - width - 0.3, 0.31))
            if u0 + width > length - 0.2:
                continue
            if all(u0 + width + 0.3 < a or u0 > b_ + 0.3 for a, b_, _, _ in out):
                z0, z1 = (0.0, 2.05) if kind == "door" else (rng.uniform(0.8, 1.0), rng.uniform(1.9, 2.2))
                out.append((u0, u0 + width, z0, z1))
                break
    return out


def _clutter(b: MeshBuilder, rng: np.random.Generator, cx: float, cy: float, z: float, w: float, d: float,
             yaw: float, count: int) -> None:
    """``count`` small objects (books, boxes, mugs, bottles, a monitor) on a surface of ``w`` x ``d`` at height z."""
    R = _rot_z(yaw)
    for _ in range(count):
        off = R @ np.array([rng.uniform(-0.4, 0.4) * w, rng.uniform(-0.4, 0.4) * d, 0.0])
        x, y = cx + off[0], cy + off[1]
        kind = rng.random()
        if kind < 0.35:
            size = (rng.uniform(0.1, 0.35), rng.uniform(0.1, 0.3), rng.uniform(0.03, 0.25))
            b.box(size, (x, y, z + size[2] / 2), _rot_z(yaw + rng.uniform(-0.5, 0.5)))
        elif kind < 0.7:
            r, h = rng.uniform(0.03, 0.06), rng.uniform(0.08, 0.3)
            b.cylinder(r, h, (x, y, z), segments=10)
        elif kind < 0.85:  # monitor: a thin panel on a stand
            pw, ph = rng.uniform(0.4, 0.7), rng.uniform(0.28, 0.42)
            b.box((0.06, 0.06, 0.12), (x, y, z + 0.06), R)
            b.box((pw, 0.03, ph), (x, y, z + 0.12 + ph / 2), R)
        else:
            b.sphere(rng.uniform(0.05, 0.12), (x, y, z + 0.08), n_u=8, n_v=12)


def _build_detailed_room(rng: np.random.Generator, ceiling_probability: float) -> Scene:
    """The ``detail=1`` room. ``info["openings"]`` lists ``(wall, u0, u1, z0, z1)`` holes (metres; walls 0/1 run
    along x at ``y = 0`` / ``y = D``, walls 2/3 along y at ``x = 0`` / ``x = W``; ``u`` is the position along the
    wall, ``z0 = 0`` for doors)."""
    W, D, H = rng.uniform(3.5, 8.0), rng.uniform(3.0, 6.0), rng.uniform(2.4, 3.0)
    b = MeshBuilder()
    t = 0.12
    b.box((W + 2 * t, D + 2 * t, t), (W / 2, D / 2, -t / 2))
    door_wall = int(rng.integers(4))
    openings: list[tuple[int, float, float, float, float]] = []
    # Walls 0/1 run along x at y = 0 / D; walls 2/3 along y at x = 0 / W.
    for wall in range(4):
        length = W if wall in (0, 1) else D
        holes = _openings(rng, length, door=wall == door_wall)
        openings += [(wall, *h) for h in holes]
        if wall in (0, 1):
            y = -t / 2 if wall == 0 else D + t / 2

            def place(bb, u0, u1, z0, z1, th, y=y):
                bb.box((u1 - u0, th, z1 - z0), ((u0 + u1) / 2, y, (z0 + z1) / 2))
        else:
            x = -t / 2 if wall == 2 else W + t / 2

            def place(bb, u0, u1, z0, z1, th, x=x):
                bb.box((th, u1 - u0, z1 - z0), (x, (u0 + u1) / 2, (z0 + z1) / 2))
        _wall(b, length, H, t, holes, place)
        # Window sills and door frames: thin boxes around the openings give the holes real edges.
        for u0, u1, z0, z1 in holes:
            if z0 > 0:
                sill = (u1 - u0 + 0.1, 0.2, 0.03)
                if wall in (0, 1):
                    b.box(sill, ((u0 + u1) / 2, (0.05 if wall == 0 else D - 0.05), z0))
                else:
                    b.box((sill[1], sill[0], sill[2]), ((0.05 if wall == 2 else W - 0.05), (u0 + u1) / 2, z0))
        # Pictures / boards on the wall between openings.
        if rng.random() < 0.6:
            pw, ph = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9)
            u = rng.uniform(pw / 2 + 0.1, max(length - pw / 2 - 0.1, pw / 2 + 0.11))
            if all(u + pw / 2 < a or u - pw / 2 > c for a, c, _, _ in holes):
                z = rng.uniform(1.2, min(2.0, H - ph / 2 - 0.05))
                if wall in (0, 1):
                    b.box((pw, 0.03, ph), (u, (0.015 if wall == 0 else D - 0.015), z))
                else:
                    b.box((0.03, pw, ph), ((0.015 if wall == 2 else W - 0.015), u, z))
    has_ceiling = bool(rng.random() < ceiling_probability)
    if has_ceiling:
        b.box((W + 2 * t, D + 2 * t, t), (W / 2, D / 2, H + t / 2))
        if rng.random() < 0.5:  # a ceiling lamp
            b.cylinder(rng.uniform(0.15, 0.3), 0.08, (W / 2, D / 2, H - 0.08))
    obstacles: list[tuple[float, float, float, float]] = []
    # Wall-side furniture: cabinets and shelves (with clutter on the low ones), beds with headboards, sofas.
    for _ in range(int(rng.integers(3, 8))):
        kind = rng.random()
        w, d = (rng.uniform(0.4, 2.0), rng.uniform(0.3, 0.9)) if kind < 0.6 else (rng.uniform(1.4, 2.2),
                                                                                  rng.uniform(0.8, 1.8))
        wall = int(rng.integers(4))
        if wall in (0, 1):
            cx, cy, yaw = rng.uniform(w / 2, max(W - w / 2, w / 2 + 1e-3)), (d / 2 if wall == 0 else D - d / 2), 0.0
        else:
            cx, cy, yaw = (d / 2 if wall == 2 else W - d / 2), rng.uniform(w / 2, max(D - w / 2, w / 2 + 1e-3)), np.pi / 2
        R = _rot_z(yaw)
        inward = 1.0 if wall in (0, 2) else -1.0  # +local y points into the room for walls 0 and 2
        if kind < 0.6:
            h = rng.uniform(0.4, 2.1)
            b.box((w, d, h), (cx, cy, h / 2), R)
            if h < 1.2:
                _clutter(b, rng, cx, cy, h, w, d, yaw, int(rng.integers(0, 4)))
            elif rng.random() < 0.5:
                for k in range(1, int(h / 0.4)):
                    off = R @ np.array([0.0, d / 2 * inward, 0.0])
                    b.box((w, 0.05, 0.02), (cx + off[0], cy + off[1], k * 0.4), R)
        elif kind < 0.8:  # bed: mattress, headboard against the wall, a pillow
            h = rng.uniform(0.45, 0.6)
            b.box((w, d, h), (cx, cy, h / 2), R)
            back = R @ np.array([0.0, -inward * (d / 2 - 0.03), 0.0])
            b.box((w, 0.06, h + 0.5), (cx + back[0], cy + back[1], (h + 0.5) / 2), R)
            b.superquadric((w * 0.35, 0.2, 0.07), 0.3, 0.3, (cx + back[0] * 0.7, cy + back[1] * 0.7, h + 0.06))
        else:  # sofa: seat, backrest against the wall, two armrests
            h = rng.uniform(0.38, 0.48)
            b.box((w, d, h), (cx, cy, h / 2), R)
            back = R @ np.array([0.0, -inward * (d / 2 - 0.1), 0.0])
            b.box((w, 0.2, 0.45), (cx + back[0], cy + back[1], h + 0.22), R)
            for side in (-1, 1):
                arm = R @ np.array([side * (w / 2 - 0.1), 0.0, 0.0])
                b.box((0.2, d, 0.25), (cx + arm[0], cy + arm[1], h + 0.12), R)
        obstacles.append(_footprint(cx, cy, w, d, yaw))
    # Free-standing: tables with chairs and clutter, desks with monitors, chairs, bins/plants/lamps, floor boxes.
    for _ in range(int(rng.integers(1, 5))):
        cx, cy, yaw = rng.uniform(0.8, W - 0.8), rng.uniform(0.8, D - 0.8), rng.uniform(0, np.pi)
        kind = rng.random()
        if kind < 0.45:
            w, d = _table(b, rng, cx, cy, yaw)
            obstacles.append(_footprint(cx, cy, w, d, yaw))
            _clutter(b, rng, cx, cy, 0.76, w, d, yaw, int(rng.integers(1, 5)))
            for side in (-1, 1):
                if rng.random() < 0.7:
                    off = _rot_z(yaw) @ np.array([0.0, side * (d / 2 + 0.3), 0.0])
                    _chair(b, rng, cx + off[0], cy + off[1], yaw + (np.pi if side > 0 else 0.0))
                    obstacles.append(_footprint(cx + off[0], cy + off[1], 0.5, 0.5, yaw))
        elif kind < 0.6:
            _chair(b, rng, cx, cy, yaw)
            obstacles.append(_footprint(cx, cy, 0.5, 0.5, yaw))
        elif kind < 0.8:
            r, h = rng.uniform(0.12, 0.3), rng.uniform(0.3, 1.6)
            b.cylinder(r, h, (cx, cy, 0.0))
            if rng.random() < 0.5:
                b.sphere(rng.uniform(0.15, 0.35), (cx, cy, h + 0.15))
            obstacles.append(_footprint(cx, cy, 2 * r + 0.3, 2 * r + 0.3, 0.0))
        else:  # a pile of boxes on the floor
            for k in range(int(rng.integers(1, 4))):
                size = rng.uniform(0.25, 0.6, size=3)
                b.box(size, (cx + rng.uniform(-0.2, 0.2), cy + rng.uniform(-0.2, 0.2), size[2] / 2 + 0.0),
                      _rot_z(rng.uniform(0, np.pi)))
            obstacles.append(_footprint(cx, cy, 1.0, 1.0, 0.0))
    info = {"size": (W, D, H), "ceiling": has_ceiling, "obstacles": obstacles, "detail": 1, "openings": openings}
    return _finish("indoor", b, info)


def ground_height(info: dict[str, Any], x: Any, y: Any) -> Any:
    """Road-surface height (metres) of an outdoor scene at ``(x, y)``: 0 for ``detail=0`` streets, else the
    grade along x plus the camber across the carriageway (the road crown is highest on ``y = 0``)."""
    grade, camber, road = info.get("grade", 0.0), info.get("camber", 0.0), info.get("road_half_width", 1.0)
    return grade * np.asarray(x) - camber * np.minimum(np.abs(np.asarray(y)), road) / max(road, 1e-9)


def _heightfield(b: MeshBuilder, xs: np.ndarray, ys: np.ndarray, z: np.ndarray) -> None:
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([X, Y, z], axis=-1).reshape(-1, 3)
    nx, ny = len(xs), len(ys)
    r, c = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    p00, p01, p10, p11 = r * ny + c, r * ny + c + 1, (r + 1) * ny + c, (r + 1) * ny + c + 1
    f = np.concatenate([np.stack([p00, p10, p11], -1).reshape(-1, 3), np.stack([p00, p11, p01], -1).reshape(-1, 3)])
    b.add(v, f)


def _vehicle(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, z: float, yaw: float) -> float:
    """A car, SUV or van with wheels at ``(x, y)`` on ground height ``z``; returns its length (metres)."""
    kind = rng.random()
    if kind < 0.6:
        cl, cw, ch, cab = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.95), rng.uniform(0.6, 0.8), rng.uniform(0.45, 0.6)
    elif kind < 0.85:
        cl, cw, ch, cab = rng.uniform(4.4, 5.0), rng.uniform(1.85, 2.0), rng.uniform(0.8, 1.0), rng.uniform(0.6, 0.75)
    else:
        cl, cw, ch, cab = rng.uniform(5.0, 6.5), rng.uniform(1.9, 2.1), rng.uniform(1.6, 2.2), 0.0
    R = _rot_z(yaw)
    c = np.array([x, y, 0.0])
    b.box((cl, cw, ch), c + np.array([0, 0, z + 0.3 + ch / 2]), R)
    if cab > 0:
        off = R @ np.array([-cl * 0.05, 0.0, 0.0])
        b.box((cl * 0.55, cw * 0.9, cab), c + off + np.array([0, 0, z + 0.3 + ch + cab / 2]), R)
    wheel_R = R @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)
    for wx in (-cl / 2 + 0.8, cl / 2 - 0.8):
        for wy in (-1, 1):
            p = c + R @ np.array([wx, wy * cw / 2, 0.0])
            b.cylinder(0.32, 0.2, (p[0], p[1], z + 0.32), R=wheel_R, segments=10)
    return cl


def _tree(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, z: float) -> None:
    if rng.random() < 0.3:  # conifer: trunk and a tapered superquadric cone
        h, r = rng.uniform(3.0, 8.0), rng.uniform(1.0, 2.2)
        b.cylinder(rng.uniform(0.1, 0.2), h * 0.3, (x, y, z), segments=8)
        b.superquadric((r, r, h * 0.45), 1.0, 1.0, (x, y, z + h * 0.3 + h * 0.4), taper=-0.9, n_u=12, n_v=14)
        return
    h = rng.uniform(1.5, 4.0)
    b.cylinder(rng.uniform(0.1, 0.3), h, (x, y, z), segments=10)
    for _ in range(int(rng.integers(2, 5))):  # a crown of a few overlapping blobs
        r = rng.uniform(0.8, 2.0)
        b.superquadric((r, r * rng.uniform(0.7, 1.2), r * rng.uniform(0.6, 1.0)), rng.uniform(0.7, 1.2), 1.0,
                       (x + rng.normal(0, 0.7), y + rng.normal(0, 0.7), z + h + r * 0.6 + rng.uniform(0, 1.0)),
                       n_u=10, n_v=14)


def _build_detailed_street(rng: np.random.Generator) -> Scene:
    L = 160.0
    road = rng.uniform(3.5, 6.5)
    walk = rng.uniform(2.0, 4.5)
    grade = rng.uniform(-0.05, 0.05)  # up to 5 % slope along the street
    camber = rng.uniform(0.0, 0.12)  # crown height of the carriageway above its edges
    kerb = rng.uniform(0.1, 0.2)
    info = {"road_half_width": road, "length": L, "grade": grade, "camber": camber, "kerb": kerb, "detail": 1}
    b = MeshBuilder()
    xs = np.linspace(-L / 2, L / 2, 41)
    ys = np.linspace(-road, road, 9)
    _heightfield(b, xs, ys, ground_height(info, *np.meshgrid(xs, ys, indexing="ij")))
    far = road + walk + 30.0
    for side in (-1, 1):
        # Sidewalk: a kerb face rising ``kerb`` above the road edge, then a flat (graded) walkway and terrain.
        y_in, y_out = side * road, side * far
        wy = np.array(sorted([y_in, side * (road + walk), y_out]))
        X, Y = np.meshgrid(xs, wy, indexing="ij")
        _heightfield(b, xs, wy, grade * X - camber + kerb + 0.0 * Y)
        kx = np.stack([xs, xs], 1)
        v = np.concatenate([np.stack([kx[:, 0], np.full(len(xs), y_in), grade * xs - camber], 1),
                            np.stack([kx[:, 1], np.full(len(xs), y_in), grade * xs - camber + kerb], 1)])
        n = len(xs)
        i = np.arange(n - 1)
        b.add(v, np.concatenate([np.stack([i, i + 1, i + 1 + n], 1), np.stack([i, i + 1 + n, i + n], 1)]))

        def gz(x: float) -> float:
            return grade * x - camber + kerb

        x = -L / 2
        while x < L / 2:
            w = rng.uniform(6.0, 22.0)
            if rng.random() < 0.15:
                x += w * 0.5
                continue
            h, d = rng.uniform(4.0, 22.0), rng.uniform(8.0, 15.0)
            setback = rng.uniform(0.0, 3.0)
            face = side * (road + walk + setback)
            z0 = gz(x + w / 2) - 1.0  # sunk into the slope so no gap opens under it
            b.box((w, d, h + 1.0), (x + w / 2, face + side * d / 2, z0 + (h + 1.0) / 2))
            for k in range(int(rng.integers(0, 4))):  # balconies, awnings and pilasters
                zz = gz(x) + rng.uniform(2.5, max(h - 1.0, 2.6))
                b.box((rng.uniform(1.5, 4.0), 0.8, 0.15), (x + rng.uniform(2, max(w - 2, 2.1)), face - side * 0.4, zz))
            if rng.random() < 0.4:
                for px in np.arange(x + 1.0, x + w - 0.5, rng.uniform(3.0, 6.0)):
                    b.box((0.4, 0.3, h), (px, face - side * 0.15, gz(px) + h / 2))
            x += w + rng.uniform(0.0, 1.5)
        # Sidewalk furniture and vegetation: poles, trees, bushes and hedges.
        x = -L / 2 + rng.uniform(0, 8)
        while x < L / 2:
            y = side * (road + rng.uniform(0.4, 1.2))
            kind = rng.random()
            if kind < 0.35:
                hp = rng.uniform(3.0, 8.0)
                b.cylinder(rng.uniform(0.05, 0.15), hp, (x, y, gz(x)), segments=10)
                if rng.random() < 0.5:
                    b.box((1.5, 0.1, 0.1), (x, y - side * 0.75, gz(x) + hp - 0.1))
            elif kind < 0.65:
                _tree(b, rng, x, y, gz(x))
            elif kind < 0.85:  # bushes: squashed blobs
                for _ in range(int(rng.integers(1, 4))):
                    r = rng.uniform(0.4, 1.0)
                    b.superquadric((r, r, r * 0.7), 0.9, 1.0, (x + rng.normal(0, 0.5), side * (road + walk * 0.6),
                                                                 gz(x) + r * 0.5), n_u=8, n_v=12)
            else:  # hedge along the back of the sidewalk
                hl = rng.uniform(3.0, 12.0)
                b.superquadric((hl / 2, 0.5, rng.uniform(0.5, 0.9)), 0.2, 0.4,
                               (x + hl / 2, side * (road + walk - 0.6), gz(x) + 0.4), n_u=8, n_v=16)
                x += hl
            x += rng.uniform(5.0, 20.0)
        # Parked vehicles along the kerb, a few moving ones in the lanes.
        x = -L / 2 + rng.uniform(0, 8)
        while x < L / 2:
            if rng.random() < 0.6:
                y = side * (road - 1.1)
                cl = _vehicle(b, rng, x + 2.5, y, float(ground_height(info, x + 2.5, y)), rng.normal(0, 0.03))
                x += cl + rng.uniform(1.0, 3.0)
            else:
                x += rng.uniform(5.0, 15.0)
        for _ in range(int(rng.integers(0, 3))):
            x = rng.uniform(-L / 2 + 10, L / 2 - 10)
            if abs(x) < 25:  # keep clear of where the sensor vehicle drives
                continue
            y = side * road * 0.45
            _vehicle(b, rng, x, y, float(ground_height(info, x, y)), (0.0 if side < 0 else np.pi) + rng.normal(0, 0.05))
    return _finish("outdoor", b, info)


def build_scene(kind: str, rng: np.random.Generator, **kwargs: Any) -> Scene:
    """Build a scene of ``kind`` (``"indoor"``, ``"outdoor"`` or ``"object"``) from ``rng``."""
    if kind == "indoor":
        return build_indoor_scene(rng, **kwargs)
    if kind == "outdoor":
        return build_outdoor_scene(rng, **kwargs)
    if kind == "object":
        return build_object_scene(rng, **kwargs)
    raise ValueError(f"unknown scene kind {kind!r}; expected one of {SCENE_KINDS}")
