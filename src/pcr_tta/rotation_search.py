"""Registration when the clouds' relative orientation is unknown: register the source under a few rotations.

A learned descriptor is only as rotation-robust as its training augmentation. The shipped encoders saw moderate
rotations (30 deg per cloud indoors, 15 deg outdoors, ``docs/training.md``), so a pair whose relative rotation is
much larger fails: on the real 3DMatch pairs, ``pointdsc-indoor`` registers all of them with the source turned by
45 deg about its frame's z axis (the camera's optical axis) and none turned by 90 deg or more; about random axes,
4 of 6 at 60 deg and none at 120 deg (``docs/rotation.md``). FPFH + RANSAC registers them all, because FPFH is
rotation-invariant (up to the sign of its normals: :attr:`pcr_tta.baselines.BaselineConfig.normal_orientation`).

:class:`RotationSearch` removes that limit at a price of K registrations per pair: the source is registered under
each candidate rotation ``R_k`` (about its centroid), and the estimate that most of its own correspondences agree
with (RANSAC's support count, at the model's inlier threshold) is kept, composed back into the source's frame.
Candidates only need to land one of them within the model's robust range of the true rotation: a ring of yaws
about the up axis for gravity-aligned scans (z of a LiDAR frame; y of a level camera frame, whose z is the optical
axis; the measured up vector of a tilted camera), a finite rotation group (scipy's ``T``, ``O`` or ``I``: 12, 24,
60 rotations) for arbitrary orientations.

Use it through :class:`~pcr_tta.TTAWrapper` (``rotation_search=``) or :func:`pcr_tta.pretrained`
(``rotation_search="yaw:8"``); test-time adaptation is unaffected (its auxiliary tasks see each cloud alone), and
every registration the wrapper makes (the unadapted one, the adapted one) searches.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from .geometry import apply_transform, axis_angle_to_matrix, inverse_transform
from .protocol import inlier_labels
from .types import RegistrationResult

__all__ = ["RotationSearch", "RotationSearchDiagnostics", "search_rotations", "support"]

AxisLike = Union[str, Sequence[float]]
_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def _check_threshold(threshold: object) -> None:
    if threshold is None:
        return
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not math.isfinite(threshold) \
            or threshold <= 0:
        raise ValueError(f"threshold must be None or a positive number of metres, got {threshold!r}")


def _axis(axis: AxisLike) -> np.ndarray:
    if isinstance(axis, str):
        if "," in axis:  # "a,b,c", as RotationSearch.spec writes a vector axis
            try:
                return _axis([float(v) for v in axis.split(",")])
            except ValueError:
                raise ValueError(f"axis must be 'x', 'y', 'z' or a finite non-zero 3-vector such as '0,-0.9,-0.4', "
                                 f"got {axis!r}") from None
        if axis.lower() not in _AXES:
            raise ValueError(f"axis must be 'x', 'y', 'z' or a 3-vector, got {axis!r}")
        return np.array(_AXES[axis.lower()])
    a = np.asarray(axis, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all() or np.linalg.norm(a) < 1e-12:
        raise ValueError(f"axis must be 'x', 'y', 'z' or a finite non-zero 3-vector, got {axis!r}")
    return a / np.linalg.norm(a)


@dataclass(frozen=True, eq=False)
class RotationSearch:
    """Candidate rotations of the source for :func:`search_rotations` (``TTAWrapper(rotation_search=...)``).

    Build one with :meth:`yaw`, :meth:`group` or :meth:`parse` (``"yaw:8"``, ``"yaw:12:y"``, ``"group:I"``), or
    pass your own rotations.

    Attributes:
        rotations: ``(K, 3, 3)`` float64 proper rotations (``Rᵀ R = I``, ``det R = +1``), checked and copied.
            Candidate ``k`` registers the source rotated by ``rotations[k]`` about its centroid. Ties go to the
            earliest candidate, so put the identity first (the constructors do): a pair that needs no search then
            keeps its unrotated estimate unless another candidate is strictly better supported.
        threshold: metres; a correspondence supports an estimate when its residual under it is below this.
            ``None`` (default): the wrapped model's ``inlier_threshold``.
        spec: how the candidates were made (``"yaw:8:z"``, ``"group:I"``, ``"custom"``), for logs and records.

    Raises:
        TypeError / ValueError: ``rotations`` is not a ``(K, 3, 3)`` floating tensor of rotations, or ``threshold``
            is not positive.
    """

    rotations: Tensor
    threshold: float | None = None
    spec: str = "custom"

    def __post_init__(self) -> None:
        R = self.rotations
        if isinstance(R, np.ndarray):
            R = torch.from_numpy(R)
        if not isinstance(R, Tensor) or not R.is_floating_point():
            raise TypeError(f"rotations must be a floating (K, 3, 3) tensor, got {type(self.rotations).__name__}"
                            + (f" of {R.dtype}" if isinstance(R, Tensor) else ""))
        if R.dim() != 3 or R.shape[1:] != (3, 3) or R.shape[0] < 1:
            raise ValueError(f"rotations must have shape (K, 3, 3) with K >= 1, got {tuple(R.shape)}")
        R = R.detach().to("cpu", torch.float64).clone()
        if not bool(torch.isfinite(R).all()):
            raise ValueError("rotations contain NaN or inf")
        eye = torch.eye(3, dtype=torch.float64)
        ortho = (R.transpose(1, 2) @ R - eye).abs().amax(dim=(1, 2))
        det = torch.linalg.det(R)
        bad = ((ortho > 1e-5) | ((det - 1).abs() > 1e-5)).nonzero().flatten().tolist()
        if bad:
            k = bad[0]
            raise ValueError(f"rotations[{k}] is not a rotation (max |RᵀR - I| = {float(ortho[k]):.2g}, "
                             f"det = {float(det[k]):.6g}); {len(bad)} of {R.shape[0]} candidates fail")
        _check_threshold(self.threshold)
        if not isinstance(self.spec, str):
            raise TypeError(f"spec must be a str, got {type(self.spec).__name__}")
        object.__setattr__(self, "rotations", R)

    def __len__(self) -> int:
        return int(self.rotations.shape[0])

    def __repr__(self) -> str:
        return f"RotationSearch({self.spec!r}, {len(self)} rotations, threshold={self.threshold})"

    # -------------------------------------------------------------------------------------------- builders
    @classmethod
    def yaw(cls, k: int = 8, axis: AxisLike = "z", *, threshold: float | None = None) -> "RotationSearch":
        """``k`` rotations by ``360 deg * i / k`` (``i = 0 … k-1``, the identity first) about ``axis``.

        For clouds in an unknown heading about a known up direction ``axis``, in the source's frame: ``"z"`` for a
        LiDAR frame (x forward, y left, z up); ``"y"`` for a *level* camera frame (x right, y down, z forward: the
        synthetic indoor clouds, 3DMatch's fragments), where ``"z"`` is the optical axis and its ring searches
        rolls; the measured up vector (an IMU's gravity, the floor's normal) for a tilted camera, since a ring
        about the wrong axis misses a turn about the right one by up to twice the tilt. Choose ``k`` so that half
        the spacing, ``180 / k`` deg, lies inside the model's robust range.
        """
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        a = _axis(axis)
        angles = 2.0 * math.pi * torch.arange(k, dtype=torch.float64) / k
        R = axis_angle_to_matrix(angles[:, None] * torch.from_numpy(a))  # (k, 3, 3)
        name = axis.lower() if isinstance(axis, str) else ",".join(f"{v:g}" for v in a)
        return cls(R, threshold, f"yaw:{k}:{name}")

    @classmethod
    def group(cls, name: str = "O", *, threshold: float | None = None) -> "RotationSearch":
        """The rotations of a polyhedral group (``scipy.spatial.transform.Rotation.create_group``), identity first:
        ``"T"`` (tetrahedral, 12), ``"O"`` (octahedral, 24) or ``"I"`` (icosahedral, 60).

        For clouds in arbitrary orientations. Every rotation lies within 90 deg (``T``), 62.8 deg (``O``) or
        44.5 deg (``I``) of a candidate (see ``tests/test_rotation_search.py``).
        """
        from scipy.spatial.transform import Rotation

        if name not in ("T", "O", "I"):
            raise ValueError(f"group must be 'T', 'O' or 'I', got {name!r}")
        R = torch.from_numpy(Rotation.create_group(name).as_matrix())
        first = int((R - torch.eye(3, dtype=R.dtype)).abs().sum(dim=(1, 2)).argmin())
        order = [first] + [i for i in range(R.shape[0]) if i != first]
        return cls(R[order], threshold, f"group:{name}")

    @classmethod
    def parse(cls, spec: str, *, threshold: float | None = None) -> "RotationSearch":
        """``"yaw:K"``, ``"yaw:K:AXIS"`` (AXIS ``x``/``y``/``z`` or a vector ``a,b,c``) or ``"group:T|O|I"``, as the
        command line takes."""
        if not isinstance(spec, str):
            raise TypeError(f"a rotation search spec must be a str such as 'yaw:8', got {type(spec).__name__}")
        parts = spec.strip().split(":")
        try:
            if parts[0] == "yaw" and len(parts) in (2, 3):
                return cls.yaw(int(parts[1]), parts[2] if len(parts) == 3 else "z", threshold=threshold)
            if parts[0] == "group" and len(parts) == 2:
                return cls.group(parts[1], threshold=threshold)
        except ValueError as exc:
            raise ValueError(f"bad rotation search spec {spec!r}: {exc}") from None
        raise ValueError(f"bad rotation search spec {spec!r}: use 'yaw:K', 'yaw:K:AXIS' (AXIS x, y, z or a,b,c) or "
                         "'group:T', 'group:O', 'group:I'")

    # -------------------------------------------------------------------------------------------- geometry
    def candidates(self, source: Tensor) -> Tensor:
        """``(K, 4, 4)`` float64: candidate ``k`` rotates ``source`` ``(N, 3)`` by ``rotations[k]`` about its
        centroid (``x -> R_k (x - c) + c``), so the cloud stays where it was."""
        c = source.detach().to("cpu", torch.float64).mean(dim=0)
        A = torch.eye(4, dtype=torch.float64).repeat(len(self), 1, 1)
        A[:, :3, :3] = self.rotations
        A[:, :3, 3] = c - self.rotations @ c
        return A


@dataclass
class RotationSearchDiagnostics:
    """What a search did, in ``result.extras["rotation_search"]``.

    Attributes:
        spec: the search's :attr:`RotationSearch.spec`.
        index: the chosen candidate.
        transform: ``(4, 4)`` float64, the candidate motion applied to the source before registering it (the
            returned ``transform`` already includes it).
        supports: per candidate, its estimate's support (correspondences within ``threshold``); ``-1`` where the
            model raised on that candidate.
        threshold: metres, the support threshold used.
        seconds: wall time of all candidates.
    """

    spec: str
    index: int
    transform: Tensor
    supports: list[int] = field(default_factory=list)
    threshold: float = 0.0
    seconds: float = 0.0


def support(result: RegistrationResult, threshold: float) -> int:
    """Correspondences of ``result`` whose residual ``||T s - t||`` under its own transform is below ``threshold``
    (metres). Needs ``result.source_points`` / ``target_points`` (every model built on
    :class:`~pcr_tta.RegistrationModel` returns them)."""
    _check_threshold(threshold)
    if result.source_points is None or result.target_points is None:
        raise ValueError("support needs result.source_points and result.target_points (the points the "
                         "correspondence indices refer to)")
    corr = result.correspondences
    if corr.numel() == 0:
        return 0
    labels = inlier_labels(result.source_points.detach().double(), result.target_points.detach().double(), corr,
                           result.transform.detach().double(), threshold)
    return int(labels.sum())


def search_rotations(
    register: Callable[[Tensor, Tensor], RegistrationResult],
    source: Tensor,
    target: Tensor,
    search: RotationSearch,
    *,
    threshold: float | None = None,
) -> RegistrationResult:
    """Register ``source`` onto ``target`` under each of ``search``'s candidate rotations; keep the best supported.

    Args:
        register: ``(source (N, 3), target (M, 3)) -> RegistrationResult`` (e.g. a model, or a wrapper's plain
            registration); called once per candidate, on the rotated source.
        source: ``(N, 3)`` float, metres. target: ``(M, 3)``, same dtype and device.
        search: the candidates.
        threshold: support threshold in metres when ``search.threshold`` is ``None``.

    Returns:
        The chosen candidate's result expressed in the *original* source frame: ``transform`` is
        ``T_target_source`` (the candidate's estimate composed with its rotation), ``source_points`` are mapped
        back by the inverse rotation, so correspondences, residuals and ``support`` are unchanged.
        ``extras["rotation_search"]`` holds a :class:`RotationSearchDiagnostics`. Candidate ``k``'s registration is
        exactly ``register(R_k-rotated source, target)``.

    Raises:
        ValueError: no threshold (neither ``search.threshold`` nor ``threshold``).
        Exception: the last candidate's error when every candidate raised.
    """
    if not isinstance(search, RotationSearch):
        raise TypeError(f"search must be a RotationSearch, got {type(search).__name__}")
    tau = search.threshold if search.threshold is not None else threshold
    if tau is None:
        raise ValueError("no support threshold: give RotationSearch(threshold=...) or threshold=")
    _check_threshold(tau)
    t0 = time.perf_counter()
    A = search.candidates(source)
    src64 = source.detach().double()
    best: tuple[int, int, RegistrationResult] | None = None
    supports: list[int] = []
    error: Exception | None = None
    for k in range(len(search)):
        rotated = apply_transform(A[k].to(src64.device), src64).to(source.dtype)
        try:
            result = register(rotated, target)
        except Exception as exc:  # one bad candidate (too few matches, ...) must not end the search
            supports.append(-1)
            error = exc
            continue
        supports.append(support(result, tau))
        if best is None or supports[-1] > best[0]:
            best = (supports[-1], k, result)
    if best is None:
        assert error is not None
        raise error
    _, k, result = best
    A_k = A[k].to(device=result.transform.device)
    transform = (result.transform.double() @ A_k).to(result.transform.dtype)
    src_pts = result.source_points
    if src_pts is not None:
        src_pts = apply_transform(inverse_transform(A_k).to(src_pts.device), src_pts.double()).to(src_pts.dtype)
    extras = dict(result.extras)
    extras["rotation_search"] = RotationSearchDiagnostics(spec=search.spec, index=k, transform=A[k], supports=supports,
                                                          threshold=float(tau), seconds=time.perf_counter() - t0)
    return replace(result, transform=transform, source_points=src_pts, extras=extras)
