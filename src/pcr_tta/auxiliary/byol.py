"""Auxiliary task 2: BYOL feature learning (online encoder + projector + predictor vs. a target network)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ..functional import call_method
from ..geometry import apply_transform, make_transform, random_rotation
from .base import AuxContext, PerCloudTask, mlp, point_spacing, register_task, subsample_indices

__all__ = ["BYOL", "ViewAugmentation", "normalized_mse"]


@dataclass(frozen=True)
class ViewAugmentation:
    """Random view of a cloud: rotation about a random axis, isotropic scaling, Gaussian jitter.

    Attributes:
        max_rotation_deg: rotation angle bound, degrees.
        scale_range: ``(low, high)`` isotropic scale factors.
        jitter: Gaussian noise std in multiples of the cloud's median point spacing.
    """

    max_rotation_deg: float = 30.0
    scale_range: tuple[float, float] = (0.9, 1.1)
    jitter: float = 0.25

    def __call__(self, points: Tensor, generator: torch.Generator) -> Tensor:
        R = random_rotation(generator, max_angle_deg=self.max_rotation_deg, dtype=points.dtype, device=points.device)
        lo, hi = self.scale_range
        s = lo + (hi - lo) * float(torch.rand(1, generator=generator))
        centre = points.mean(dim=0, keepdim=True)
        out = apply_transform(make_transform(R, torch.zeros(3, dtype=points.dtype, device=points.device)), points - centre)
        noise = torch.randn(points.shape, generator=generator, dtype=points.dtype).to(points.device)
        return centre + s * out + self.jitter * point_spacing(points) * noise


@dataclass(frozen=True)
class _CloudPlan:
    v1: Tensor  # (N, 3) first view
    v2: Tensor  # (N, 3) second view
    idx: Tensor  # (S,) sampled rows (the same points in both views)
    z1: Tensor  # (S, D) target projection of v1
    z2: Tensor  # (S, D) target projection of v2


def normalized_mse(p: Tensor, z: Tensor) -> Tensor:
    """BYOL's regression loss ``||p/|p| - z/|z|||^2 = 2 - 2 cos(p, z)``, averaged over rows."""
    return (2.0 - 2.0 * F.cosine_similarity(p, z, dim=-1)).mean()


@register_task("byol")
class BYOL(PerCloudTask):
    """Point-level BYOL: two augmented views of the same cloud, so point ``i`` of one view is point ``i`` of the other.

    ``online = predictor(projector(encoder(view)))`` regresses ``target = projector'(encoder'(other view))`` where the
    primed networks use the reference parameters from :class:`AuxContext` (EMA copy during joint training, the
    pre-adaptation copy at test time and in the meta inner loop). The loss is symmetric, ``ℓ = L + L'``, computed on
    a random subset of points of both clouds of the pair. The target side never receives gradients.

    Args:
        feature_dim: encoder output channels ``C``.
        projection_dim: projector/predictor output size.
        hidden: MLP width.
        max_points: points sampled per cloud per call.
        augmentation: how views are drawn.
        ema_decay: τ of the target network's EMA (used by :class:`~pcr_tta.MetaAuxTrainer` during joint training).
    """

    name = "byol"

    def __init__(
        self,
        feature_dim: int,
        projection_dim: int = 64,
        hidden: int = 128,
        max_points: int | None = 256,
        augmentation: ViewAugmentation = ViewAugmentation(),
        ema_decay: float = 0.99,
    ) -> None:
        super().__init__()
        if not 0.0 <= ema_decay <= 1.0:
            raise ValueError(f"ema_decay must be in [0, 1], got {ema_decay}")
        self.projector = mlp([feature_dim, hidden, projection_dim])
        self.predictor = mlp([projection_dim, hidden, projection_dim])
        self.max_points = max_points
        self.augmentation = augmentation
        self.ema_decay = ema_decay

    def _target(self, model, view: Tensor, idx: Tensor, ctx: AuxContext) -> Tensor:
        with torch.no_grad():
            feats = ctx.encode_reference(model, view)[idx]
            proj_ref = ctx.reference_state(self.projector)
            if proj_ref:
                return call_method(self.projector, proj_ref, "forward", feats)
            return self.projector(feats)

    def _cloud_plan(self, model, points: Tensor, ctx: AuxContext) -> _CloudPlan:
        """Two views, the sampled points and the target network's projections of both views."""
        v1 = self.augmentation(points, ctx.generator)
        v2 = self.augmentation(points, ctx.generator)
        idx = subsample_indices(points.shape[0], self.max_points, ctx.generator, points.device)
        # The target network is the reference copy, fixed during adaptation: its projections belong to the plan.
        return _CloudPlan(v1, v2, idx, self._target(model, v1, idx, ctx), self._target(model, v2, idx, ctx))

    def _cloud_loss(self, model, plan: _CloudPlan, ctx: AuxContext) -> Tensor:
        p1 = self.predictor(self.projector(ctx.encode(model, plan.v1)[plan.idx]))
        p2 = self.predictor(self.projector(ctx.encode(model, plan.v2)[plan.idx]))
        return normalized_mse(p1, plan.z2) + normalized_mse(p2, plan.z1)
