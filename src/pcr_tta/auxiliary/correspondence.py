"""Auxiliary task 3: correspondence classification against a randomly moved copy (labels are free)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry import apply_transform, random_transform
from .base import AuxContext, PerCloudTask, point_spacing, register_task, subsample_indices

__all__ = ["CorrespondenceClassification"]


@dataclass(frozen=True)
class _CloudPlan:
    points: Tensor  # (n, 3) subsampled cloud
    moved: Tensor  # (n', 3) its moved, jittered, partial copy
    T: Tensor  # (4, 4) the motion, T_moved_points


@register_task("correspondence")
class CorrespondenceClassification(PerCloudTask):
    """Classify correspondences between a cloud and a randomly rotated and translated copy of it.

    For each cloud ``X`` of the pair: draw ``T`` with a rotation in ``[0°, max_rotation_deg]`` about a uniformly
    random axis (the default 180° is uniform over all of SO(3)) and a translation of norm in
    ``[0, max_translation]`` metres; build ``X' = T X`` (optionally jittered and subsampled so the copy is a
    realistic second scan), match ``X`` to ``X'`` by nearest neighbours in feature space with the model's own
    ``match``, score the matches with the model's own ``reject`` and apply class-balanced BCE against the labels
    ``||T x_i - x'_j|| < threshold`` — known exactly because ``T`` was drawn here. The task has no head of its own.

    Args:
        max_rotation_deg: rotation bound, degrees (paper: 360° on all axes, i.e. 180° geodesic).
        max_translation: translation bound, metres (paper: 0.6 m).
        inlier_threshold: metres; ``None`` uses the model's ``inlier_threshold``.
        jitter: Gaussian noise on the copy, in multiples of the median point spacing.
        keep_ratio: fraction of points kept in the copy (partial overlap).
        max_points: cap on points per cloud (subsampled before encoding both copies).
    """

    name = "correspondence"
    reads_only_reject = True

    def __init__(
        self,
        max_rotation_deg: float = 180.0,
        max_translation: float = 0.6,
        inlier_threshold: float | None = None,
        jitter: float = 0.25,
        keep_ratio: float = 0.8,
        max_points: int | None = 1024,
    ) -> None:
        super().__init__()
        if not 0 < keep_ratio <= 1:
            raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
        self.max_rotation_deg = max_rotation_deg
        self.max_translation = max_translation
        self.inlier_threshold = inlier_threshold
        self.jitter = jitter
        self.keep_ratio = keep_ratio
        self.max_points = max_points

    def _cloud_plan(self, model, points: Tensor, ctx: AuxContext) -> _CloudPlan:
        """The subsampled cloud, its moved copy and the motion (matches depend on the features)."""
        g = ctx.generator
        points = points[subsample_indices(points.shape[0], self.max_points, g, points.device)]
        T = random_transform(
            g, max_angle_deg=self.max_rotation_deg, max_translation=self.max_translation,
            dtype=points.dtype, device=points.device,
        )
        n_keep = max(3, int(round(self.keep_ratio * points.shape[0])))
        keep = torch.randperm(points.shape[0], generator=g)[:n_keep].to(points.device)  # also shuffles the order
        noise = torch.randn((n_keep, 3), generator=g, dtype=points.dtype).to(points.device)
        moved = apply_transform(T, points[keep]) + self.jitter * point_spacing(points) * noise
        return _CloudPlan(points, moved, T)

    def _cloud_loss(self, model, plan: _CloudPlan, ctx: AuxContext) -> Tensor:
        points, moved, T = plan.points, plan.moved, plan.T
        corr = model.match(ctx.encode(model, points), ctx.encode(model, moved))
        if corr.shape[0] == 0:
            return points.sum() * 0.0
        logits = model.reject(points, moved, corr)
        thr = self.inlier_threshold if self.inlier_threshold is not None else model.inlier_threshold
        with torch.no_grad():
            residual = (apply_transform(T, points[corr[:, 0]]) - moved[corr[:, 1]]).norm(dim=1)
            labels = (residual < thr).to(logits.dtype)
            pos = labels.sum()
            pos_weight = ((labels.numel() - pos) / pos.clamp_min(1.0)).clamp(max=100.0)
        return F.binary_cross_entropy_with_logits(logits, labels, pos_weight=pos_weight)
