"""A TENT-style test-time objective on the rejection network: the entropy of its inlier confidences.

Not one of Point-TTA's tasks: an alternative to compare it with (TENT, Wang et al., ICLR 2021, minimises the
entropy of a classifier's predictions on the test batch, adapting only the normalisation layers' affine
parameters). Here the "classifier" is the outlier-rejection network and the "batch" is the pair's own
feature-space correspondences, so the objective needs no head, no augmentation and no labels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .base import AuxContext, AuxiliaryTask, register_task

__all__ = ["InlierEntropy", "binary_entropy_with_logits"]


def binary_entropy_with_logits(logits: Tensor) -> Tensor:
    """Elementwise entropy (nats) of ``Bernoulli(sigmoid(logits))``, stable for any logit magnitude.

    ``H = p·softplus(−x) + (1 − p)·softplus(x)`` with ``p = sigmoid(x)`` (the two ``−log`` terms written without
    taking the log of a saturated probability). Maximal, ``log 2``, at ``x = 0``; tends to 0 as ``|x| → ∞``.
    """
    p = torch.sigmoid(logits)
    return p * F.softplus(-logits) + (1.0 - p) * F.softplus(logits)


@register_task("entropy")
class InlierEntropy(AuxiliaryTask):
    """Mean binary entropy of ``sigmoid(model.reject(source, target, corr))`` over the pair's correspondences.

    ``corr`` is the model's own ``match`` of the two clouds' features, computed once per adaptation call in
    :meth:`prepare` (matching is not differentiable, and fixing it keeps the objective's support constant across
    steps). The gradient reaches the rejection network's parameters (and the encoder only where ``reject`` reads
    features, e.g. DGR; PointDSC reads coordinates only). Parameter-free and option-free: it can be added to a
    trained wrapper at test time. Pair it with ``adapt="norm"`` for TENT proper.
    """

    name = "entropy"
    reads_only_reject = True

    def __init__(self) -> None:
        super().__init__()

    def prepare(self, model, source: Tensor, target: Tensor, ctx: AuxContext) -> tuple[Tensor, Tensor, Tensor]:
        """``(source, target, corr (K, 2))``: the clouds and their feature-space matches under the current weights."""
        with torch.no_grad():
            corr = model.match(ctx.encode(model, source).detach(), ctx.encode(model, target).detach())
        return source, target, corr

    def loss_from_plan(self, model, plan: tuple[Tensor, Tensor, Tensor], ctx: AuxContext) -> Tensor:
        source, target, corr = plan
        if corr.shape[0] == 0:
            raise ValueError("InlierEntropy: matching returned no correspondences (empty or degenerate clouds)")
        return binary_entropy_with_logits(model.reject(source, target, corr)).mean()

    def loss(self, model, source: Tensor, target: Tensor, ctx: AuxContext | None = None) -> Tensor:
        ctx = ctx or AuxContext()
        return self.loss_from_plan(model, self.prepare(model, source, target, ctx), ctx)
