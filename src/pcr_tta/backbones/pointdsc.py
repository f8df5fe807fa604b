"""PointDSC (Bai et al., CVPR 2021) in pure torch, and :class:`PointDSCModel`, its registration-protocol wrapper.

PointDSC rejects outlier correspondences with *spatial consistency*: two inlier correspondences ``(s_i, t_i)`` and
``(s_j, t_j)`` preserve lengths under a rigid motion, ``||s_i - s_j|| ≈ ||t_i - t_j||``. The network

1. builds the compatibility ``β_ij = clamp(1 - d_ij² / σ_d², 0)`` with ``d_ij = ||s_i - s_j|| - ||t_i - t_j||``;
2. encodes each correspondence (its mean-centred 6-D coordinates) with an SCNonlocal network whose attention is
   ``softmax(β ⊙ QKᵀ / sqrt(C))``; the classification head turns the *raw* encoder output into one confidence
   logit per correspondence, while the L2-normalised features serve only the feature similarity ``M`` and the
   feature-space k-NN (as in the official ``forward``);
3. picks seeds by non-maximum suppression of the confidence (radius ``nms_radius`` in the source cloud);
4. for each seed, gathers its ``k`` nearest neighbours in feature space, scores them by local spectral matching
   (leading eigenvector, by power iteration, of feature ⊙ spatial compatibility) and fits a weighted SVD;
5. keeps the hypothesis with the most inliers (its inliers are the testing-mode ``final_labels``) and refines it
   by IRLS (weights ``1 / (1 + (d/τ)²)``).

:class:`PointDSC` mirrors the official ``models/PointDSC.py`` (submodule names included, so the released
``model_best.pkl`` state_dicts load strictly) and its dict interface. Transforms are 4x4 homogeneous,
``y = R x + t``, mapping the source into the target frame (``T_target_source``); points are in metres.

Gradients: confidence logits and the feature-similarity matrix ``M`` are (twice) differentiable w.r.t. the
network parameters and ``corr_pos``; seeding, hypotheses and refinement are index selections and SVDs computed
without gradient (they are outside the TTA graph, as for every backbone in pcr-tta).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check_points, check_shape, check_transform
from ..geometry import InsufficientPointsError, pairwise_distances, weighted_procrustes
from ..matching import MatchMode
from ..protocol import inlier_labels
from ..types import RegistrationResult
from ._common import VoxelEncoderModel

__all__ = [
    "PointDSC",
    "PointDSCModel",
    "NonLocalNet",
    "NonLocalBlock",
    "pointdsc_loss",
    "spatial_compatibility",
    "power_iteration",
    "spectral_matching",
    "make_corr_pos",
]


# ------------------------------------------------------------------------------------------ pure functions
def spatial_compatibility(
    src_keypts: Tensor, tgt_keypts: Tensor, sigma_d: float | Tensor, *, src_dist: Tensor | None = None
) -> Tensor:
    """Pairwise length-consistency ``clamp(1 - (||s_i - s_j|| - ||t_i - t_j||)² / σ_d², 0)``.

    Args:
        src_keypts: ``(B, N, 3)`` source points of the correspondences, metres.
        tgt_keypts: ``(B, N, 3)`` their target points.
        sigma_d: length tolerance σ_d, metres (0.10 on 3DMatch, 1.2 on KITTI in the official release).
        src_dist: ``pairwise_distances(src_keypts, src_keypts)`` ``(B, N, N)`` when the caller already has it
            (PointDSC's seed NMS needs it too); read, not modified.

    Returns:
        ``(B, N, N)`` compatibility in ``[0, 1]`` (1 on the diagonal).
    """
    if src_dist is None:
        src_dist = pairwise_distances(src_keypts, src_keypts)
    else:
        check_shape(src_dist, [src_keypts.shape[0], src_keypts.shape[1], src_keypts.shape[1]], "src_dist")
    d = src_dist - pairwise_distances(tgt_keypts, tgt_keypts)
    if torch.is_grad_enabled() and (d.requires_grad or (isinstance(sigma_d, Tensor) and sigma_d.requires_grad)):
        return torch.clamp(1.0 - d**2 / sigma_d**2, min=0.0)
    # Without autograd the same arithmetic in place: one (B, N, N) block instead of five.
    return d.square_().div_(sigma_d**2).neg_().add_(1.0).clamp_(min=0.0)


def power_iteration(M: Tensor, num_iterations: int = 10) -> Tensor:
    """Leading eigenvector of non-negative symmetric matrices by power iteration (PointDSC's ``'power'`` method).

    Args:
        M: ``(B, K, K)`` non-negative affinity matrices.
        num_iterations: maximum number of iterations (stops early once the vector no longer changes).

    Returns:
        ``(B, K)`` non-negative eigenvectors with unit L2 norm (up to a 1e-6 stabiliser).
    """
    v = torch.ones_like(M[:, :, :1])
    last = v
    for _ in range(num_iterations):
        v = torch.bmm(M, v)
        v = v / (v.norm(dim=1, keepdim=True) + 1e-6)
        if torch.allclose(v, last):
            break
        last = v
    return v.squeeze(-1)


def spectral_matching(
    src_keypts: Tensor,
    tgt_keypts: Tensor,
    sigma_d: float = 0.10,
    *,
    feature_similarity: Tensor | None = None,
    num_iterations: int = 10,
) -> Tensor:
    """Inlier scores of correspondences by spectral matching (Leordeanu & Hebert), as in PointDSC's NSM step.

    Inliers are mutually length-consistent and form the dominant cluster of the compatibility graph; its leading
    eigenvector scores them high and outliers near zero.

    Args:
        src_keypts: ``(K, 3)`` or ``(B, K, 3)`` source points, metres.
        tgt_keypts: same shape, target points.
        sigma_d: length tolerance, metres.
        feature_similarity: optional ``(…, K, K)`` feature compatibility multiplied in (PointDSC's ``β ⊙ γ``).
        num_iterations: power-iteration steps.

    Returns:
        ``(K,)`` / ``(B, K)`` non-negative scores, normalised to sum to 1 per batch item.
    """
    batched = src_keypts.dim() == 3
    s = src_keypts if batched else src_keypts.unsqueeze(0)
    t = tgt_keypts if batched else tgt_keypts.unsqueeze(0)
    if s.shape != t.shape or s.shape[-1] != 3:
        raise ValueError(f"src_keypts and tgt_keypts must both be (K, 3) or (B, K, 3), got {tuple(src_keypts.shape)}"
                         f" and {tuple(tgt_keypts.shape)}")
    M = spatial_compatibility(s, t, sigma_d)
    if feature_similarity is not None:
        M = M * (feature_similarity if batched else feature_similarity.unsqueeze(0))
    M = M * (1.0 - torch.eye(M.shape[-1], dtype=M.dtype, device=M.device))
    w = power_iteration(M, num_iterations)
    w = w / (w.sum(dim=-1, keepdim=True) + 1e-6)
    return w if batched else w[0]


def make_corr_pos(src_keypts: Tensor, tgt_keypts: Tensor) -> Tensor:
    """PointDSC's network input: ``[s - mean(s), t - mean(t)]``, ``(…, N, 6)`` (the official data loader's)."""
    return torch.cat(
        [src_keypts - src_keypts.mean(dim=-2, keepdim=True), tgt_keypts - tgt_keypts.mean(dim=-2, keepdim=True)],
        dim=-1,
    )


def pointdsc_loss(
    logits: Tensor,
    M: Tensor,
    labels: Tensor,
    *,
    bce_weight: float = 1.0,
    spectral_weight: float = 1.0,
    balanced: bool = False,
) -> Tensor:
    """PointDSC's training loss: BCE on the confidence logits + SpectralMatchingLoss on ``M``.

    The spectral matching loss is the MSE between the feature-similarity matrix ``M`` and the ideal one
    ``l lᵀ`` (1 where both correspondences are inliers), diagonal excluded as in ``M``. The official release
    trains with ``balanced=False`` and gives its TransformationLoss weight 0, so it is left out.

    Args:
        logits: ``(N,)`` or ``(B, N)`` confidence logits.
        M: ``(N, N)`` or ``(B, N, N)`` feature similarity (``final_labels`` / ``M`` of a training-mode forward).
        labels: ``(N,)`` / ``(B, N)`` ground-truth inlier labels in {0, 1}.
        bce_weight: weight of the classification term.
        spectral_weight: weight of the spectral matching term.
        balanced: class-balance both terms (``pos_weight = #neg/#pos`` in the BCE; equal weight for the inlier
            and non-inlier entries of ``M``), the official ``balanced=True`` option.

    Returns:
        Scalar loss.
    """
    if logits.dim() == 1:
        logits, M, labels = logits.unsqueeze(0), M.unsqueeze(0), labels.unsqueeze(0)
    check_shape(M, [logits.shape[0], logits.shape[1], logits.shape[1]], "M")
    if labels.shape != logits.shape:
        raise ValueError(f"labels must have the shape of logits {tuple(logits.shape)}, got {tuple(labels.shape)}")
    labels = labels.to(logits.dtype)
    if balanced:
        num_pos = torch.relu(labels.sum() - 1) + 1
        num_neg = torch.relu((1 - labels).sum() - 1) + 1
        bce = F.binary_cross_entropy_with_logits(logits, labels, pos_weight=(num_neg / num_pos).detach())
    else:
        bce = F.binary_cross_entropy_with_logits(logits, labels)
    eye = torch.eye(labels.shape[1], dtype=labels.dtype, device=labels.device)
    gt_M = labels[:, :, None] * labels[:, None, :] * (1.0 - eye)
    if balanced:
        pos = ((M - 1.0) ** 2 * gt_M).sum(dim=(1, 2)) / (gt_M.sum(dim=(1, 2)) + 1e-10)
        neg = (M**2 * (1 - gt_M)).sum(dim=(1, 2)) / ((1 - gt_M).sum(dim=(1, 2)) + 1e-10)
        sm = (0.5 * pos + 0.5 * neg).mean()
    else:
        sm = F.mse_loss(M, gt_M)
    return bce_weight * bce + spectral_weight * sm


# ------------------------------------------------------------------------------------------------ modules
class NonLocalBlock(nn.Module):
    """SCNonlocal block: attention ``softmax(β ⊙ QKᵀ / sqrt(C))`` over correspondences, residual message.

    Submodule names (``fc_message``, ``projection_q/k/v``) follow the official code so state_dicts load.
    """

    def __init__(self, num_channels: int = 128, num_heads: int = 1) -> None:
        super().__init__()
        half = num_channels // 2
        self.fc_message = nn.Sequential(
            nn.Conv1d(num_channels, half, kernel_size=1),
            nn.BatchNorm1d(half),
            nn.ReLU(),
            nn.Conv1d(half, half, kernel_size=1),
            nn.BatchNorm1d(half),
            nn.ReLU(),
            nn.Conv1d(half, num_channels, kernel_size=1),
        )
        self.projection_q = nn.Conv1d(num_channels, num_channels, kernel_size=1)
        self.projection_k = nn.Conv1d(num_channels, num_channels, kernel_size=1)
        self.projection_v = nn.Conv1d(num_channels, num_channels, kernel_size=1)
        self.num_channels = num_channels
        self.head = num_heads

    def forward(self, feat: Tensor, attention: Tensor) -> Tensor:
        """``feat`` ``(B, C, N)``, ``attention`` (spatial compatibility) ``(B, N, N)`` -> ``(B, C, N)``."""
        bs, n = feat.shape[0], feat.shape[-1]
        c = self.num_channels // self.head
        # 1/sqrt(C) scales Q (C x N) rather than the logits (N x N), and β multiplies the logits in place: two
        # fewer passes and allocations over the N x N block, the most expensive part of plain outdoor inference.
        # In place is safe under autograd: the product's backward needs Q and K, not its output.
        Q = (self.projection_q(feat) * c**-0.5).view(bs, self.head, c, n)
        K = self.projection_k(feat).view(bs, self.head, c, n)
        V = self.projection_v(feat).view(bs, self.head, c, n)
        logits = torch.matmul(Q.transpose(-1, -2), K)  # (B, H, N, N): logits[o, i] = q_o · k_i / sqrt(C)
        weight = torch.softmax(logits.mul_(attention[:, None, :, :]), dim=-1)
        message = torch.matmul(V, weight.transpose(-1, -2)).reshape(bs, -1, n)  # (B, H, C, N)
        return feat + self.fc_message(message)


class NonLocalNet(nn.Module):
    """``layer0`` (1x1 conv) then ``num_layers`` x (PointCN: conv + BatchNorm1d + ReLU, NonLocalBlock)."""

    def __init__(self, in_dim: int = 6, num_layers: int = 6, num_channels: int = 128) -> None:
        super().__init__()
        self.num_layers = num_layers
        self.blocks = nn.ModuleDict()
        self.layer0 = nn.Conv1d(in_dim, num_channels, kernel_size=1, bias=True)
        for i in range(num_layers):
            self.blocks[f"PointCN_layer_{i}"] = nn.Sequential(
                nn.Conv1d(num_channels, num_channels, kernel_size=1, bias=True),
                nn.BatchNorm1d(num_channels),
                nn.ReLU(),
            )
            self.blocks[f"NonLocal_layer_{i}"] = NonLocalBlock(num_channels)

    def forward(self, corr_feat: Tensor, corr_compatibility: Tensor) -> Tensor:
        """``corr_feat`` ``(B, in_dim, N)``, ``corr_compatibility`` ``(B, N, N)`` -> ``(B, C, N)``."""
        feat = self.layer0(corr_feat)
        for i in range(self.num_layers):
            feat = self.blocks[f"PointCN_layer_{i}"](feat)
            feat = self.blocks[f"NonLocal_layer_{i}"](feat, corr_compatibility)
        return feat


class PointDSC(nn.Module):
    """Native PointDSC outlier rejection + robust solver with the official dict interface.

    Args:
        in_dim: correspondence input channels (6: mean-centred source xyz ‖ target xyz).
        num_layers: PointCN + NonLocal layers (the released 3DMatch/KITTI models use 12).
        num_channels: feature width.
        num_iterations: power-iteration steps of the local spectral matching.
        ratio: at most ``ratio * N`` seeds.
        inlier_threshold: metres; hypothesis scoring and output labels (0.10 3DMatch, 0.6 KITTI).
        sigma_d: spatial-compatibility length tolerance σ_d, metres (0.10 / 1.2); stored as ``sigma_spat``.
        k: feature-space neighbours per seed (capped at ``N - 1``).
        nms_radius: seed NMS radius in the source cloud, metres (testing mode; the official test scripts pass
            ``nms_radius = inlier_threshold``).
        refine_threshold: τ of the IRLS post-refinement, metres (default ``inlier_threshold``). The official code
            hard-codes τ = 0.10 when ``inlier_threshold == 0.10`` and 1.2 otherwise; pass ``1.2`` to reproduce
            KITTI (:meth:`pcr_tta.adapters.PointDSCAdapter.from_checkpoint` applies that rule itself).
        refine_iterations: IRLS iterations (20, stopping early when the inlier count is stable).
        max_correspondences: refuse inputs with more correspondences than this (the network is O(N²) in memory:
            about ``12 · N² · 4`` bytes per layer kept for backward); ``None`` disables the check.
        generator: initialise the weights from this ``torch.Generator`` (reproducible); default: torch's
            global RNG, like any ``nn.Module``.

    Forward input (dict): ``corr_pos`` ``(B, N, 6)``, ``src_keypts`` / ``tgt_keypts`` ``(B, N, 3)`` metres, and
    optionally the key ``testing`` (as officially, its *presence* selects testing mode; ``testing=False`` is
    rejected rather than silently meaning testing).

    Forward output (dict):
        ``final_trans`` ``(B, 4, 4)`` ``T_target_source``; ``final_labels`` ``(B, N)`` — confidence logits in
        training mode; in testing mode 0/1 labels, the inliers (``< inlier_threshold``) of the best hypothesis
        *before* post-refinement, as officially; ``M`` ``(B, N, N)`` feature similarity (training) or ``None``
        (testing). Extra keys (not official): ``confidence`` (logits, both modes), ``seeds`` ``(B, S)``,
        ``corr_features`` ``(B, N, C)`` (raw SCNonlocal output, the classification head's input).
    """

    def __init__(
        self,
        in_dim: int = 6,
        num_layers: int = 12,
        num_channels: int = 128,
        num_iterations: int = 10,
        ratio: float = 0.1,
        inlier_threshold: float = 0.10,
        sigma_d: float = 0.10,
        k: int = 40,
        nms_radius: float = 0.10,
        *,
        refine_threshold: float | None = None,
        refine_iterations: int = 20,
        max_correspondences: int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        for name, value in (("inlier_threshold", inlier_threshold), ("sigma_d", sigma_d), ("nms_radius", nms_radius)):
            if not value > 0:
                raise ValueError(f"{name} must be positive (metres), got {value}")
        if k < 1 or num_layers < 0 or num_iterations < 1:
            raise ValueError(f"need k >= 1, num_layers >= 0, num_iterations >= 1; got {k}, {num_layers}, {num_iterations}")
        self.num_iterations = num_iterations
        self.ratio = ratio
        self.num_channels = num_channels
        self.inlier_threshold = inlier_threshold
        self.sigma = nn.Parameter(torch.tensor([1.0]), requires_grad=True)
        self.sigma_spat = nn.Parameter(torch.tensor([float(sigma_d)]), requires_grad=False)
        self.k = k
        self.nms_radius = nms_radius
        self.refine_threshold = inlier_threshold if refine_threshold is None else refine_threshold
        self.refine_iterations = refine_iterations
        self.max_correspondences = max_correspondences
        self.encoder = NonLocalNet(in_dim=in_dim, num_layers=num_layers, num_channels=num_channels)
        self.classification = nn.Sequential(
            nn.Conv1d(num_channels, 32, kernel_size=1, bias=True),
            nn.ReLU(),
            nn.Conv1d(32, 32, kernel_size=1, bias=True),
            nn.ReLU(),
            nn.Conv1d(32, 1, kernel_size=1, bias=True),
        )
        for m in self.modules():
            if isinstance(m, (nn.Conv1d, nn.Linear)):
                nn.init.xavier_normal_(m.weight, gain=1, generator=generator)
                if generator is not None and m.bias is not None:
                    # torch's default bias init, redrawn from the explicit generator for reproducibility.
                    bound = 1.0 / m.weight[0].numel() ** 0.5
                    nn.init.uniform_(m.bias, -bound, bound, generator=generator)
            elif isinstance(m, nn.BatchNorm1d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    # ------------------------------------------------------------------------------------ network stages
    def compatibility(self, src_keypts: Tensor, tgt_keypts: Tensor, *, src_dist: Tensor | None = None) -> Tensor:
        """Spatial compatibility ``(B, N, N)`` with σ_d = ``sigma_spat`` (no gradient, as officially).

        ``src_dist``: the source points' distance matrix ``(B, N, N)`` if already computed (see
        :func:`spatial_compatibility`).
        """
        with torch.no_grad():
            sigma = self.sigma_spat.to(src_keypts.dtype)
            return spatial_compatibility(src_keypts, tgt_keypts, sigma, src_dist=src_dist)

    def features(self, corr_pos: Tensor, compatibility: Tensor) -> Tensor:
        """Raw SCNonlocal correspondence features ``(B, N, C)`` from ``corr_pos`` ``(B, N, 6)``.

        Not normalised: the confidence head takes them as they are (officially), while :meth:`feature_similarity`
        and :meth:`cal_seed_trans` L2-normalise them first.
        """
        return self.encoder(corr_pos.transpose(1, 2), compatibility).transpose(1, 2)

    def confidence(self, corr_features: Tensor) -> Tensor:
        """Confidence logits ``(B, N)`` from the raw features ``(B, N, C)`` of :meth:`features`."""
        return self.classification(corr_features.transpose(1, 2)).squeeze(1)

    def feature_similarity(self, corr_features: Tensor) -> Tensor:
        """``M = clamp(1 - (1 - fᵢ·fⱼ) / σ², 0, 1)`` with zero diagonal, ``(B, N, N)`` (SpectralMatchingLoss input).

        ``f`` are the L2-normalised ``corr_features`` ``(B, N, C)`` (raw or already normalised: normalising is
        idempotent).
        """
        unit = F.normalize(corr_features, p=2, dim=-1)
        M = unit @ unit.transpose(1, 2)
        M = torch.clamp(1 - (1 - M) / self.sigma**2, min=0, max=1)
        return M * (1.0 - torch.eye(M.shape[-1], dtype=M.dtype, device=M.device))

    # ------------------------------------------------------------------------------- hypothesis stages
    @torch.no_grad()
    def pick_seeds(self, src_dist: Tensor, scores: Tensor, radius: float, max_num: int) -> Tensor:
        """Seeds by non-maximum suppression: local confidence maxima within ``radius`` (source space), ranked.

        Args:
            src_dist: ``(B, N, N)`` source-point distances, metres.
            scores: ``(B, N)`` confidence.
            radius: NMS radius, metres.
            max_num: number of seeds returned.

        Returns:
            ``(B, min(max_num, N))`` int64 correspondence indices, ranked by ``score · is_local_max`` as officially:
            local maxima with positive logits first, then every suppressed entry (rank 0), then local maxima with
            negative logits. Ties (rank 0) are broken by index; the official unstable sort leaves their order
            implementation-defined.
        """
        is_local_max = ((scores[:, :, None] >= scores[:, None, :]) | (src_dist >= radius)).all(dim=-1)
        rank = scores * is_local_max.to(scores.dtype)
        order = torch.argsort(rank, dim=1, descending=True, stable=True)
        return order[:, : min(max_num, scores.shape[1])]

    @torch.no_grad()
    def cal_seed_trans(self, seeds: Tensor, corr_features: Tensor, src_keypts: Tensor, tgt_keypts: Tensor) -> Tensor:
        """One hypothesis per seed: feature k-NN, local spectral matching, weighted SVD -> ``(B, S, 4, 4)``.

        ``corr_features`` ``(B, N, C)`` are L2-normalised here (raw or normalised input gives the same result).
        """
        corr_features = F.normalize(corr_features, p=2, dim=-1)
        bs, n, c = corr_features.shape
        num_seeds = seeds.shape[1]
        k = max(1, min(self.k, n - 1))
        seed_feat = corr_features.gather(1, seeds[:, :, None].expand(-1, -1, c))  # (B, S, C)
        # Squared distances of unit vectors, 2 - 2 fᵢ·fⱼ, only from the seeds (not all N x N); the nearest (the
        # seed itself) is skipped, as officially.
        dist = 2 - 2 * seed_feat @ corr_features.transpose(1, 2)
        knn_idx = dist.topk(k=min(k + 1, n), dim=-1, largest=False).indices[:, :, 1 : k + 1]  # (B, S, k)
        k = knn_idx.shape[-1]
        flat = knn_idx.reshape(bs, -1)
        knn_feat = corr_features.gather(1, flat[:, :, None].expand(-1, -1, c)).view(bs, num_seeds, k, c)
        feat_M = knn_feat @ knn_feat.transpose(-1, -2)
        feat_M = torch.clamp(1 - (1 - feat_M) / self.sigma.to(feat_M.dtype) ** 2, min=0).view(-1, k, k)
        src_knn = src_keypts.gather(1, flat[:, :, None].expand(-1, -1, 3)).view(-1, k, 3)
        tgt_knn = tgt_keypts.gather(1, flat[:, :, None].expand(-1, -1, 3)).view(-1, k, 3)
        spat_M = spatial_compatibility(src_knn, tgt_knn, self.sigma_spat.to(src_knn.dtype))
        total = feat_M * spat_M * (1.0 - torch.eye(k, dtype=spat_M.dtype, device=spat_M.device))
        w = power_iteration(total, self.num_iterations)
        w = w / (w.sum(dim=-1, keepdim=True) + 1e-6)
        # min_effective_points=0: a degenerate seed gives a junk hypothesis that the inlier count discards.
        # eps=1e-6: the official rigid_transform_3d divides the weighted centroids by sum(w) + 1e-6.
        T = weighted_procrustes(src_knn, tgt_knn, w, eps=_CENTROID_EPS, min_effective_points=0).transform
        return T.view(bs, num_seeds, 4, 4)

    @torch.no_grad()
    def select_hypothesis(self, seedwise_trans: Tensor, src_keypts: Tensor, tgt_keypts: Tensor) -> Tensor:
        """The hypothesis ``(B, 4, 4)`` with the most correspondences within ``inlier_threshold``."""
        # einsum returns a view whose xyz axis is strided; torch's norm over a strided axis is ~8x slower than
        # over a contiguous one (45 vs 6 ms for 200 seeds x 2000 correspondences, one thread), so copy first.
        rotated = torch.einsum("bsij,bnj->bsni", seedwise_trans[:, :, :3, :3], src_keypts).contiguous()
        residual = (rotated + seedwise_trans[:, :, None, :3, 3] - tgt_keypts[:, None]).norm(dim=-1)  # (B, S, N)
        fitness = (residual < self.inlier_threshold).to(src_keypts.dtype).mean(dim=-1)
        best = fitness.argmax(dim=1)
        return seedwise_trans[torch.arange(seedwise_trans.shape[0], device=best.device), best]

    @torch.no_grad()
    def post_refinement(self, initial_trans: Tensor, src_keypts: Tensor, tgt_keypts: Tensor) -> Tensor:
        """IRLS: refit on the current inliers with weights ``1 / (1 + (d/τ)²)`` until the inlier count is stable.

        Up to ``refine_iterations`` refits; an item stops as soon as its inlier count (``< τ``) equals the previous
        one, as officially. Batched: each item stops on its own. An item with fewer than three inliers keeps its
        transform (the official code refits on one or two points, a degenerate SVD).
        """
        tau = self.refine_threshold
        trans = initial_trans.clone()
        previous = torch.zeros(trans.shape[0], dtype=torch.long, device=trans.device)
        active = torch.ones_like(previous, dtype=torch.bool)
        for _ in range(self.refine_iterations):
            residual = _residuals(trans, src_keypts, tgt_keypts)
            inlier = residual < tau
            count = inlier.sum(dim=1)
            active &= (count != previous) & (count >= 3)
            if not bool(active.any()):
                break
            previous = count
            w = torch.where(inlier, 1.0 / (1.0 + (residual / tau) ** 2), torch.zeros_like(residual))
            fit = weighted_procrustes(src_keypts[active], tgt_keypts[active], w[active], eps=_CENTROID_EPS).transform
            trans[active] = fit
        return trans

    # ------------------------------------------------------------------------------------------ forward
    def forward(self, data: dict[str, Any]) -> dict[str, Tensor | None]:
        """Official interface; see the class docstring for keys, shapes and the ``testing`` switch."""
        corr_pos, src_keypts, tgt_keypts = self._check_inputs(data)
        if "testing" in data and data["testing"] is False:
            raise ValueError(
                "PointDSC selects testing mode by the *presence* of the 'testing' key (as the official code); "
                "remove the key for training mode instead of passing testing=False"
            )
        testing = "testing" in data
        num_corr = corr_pos.shape[1]
        src_dist = pairwise_distances(src_keypts, src_keypts).detach() if testing else None  # compatibility + NMS
        compat = self.compatibility(src_keypts, tgt_keypts, src_dist=src_dist)
        corr_feat = self.features(corr_pos, compat)
        confidence = self.confidence(corr_feat)
        max_num = max(1, int(num_corr * self.ratio))
        if testing:
            with torch.no_grad():
                seeds = self.pick_seeds(src_dist, confidence.detach(), self.nms_radius, max_num)
        else:
            seeds = torch.argsort(confidence.detach(), dim=1, descending=True)[:, :max_num]
        final_trans = self.select_hypothesis(
            self.cal_seed_trans(seeds, corr_feat.detach(), src_keypts, tgt_keypts), src_keypts, tgt_keypts
        )
        if testing:
            # Officially the labels are the best hypothesis's inliers, taken before the refinement.
            with torch.no_grad():
                labels = (_residuals(final_trans, src_keypts, tgt_keypts) < self.inlier_threshold).to(corr_pos.dtype)
            final_trans = self.post_refinement(final_trans, src_keypts, tgt_keypts)
            M = None
        else:
            labels = confidence
            M = self.feature_similarity(corr_feat)
        return {
            "final_trans": final_trans,
            "final_labels": labels,
            "M": M,
            "confidence": confidence,
            "seeds": seeds,
            "corr_features": corr_feat,
        }

    def _check_inputs(self, data: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor]:
        if not isinstance(data, dict):
            raise TypeError(f"PointDSC.forward takes a dict with corr_pos/src_keypts/tgt_keypts, got {type(data).__name__}")
        missing = [key for key in ("corr_pos", "src_keypts", "tgt_keypts") if key not in data]
        if missing:
            raise ValueError(f"PointDSC input dict lacks {missing} (needs corr_pos [B,N,6], src_keypts/tgt_keypts [B,N,3])")
        corr_pos, src, tgt = data["corr_pos"], data["src_keypts"], data["tgt_keypts"]
        check_shape(src, ["B", "N", 3], "src_keypts")
        check_shape(tgt, [src.shape[0], src.shape[1], 3], "tgt_keypts")
        check_shape(corr_pos, [src.shape[0], src.shape[1], self.encoder.layer0.in_channels], "corr_pos")
        n = src.shape[1]
        if n < 3:
            raise InsufficientPointsError(f"PointDSC needs at least 3 correspondences, got {n}")
        if self.max_correspondences is not None and n > self.max_correspondences:
            raise ValueError(
                f"PointDSC got {n} correspondences, above max_correspondences={self.max_correspondences}: its "
                f"attention is O(N²) in memory (~{12 * n * n * 4 * self.encoder.num_layers / 2**30:.1f} GiB with "
                "gradients); subsample them (PointDSCModel does so by feature distance)"
            )
        param = self.sigma
        for name, x in (("corr_pos", corr_pos), ("src_keypts", src), ("tgt_keypts", tgt)):
            if x.dtype != param.dtype:
                raise TypeError(f"{name} is {x.dtype} but PointDSC's parameters are {param.dtype}; cast one of them "
                                f"(e.g. model.double())")
            if x.device != param.device:
                raise ValueError(f"{name} is on {x.device} but PointDSC is on {param.device}")
            if not bool(torch.isfinite(x).all()):
                raise ValueError(f"{name} contains NaN or infinite values")
        return corr_pos, src, tgt


#: The official rigid_transform_3d's stabiliser of the weight sum in the weighted centroids.
_CENTROID_EPS = 1e-6


def _residuals(T: Tensor, src: Tensor, tgt: Tensor) -> Tensor:
    return (src @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3] - tgt).norm(dim=-1)


# ------------------------------------------------------------------------------------------ the protocol
class PointDSCModel(VoxelEncoderModel):
    """Feature encoder + 1-NN matching + PointDSC, as a :class:`~pcr_tta.protocol.RegistrationModel`.

    Stages: ``preprocess`` voxel-downsamples (first point per voxel); ``encode`` runs ``encoder`` ((N, 3) points
    -> (N, C) features, e.g. FCGF); ``match`` is one-way nearest neighbour in feature space, capped at
    ``max_correspondences`` by feature distance (PointDSC's attention is O(K²) in memory); ``reject`` returns
    PointDSC's confidence logits ``(K,)``; ``procrustes`` runs PointDSC's seeded hypotheses + IRLS refinement
    (testing mode) and returns ``T_target_source``. :meth:`forward` runs the network once for both, as the
    official testing-mode forward does (same logits, seeds, labels and transform).

    PointDSC consumes only coordinates, so the confidence logits depend on the encoder only through *which*
    correspondences matching picks: gradients of the primary loss do not reach the encoder, auxiliary
    (test-time) losses adapt it, and PointDSC's own parameters form the ``"primary"`` group.

    Args:
        encoder: module mapping ``(N, 3)`` points (metres) to ``(N, C)`` features.
        pointdsc: the rejector/solver (default: ``PointDSC()`` with the 3DMatch settings).
        voxel_size: preprocessing voxel, metres (0.05 indoor, 0.30 outdoor).
        match_mode: ``"nn"`` (official), ``"mutual"`` or ``"bidirectional"``.
        max_correspondences: cap on correspondences (5000 by default; the official KITTI test uses 12000).
        feature_dim: encoder output channels (default: read from the encoder's ``feature_dim`` / ``out_channels``
            / ``out_dim``, see :func:`~pcr_tta.backbones.dgr.infer_feature_dim`).
    """

    def __init__(
        self,
        encoder: nn.Module,
        pointdsc: PointDSC | None = None,
        voxel_size: float = 0.05,
        match_mode: MatchMode = "nn",
        max_correspondences: int | None = 5000,
        *,
        feature_dim: int | None = None,
    ) -> None:
        super().__init__(encoder, voxel_size, feature_dim=feature_dim)
        if match_mode not in ("nn", "mutual", "bidirectional"):
            raise ValueError(f"match_mode must be 'nn', 'mutual' or 'bidirectional', got {match_mode!r}")
        if max_correspondences is not None and max_correspondences < 3:
            raise ValueError(f"max_correspondences must be >= 3 or None, got {max_correspondences}")
        self.pointdsc = pointdsc if pointdsc is not None else PointDSC()
        self.match_mode = match_mode
        self.max_correspondences = max_correspondences
        self.inlier_threshold = self.pointdsc.inlier_threshold

    # ------------------------------------------------------------------------------------------- stages
    def reject(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        """PointDSC confidence logits ``(K,)`` for correspondences ``corr`` ``(K, 2)`` (differentiable)."""
        s, t = self._keypoints(src_pts, tgt_pts, corr)
        compat = self.pointdsc.compatibility(s, t)
        return self.pointdsc.confidence(self.pointdsc.features(make_corr_pos(s, t), compat))[0]

    def procrustes(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, weights: Tensor) -> Tensor:
        """``T_target_source`` (4x4) by PointDSC's NMS-seeded hypotheses + IRLS, seeded by ``weights`` ``(K,)``.

        ``weights`` are inlier probabilities (``sigmoid(logits)``, what the protocol passes). The official NMS ranks
        seeds by ``logit · is_local_max``, which depends on the logits' sign, so they are ranked by ``weights - 0.5``
        (same sign and order as the logits): ``procrustes(..., sigmoid(reject(...)))`` equals :meth:`forward`.
        Non-differentiable (see the module docstring). Recomputes the correspondence features; :meth:`forward`
        avoids that second pass.
        """
        s, t = self._keypoints(src_pts, tgt_pts, corr)
        check_shape(weights, [corr.shape[0]], "weights")
        with torch.no_grad():
            src_dist = pairwise_distances(s, s)
            feats = self.pointdsc.features(make_corr_pos(s, t), self.pointdsc.compatibility(s, t, src_dist=src_dist))
            return self._solve(s, t, feats, weights.detach()[None].to(s.dtype) - 0.5, src_dist)[0][0]

    def forward(self, source: Tensor, target: Tensor) -> RegistrationResult:
        """Register ``source`` ``(N, 3)`` onto ``target`` ``(M, 3)`` (metres); returns ``T_target_source``.

        ``extras`` holds ``source_features`` / ``target_features`` (encoder), ``corr_features`` ``(K, C)`` (raw
        SCNonlocal features, differentiable, for :meth:`primary_loss`), ``seeds`` ``(S,)`` and ``final_labels``
        ``(K,)`` (0/1 inliers of the best hypothesis before refinement, as the official testing mode).
        """
        src, tgt = self._checked_preprocess_pair(source, target)
        f_src, f_tgt = self.encode(src), self.encode(tgt)
        corr = self.match(f_src, f_tgt)
        result = self.register_correspondences(src, tgt, corr)
        result.extras.update(source_features=f_src, target_features=f_tgt)
        return result

    def register_correspondences(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> RegistrationResult:
        """Run PointDSC once on given correspondences ``corr`` ``(K, 2)`` between ``(N, 3)`` / ``(M, 3)`` points.

        More than ``max_correspondences`` raises (pass fewer, e.g. via :meth:`match`).
        """
        s, t = self._keypoints(src_pts, tgt_pts, corr)
        with torch.no_grad():
            src_dist = pairwise_distances(s, s)  # once, for the compatibility and the seed NMS
        compat = self.pointdsc.compatibility(s, t, src_dist=src_dist)
        feats = self.pointdsc.features(make_corr_pos(s, t), compat)
        logits = self.pointdsc.confidence(feats)
        with torch.no_grad():
            T, labels, seeds = self._solve(s, t, feats.detach(), logits.detach(), src_dist)
        return RegistrationResult(
            transform=T[0],
            correspondences=corr,
            inlier_logits=logits[0],
            source_points=src_pts,
            target_points=tgt_pts,
            extras={"corr_features": feats[0], "final_labels": labels[0], "seeds": seeds[0]},
        )

    # ------------------------------------------------------------------------------------------- losses
    def head_loss(
        self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor
    ) -> Tensor:
        """PointDSC's loss: BCE on the confidence logits + SpectralMatchingLoss on ``M``.

        Labels: ``||T s - t|| < pointdsc.inlier_threshold`` under ``T_target_source``. No transformation term
        (weight 0 in the official release; the solver is non-differentiable here).
        """
        check_transform(T_target_source, "T_target_source")
        src = result.source_points if result.source_points is not None else source
        tgt = result.target_points if result.target_points is not None else target
        labels = inlier_labels(src, tgt, result.correspondences, T_target_source, self.pointdsc.inlier_threshold)
        feats = result.extras.get("corr_features")
        if feats is None:
            raise ValueError("result has no extras['corr_features']; produce it with PointDSCModel.forward")
        M = self.pointdsc.feature_similarity(feats[None])[0]
        return pointdsc_loss(result.inlier_logits, M, labels.to(result.inlier_logits.dtype))

    # ---------------------------------------------------------------------------------------- internals
    def _keypoints(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> tuple[Tensor, Tensor]:
        check_points(src_pts, "src_pts", min_points=1)
        check_points(tgt_pts, "tgt_pts", min_points=1)
        check_shape(corr, ["K", 2], "corr")
        if corr.dtype not in (torch.int64, torch.int32):
            raise TypeError(f"corr must hold integer indices, got {corr.dtype}")
        if corr.shape[0] < 3:
            raise InsufficientPointsError(f"PointDSC needs at least 3 correspondences, got {corr.shape[0]}")
        cap = self.max_correspondences
        if cap is not None and corr.shape[0] > cap:
            raise ValueError(
                f"{corr.shape[0]} correspondences exceed max_correspondences={cap} (PointDSC is O(K²) in memory); "
                "subsample them or raise the cap"
            )
        return src_pts[corr[:, 0]][None], tgt_pts[corr[:, 1]][None]

    def _solve(
        self, s: Tensor, t: Tensor, feats: Tensor, scores: Tensor, src_dist: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The testing-mode back half: ``(refined T (B,4,4), pre-refinement 0/1 labels (B,K), seeds (B,S))``;
        ``src_dist`` is ``pairwise_distances(s, s)``."""
        p = self.pointdsc
        n = s.shape[1]
        seeds = p.pick_seeds(src_dist, scores, p.nms_radius, max(1, int(n * p.ratio)))
        T = p.select_hypothesis(p.cal_seed_trans(seeds, feats, s, t), s, t)
        labels = (_residuals(T, s, t) < p.inlier_threshold).to(s.dtype)
        return p.post_refinement(T, s, t), labels, seeds
