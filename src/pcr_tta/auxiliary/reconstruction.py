"""Auxiliary task 1: point-cloud reconstruction from encoder features (L1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..geometry import pairwise_distances
from .base import AuxContext, PerCloudTask, mlp, point_spacing, register_task, subsample_indices

__all__ = ["Reconstruction"]


@dataclass(frozen=True)
class _CloudPlan:
    points: Tensor  # (N, 3) the cloud
    idx: Tensor  # (S,) sampled rows
    truth: Tensor  # (S, k, 3) neighbour offsets in units of the point spacing


@register_task("reconstruction")
class Reconstruction(PerCloudTask):
    """Reconstruct each point's local neighbourhood from its feature.

    The paper reconstructs the cloud with an L1 loss. A translation-invariant encoder (FCGF, the reference model)
    cannot know absolute coordinates, so the decoder reconstructs what a per-point feature *can* know: the offsets
    of the point's ``k`` nearest neighbours, in units of the cloud's point spacing. The neighbours form a set, so the
    loss is a symmetric L1 Chamfer distance between the ``k`` predicted and the ``k`` true offsets:
    ``mean_i min_j |p_i - q_j|_1 + mean_j min_i |p_i - q_j|_1``, averaged over sampled points.

    Args:
        feature_dim: encoder output channels ``C``.
        k: neighbours reconstructed per point.
        hidden: decoder width.
        max_points: points sampled per cloud per call (bounds the cost).
    """

    name = "reconstruction"

    def __init__(self, feature_dim: int, k: int = 8, hidden: int = 64, max_points: int | None = 512) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k = k
        self.max_points = max_points
        self.decoder = mlp([feature_dim, hidden, hidden, 3 * k])

    def _cloud_plan(self, model, points: Tensor, ctx: AuxContext) -> _CloudPlan:
        """Sampled points and their true neighbour offsets (no parameter involved)."""
        idx = subsample_indices(points.shape[0], self.max_points, ctx.generator, points.device)
        k = min(self.k, points.shape[0] - 1)
        with torch.no_grad():
            d = pairwise_distances(points[idx], points)  # (S, N)
            nbr = d.topk(k + 1, dim=1, largest=False).indices[:, 1:]  # (S, k), self excluded
            truth = (points[nbr] - points[idx].unsqueeze(1)) / point_spacing(points)  # (S, k, 3)
        return _CloudPlan(points, idx, truth)

    def _cloud_loss(self, model, plan: _CloudPlan, ctx: AuxContext) -> Tensor:
        feats = ctx.encode(model, plan.points)  # (N, C)
        k = plan.truth.shape[1]
        pred = self.decoder(feats[plan.idx]).reshape(-1, self.k, 3)[:, :k]  # (S, k, 3)
        cost = (pred.unsqueeze(2) - plan.truth.unsqueeze(1)).abs().sum(-1)  # (S, k, k) L1 distances
        return cost.min(dim=2).values.mean() + cost.min(dim=1).values.mean()
