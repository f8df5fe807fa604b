"""Registration metrics, computed in float64.

``rotation_error`` (RE, degrees) and ``translation_error`` (TE, metres) follow the DGR / PointDSC evaluation code:
``RE = degrees(arccos(clip((tr(R_est^T R_gt) - 1) / 2, -1, 1)))`` and ``TE = ||t_est - t_gt||``. A pair is a success
when both are under the preset thresholds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import torch
from torch import Tensor

__all__ = [
    "RecallThresholds",
    "INDOOR",
    "OUTDOOR",
    "PRESETS",
    "rotation_error",
    "translation_error",
    "registration_success",
    "registration_recall",
]


@dataclass(frozen=True)
class RecallThresholds:
    """Success thresholds: rotation error in degrees and translation error in metres."""

    rotation_deg: float
    translation_m: float


INDOOR = RecallThresholds(rotation_deg=15.0, translation_m=0.30)  # 3DMatch protocol
OUTDOOR = RecallThresholds(rotation_deg=5.0, translation_m=0.60)  # KITTI protocol (DGR, PointDSC)
PRESETS = {"indoor": INDOOR, "outdoor": OUTDOOR}


def rotation_error(T_est: Tensor, T_gt: Tensor) -> Tensor:
    """Geodesic rotation error in degrees between ``(…, 4, 4)`` (or ``(…, 3, 3)``) transforms.

    The arccos argument is clamped to ``[-1, 1]`` so rounding never produces NaN. Returns float64.
    """
    R_est = T_est[..., :3, :3].double()
    R_gt = T_gt[..., :3, :3].double()
    trace = (R_est.transpose(-1, -2) @ R_gt).diagonal(dim1=-2, dim2=-1).sum(-1)
    cos = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos))


def translation_error(T_est: Tensor, T_gt: Tensor) -> Tensor:
    """Euclidean distance between the translations of ``(…, 4, 4)`` transforms, metres (float64)."""
    return (T_est[..., :3, 3].double() - T_gt[..., :3, 3].double()).norm(dim=-1)


def registration_success(T_est: Tensor, T_gt: Tensor, thresholds: RecallThresholds = INDOOR) -> Tensor:
    """Boolean success per transform: ``RE < rotation_deg`` and ``TE < translation_m``."""
    return (rotation_error(T_est, T_gt) < thresholds.rotation_deg) & (
        translation_error(T_est, T_gt) < thresholds.translation_m
    )


def registration_recall(
    rotation_errors: Sequence[float] | Tensor | Iterable[float],
    translation_errors: Sequence[float] | Tensor | Iterable[float],
    thresholds: RecallThresholds = INDOOR,
) -> float:
    """Fraction of pairs with ``RE < rotation_deg`` and ``TE < translation_m``.

    Args:
        rotation_errors: per-pair RE in degrees (NaN counts as a failure).
        translation_errors: per-pair TE in metres.
        thresholds: :data:`INDOOR` (15°, 0.30 m), :data:`OUTDOOR` (5°, 0.60 m) or custom.

    Returns:
        Recall in ``[0, 1]``; ``nan`` for zero pairs.
    """
    re = torch.as_tensor(list(rotation_errors) if not isinstance(rotation_errors, Tensor) else rotation_errors)
    te = torch.as_tensor(list(translation_errors) if not isinstance(translation_errors, Tensor) else translation_errors)
    re, te = re.double().reshape(-1), te.double().reshape(-1)
    if re.shape != te.shape:
        raise ValueError(f"got {re.numel()} rotation errors but {te.numel()} translation errors")
    if re.numel() == 0:
        return math.nan
    ok = (re < thresholds.rotation_deg) & (te < thresholds.translation_m)  # NaN compares False
    return float(ok.double().mean())
