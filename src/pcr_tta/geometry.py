"""Pure SE(3) geometry: rigid transforms, random motions and weighted Procrustes.

Conventions used everywhere in pcr-tta:

* points are rows, ``(N, 3)`` (or ``(B, N, 3)``), in metres;
* a transform is a 4x4 homogeneous matrix in the column convention ``y = R @ x + t``;
* ``T_target_source`` maps points expressed in the *source* frame into the *target* frame, so
  ``apply_transform(T_target_source, source)`` lands on ``target``.

All functions are differentiable, keep the input dtype and device, and accept float64 for ``gradcheck``.
"""

from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "apply_transform",
    "inverse_transform",
    "compose_transforms",
    "make_transform",
    "split_transform",
    "random_rotation",
    "random_translation",
    "random_transform",
    "axis_angle_to_matrix",
    "weighted_procrustes",
    "pairwise_distances",
    "rotation_error_rad",
    "ProcrustesResult",
    "InsufficientPointsError",
]


def pairwise_distances(a: Tensor, b: Tensor) -> Tensor:
    """Exact Euclidean distances ``(…, N, M)`` between point sets ``(…, N, D)`` and ``(…, M, D)``; differentiable.

    ``torch.cdist`` switches to the ``|a|² + |b|² − 2ab`` matrix-product form for large inputs, which cancels
    catastrophically for clouds far from the origin (a 2.5 mm spacing 1 m from the sensor, or LiDAR points 50 m
    out, get wrong neighbours in float32). Coordinates always go through this exact form.
    """
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")


def rotation_error_rad(T_est: Tensor, T_gt: Tensor, eps: float = 1e-6) -> Tensor:
    """Differentiable geodesic rotation error in radians between ``(4, 4)`` (or ``(3, 3)``) transforms.

    For losses; the metric (:func:`pcr_tta.metrics.rotation_error`, degrees, float64) clamps exactly at ``±1``,
    where ``arccos`` has an infinite gradient, so this one clamps ``eps`` inside.
    """
    R_est, R_gt = T_est[:3, :3], T_gt[:3, :3]
    cos = ((R_est.transpose(0, 1) @ R_gt).trace() - 1.0) / 2.0
    return torch.arccos(cos.clamp(-1.0 + eps, 1.0 - eps))


class InsufficientPointsError(ValueError):
    """Raised when a rigid fit has fewer than three effective (non-zero-weight) correspondences, or a cloud has
    fewer than three points left after a model's preprocessing."""


def _check_generator(generator: object) -> None:
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")


def _check_number(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def apply_transform(T: Tensor, points: Tensor) -> Tensor:
    """Apply ``T`` (4x4, ``y = R x + t``) to points.

    Args:
        T: ``(4, 4)`` or ``(B, 4, 4)`` transform mapping the points' frame into the output frame.
        points: ``(N, 3)`` or ``(B, N, 3)`` points.

    Returns:
        Transformed points with the shape of ``points``.

    Raises:
        ValueError: ``T`` is not ``(..., 4, 4)``, ``points`` not ``(..., 3)``, or their dtypes differ.
    """
    if T.dim() < 2 or tuple(T.shape[-2:]) != (4, 4):
        raise ValueError(f"apply_transform: T must have shape (4, 4) or (B, 4, 4), got {tuple(T.shape)}")
    if points.dim() < 1 or points.shape[-1] != 3:
        raise ValueError(f"apply_transform: points must have shape (N, 3) or (B, N, 3), got {tuple(points.shape)}")
    if T.dtype != points.dtype:
        raise ValueError(f"apply_transform: T is {T.dtype} but points are {points.dtype}; cast one of them")
    R = T[..., :3, :3]  # (B, 3, 3)
    t = T[..., :3, 3]  # (B, 3)
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)  # (B, N, 3)


def inverse_transform(T: Tensor) -> Tensor:
    """Invert a rigid transform in closed form: ``T_b_a -> T_a_b`` (``R^T``, ``-R^T t``)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def compose_transforms(T_c_b: Tensor, T_b_a: Tensor) -> Tensor:
    """Compose rigid transforms: ``T_c_a = T_c_b @ T_b_a`` (apply ``T_b_a`` first)."""
    return T_c_b @ T_b_a


def make_transform(R: Tensor, t: Tensor) -> Tensor:
    """Build a 4x4 (or ``(B, 4, 4)``) transform from a rotation ``(..., 3, 3)`` and translation ``(..., 3)``."""
    batch = R.shape[:-2]
    T = torch.zeros(*batch, 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def split_transform(T: Tensor) -> tuple[Tensor, Tensor]:
    """Return ``(R, t)`` of a 4x4 transform (views, not copies)."""
    return T[..., :3, :3], T[..., :3, 3]


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rodrigues' formula: ``(..., 3)`` axis-angle vectors (radians) to ``(..., 3, 3)`` rotation matrices."""
    angle = axis_angle.norm(dim=-1, keepdim=True)  # (..., 1)
    # The small-angle branch keeps the function finite and differentiable at zero rotation.
    small = angle < 1e-8
    axis = axis_angle / torch.where(small, torch.ones_like(angle), angle)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis.shape[:-1], 3, 3)
    a = angle.unsqueeze(-1)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(K)
    return eye + torch.sin(a) * K + (1.0 - torch.cos(a)) * (K @ K)


def random_rotation(
    generator: torch.Generator | None = None,
    *,
    max_angle_deg: float = 180.0,
    min_angle_deg: float = 0.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Sample a rotation matrix ``(3, 3)``.

    With the default ``max_angle_deg=180`` the rotation is uniform over SO(3) (the whole sphere, all three axes).
    Otherwise the axis is uniform on the sphere and the angle uniform in ``[min_angle_deg, max_angle_deg]``.
    Randomness comes only from ``generator`` (a CPU ``torch.Generator``); no global seed is touched.
    """
    _check_generator(generator)
    min_angle_deg = _check_number(min_angle_deg, "min_angle_deg")
    max_angle_deg = _check_number(max_angle_deg, "max_angle_deg")
    if not 0.0 <= min_angle_deg <= max_angle_deg <= 180.0:
        raise ValueError(f"need 0 <= min_angle_deg <= max_angle_deg <= 180, got {min_angle_deg}, {max_angle_deg}")
    if max_angle_deg >= 180.0 and min_angle_deg == 0.0:
        # Uniform on SO(3) via a uniform unit quaternion (Shoemake).
        q = torch.randn(4, generator=generator, dtype=torch.float64)
        q = q / q.norm()
        w, x, y, z = q.tolist()
        R = torch.tensor(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ],
            dtype=torch.float64,
        )
        return R.to(dtype=dtype, device=device)
    axis = torch.randn(3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm()
    u = torch.rand(1, generator=generator, dtype=torch.float64)
    angle = math.radians(min_angle_deg) + u * math.radians(max_angle_deg - min_angle_deg)
    return axis_angle_to_matrix(axis * angle).to(dtype=dtype, device=device)


def random_translation(
    generator: torch.Generator | None = None,
    *,
    max_norm: float = 0.6,
    min_norm: float = 0.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Sample a translation ``(3,)`` in metres: uniform direction, norm uniform in ``[min_norm, max_norm]``."""
    _check_generator(generator)
    min_norm = _check_number(min_norm, "min_norm")
    max_norm = _check_number(max_norm, "max_norm")
    if not 0.0 <= min_norm <= max_norm:
        raise ValueError(f"need 0 <= min_norm <= max_norm, got {min_norm}, {max_norm}")
    d = torch.randn(3, generator=generator, dtype=torch.float64)
    d = d / d.norm()
    r = min_norm + torch.rand(1, generator=generator, dtype=torch.float64) * (max_norm - min_norm)
    return (d * r).to(dtype=dtype, device=device)


def random_transform(
    generator: torch.Generator | None = None,
    *,
    max_angle_deg: float = 180.0,
    max_translation: float = 0.6,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Sample a 4x4 rigid transform (rotation as in :func:`random_rotation`, translation within a radius)."""
    R = random_rotation(generator, max_angle_deg=max_angle_deg, dtype=dtype, device=device)
    t = random_translation(generator, max_norm=max_translation, dtype=dtype, device=device)
    return make_transform(R, t)


class ProcrustesResult(NamedTuple):
    """Result of :func:`weighted_procrustes`: ``transform`` is ``T_target_source`` (4x4, ``y = R x + t``)."""

    transform: Tensor
    rotation: Tensor
    translation: Tensor
    effective_points: Tensor


def weighted_procrustes(
    source: Tensor,
    target: Tensor,
    weights: Tensor | None = None,
    *,
    eps: float = 1e-8,
    weight_threshold: float = 0.0,
    min_effective_points: int = 3,
) -> ProcrustesResult:
    """Weighted Kabsch: the rigid ``T_target_source`` minimising ``sum_i w_i ||R s_i + t - t_i||^2``.

    Reflections are corrected (``det R = +1``). The SVD runs in float64 (for stability with near-degenerate
    weights) and the result is cast back to the input dtype; gradients flow through points and weights.

    Args:
        source: ``(K, 3)`` or ``(B, K, 3)`` source-frame points of the correspondences.
        target: same shape, their target-frame counterparts.
        weights: ``(K,)`` / ``(B, K)`` non-negative weights (default: uniform).
        eps: added to the weight sum to keep the normalisation finite.
        weight_threshold: weights at or below this value are treated as zero (DGR-style pruning).
        min_effective_points: minimum number of correspondences with non-zero weight.

    Returns:
        :class:`ProcrustesResult` with ``transform`` ``(…, 4, 4)``.

    Raises:
        InsufficientPointsError: fewer than ``min_effective_points`` correspondences carry weight.
        TypeError: points or weights are not floating-point tensors.
        ValueError: mismatched shapes, negative weights, or NaN/inf in the points or weights (a diverged model;
            the fit would be NaN or the SVD would fail to converge).
    """
    for arg, name in ((source, "source"), (target, "target"), (weights, "weights")):
        if arg is not None and (not isinstance(arg, Tensor) or not arg.is_floating_point()):
            what = type(arg).__name__ if not isinstance(arg, Tensor) else str(arg.dtype)
            raise TypeError(f"weighted_procrustes: {name} must be a floating-point tensor, got {what}")
    if source.shape != target.shape or source.shape[-1] != 3 or source.dim() not in (2, 3):
        raise ValueError(
            f"source and target must have the same shape, (K, 3) or (B, K, 3); got {tuple(source.shape)} and {tuple(target.shape)}"
        )
    batched = source.dim() == 3
    src = source if batched else source.unsqueeze(0)  # (B, K, 3)
    tgt = target if batched else target.unsqueeze(0)
    if weights is None:
        w = torch.ones(src.shape[:2], dtype=src.dtype, device=src.device)
    else:
        w = weights if batched else weights.unsqueeze(0)  # (B, K)
        if w.shape != src.shape[:2]:
            raise ValueError(f"weights must have shape {tuple(source.shape[:-1])}, got {tuple(weights.shape)}")
        if bool((w.detach() < 0).any()):
            raise ValueError("weights must be non-negative")
    # One check (one device sync) for all three: NaN weights would otherwise count as zero-weight and NaN points
    # give a NaN fit or an SVD that does not converge.
    finite = torch.isfinite(src.detach()).all() & torch.isfinite(tgt.detach()).all() & torch.isfinite(w.detach()).all()
    if not bool(finite):
        raise ValueError("weighted_procrustes: source, target or weights contain NaN or infinite values")
    if weight_threshold > 0:
        w = torch.where(w > weight_threshold, w, torch.zeros_like(w))
    effective = (w.detach() > 0).sum(dim=1)  # (B,)
    if bool((effective < min_effective_points).any()):
        raise InsufficientPointsError(
            f"weighted Procrustes needs at least {min_effective_points} correspondences with non-zero weight, "
            f"got {effective.tolist()}"
        )
    dtype = src.dtype
    src64, tgt64, w64 = src.double(), tgt.double(), w.double()
    wn = w64 / (w64.sum(dim=1, keepdim=True) + eps)  # (B, K)
    mu_s = (wn.unsqueeze(-1) * src64).sum(dim=1, keepdim=True)  # (B, 1, 3)
    mu_t = (wn.unsqueeze(-1) * tgt64).sum(dim=1, keepdim=True)
    H = (src64 - mu_s).transpose(1, 2) @ (wn.unsqueeze(-1) * (tgt64 - mu_t))  # (B, 3, 3)
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(1, 2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(1, 2)))  # (B,)
    # sign(0) = 0 would collapse the rotation; treat the degenerate case as no reflection.
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    R = V @ D @ U.transpose(1, 2)  # (B, 3, 3)
    t = mu_t.squeeze(1) - (R @ mu_s.transpose(1, 2)).squeeze(-1)  # (B, 3)
    R, t = R.to(dtype), t.to(dtype)
    T = make_transform(R, t)
    if not batched:
        return ProcrustesResult(T[0], R[0], t[0], effective[0])
    return ProcrustesResult(T, R, t, effective)
