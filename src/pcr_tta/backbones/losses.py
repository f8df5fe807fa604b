"""FCGF's hardest-contrastive metric-learning loss and its ground-truth positive pairs (pure torch).

Follows ``HardestContrastiveLossTrainer`` of chrischoy/FCGF: positives are pulled inside ``pos_margin`` (squared
distance), and for every sampled positive the hardest negative among a random subset of the other cloud is pushed
beyond ``neg_margin``, in both directions. A "hardest negative" that is itself a ground-truth positive pair (a
false negative: the two points lie within the positive radius) is dropped rather than pushed away.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .._checks import check_points, check_same_device_dtype, check_shape, check_transform, check_voxel_range
from ..geometry import apply_transform
from .sparse import kernel_offsets

__all__ = ["ContrastiveTerms", "hardest_contrastive_loss", "hardest_contrastive_terms", "positive_pairs"]


class ContrastiveTerms(NamedTuple):
    """Parts of the hardest-contrastive loss.

    Attributes:
        loss: scalar, ``positive + negative``.
        positive: scalar mean of ``relu(||f0_i - f1_j||^2 - pos_margin)`` over sampled positives.
        negative: scalar, average of the two directions' mean ``relu(neg_margin - d_hardest)^2``.
        num_negatives: how many hardest negatives were kept (both directions) after dropping false negatives.
    """

    loss: Tensor
    positive: Tensor
    negative: Tensor
    num_negatives: int


def _pairwise_distance(a: Tensor, b: Tensor) -> Tensor:
    # Expanded form + eps under the sqrt: differentiable to any order even at zero distance (torch.cdist's
    # backward is not twice differentiable, which MAML needs).
    sq = (a * a).sum(1, keepdim=True) + (b * b).sum(1).unsqueeze(0) - 2.0 * a @ b.T
    return torch.sqrt(sq.clamp(min=0.0) + 1e-7)


def _sample(n: int, k: int, generator: torch.Generator | None, device: torch.device) -> Tensor:
    if n <= k:
        return torch.arange(n, device=device)
    gen_device = generator.device if generator is not None else torch.device("cpu")
    return torch.randperm(n, generator=generator, device=gen_device)[:k].to(device)


def hardest_contrastive_terms(
    f0: Tensor,
    f1: Tensor,
    positive_pairs: Tensor,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    num_pos: int = 1024,
    num_hn_samples: int = 256,
    generator: torch.Generator | None = None,
) -> ContrastiveTerms:
    """FCGF hardest-contrastive loss with its parts; see :func:`hardest_contrastive_loss` for the arguments."""
    check_shape(f0, ["N0", "C"], "f0")
    check_shape(f1, ["N1", f0.shape[1]], "f1")
    check_same_device_dtype(f0, f1, "f0", "f1")
    check_shape(positive_pairs, ["P", 2], "positive_pairs")
    if positive_pairs.dtype != torch.int64:
        raise TypeError(f"positive_pairs must be int64 (index pairs), got {positive_pairs.dtype}")
    if positive_pairs.shape[0] == 0:
        raise ValueError("positive_pairs is empty: no ground-truth correspondences within the positive radius")
    n0, n1 = f0.shape[0], f1.shape[0]
    pairs = positive_pairs.to(f0.device)
    if int(pairs.min()) < 0 or int(pairs[:, 0].max()) >= n0 or int(pairs[:, 1].max()) >= n1:
        raise ValueError(f"positive_pairs has indices outside f0 ({n0} rows) / f1 ({n1} rows)")
    if num_pos < 1 or num_hn_samples < 1:
        raise ValueError(f"num_pos and num_hn_samples must be positive, got {num_pos}, {num_hn_samples}")

    sampled = pairs[_sample(pairs.shape[0], num_pos, generator, f0.device)]
    sel0 = _sample(n0, num_hn_samples, generator, f0.device)
    sel1 = _sample(n1, num_hn_samples, generator, f0.device)
    i0, i1 = sampled[:, 0], sampled[:, 1]
    pos0, pos1 = f0[i0], f1[i1]

    d01_min, d01_arg = _pairwise_distance(pos0, f1[sel1]).min(dim=1)
    d10_min, d10_arg = _pairwise_distance(pos1, f0[sel0]).min(dim=1)

    # Exact pair keys (i * N1 + j) of every ground-truth positive, not just the sampled ones.
    pos_keys = torch.unique(pairs[:, 0] * n1 + pairs[:, 1])
    keep0 = ~torch.isin(i0 * n1 + sel1[d01_arg], pos_keys)
    keep1 = ~torch.isin(sel0[d10_arg] * n1 + i1, pos_keys)

    positive = F.relu((pos0 - pos1).pow(2).sum(dim=1) - pos_margin).mean()
    neg0 = F.relu(neg_margin - d01_min[keep0]).pow(2)
    neg1 = F.relu(neg_margin - d10_min[keep1]).pow(2)
    # An empty direction contributes zero instead of the NaN that mean() of nothing would give.
    negative = 0.5 * (neg0.sum() / max(neg0.numel(), 1) + neg1.sum() / max(neg1.numel(), 1))
    return ContrastiveTerms(positive + negative, positive, negative, int(keep0.sum() + keep1.sum()))


def hardest_contrastive_loss(
    f0: Tensor,
    f1: Tensor,
    positive_pairs: Tensor,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    num_pos: int = 1024,
    num_hn_samples: int = 256,
    generator: torch.Generator | None = None,
) -> Tensor:
    """FCGF's hardest-contrastive loss (scalar), differentiable to second order in the features.

    Args:
        f0: ``(N0, C)`` features of cloud 0 (FCGF's are unit-norm, which the default margins assume).
        f1: ``(N1, C)`` features of cloud 1.
        positive_pairs: ``(P, 2)`` int64 ``(index in 0, index in 1)`` ground-truth matches, e.g. from
            :func:`positive_pairs`. All of them (not only the sampled ones) define the false negatives.
        pos_margin: positives are penalised by ``relu(||f0_i - f1_j||^2 - pos_margin)`` (squared distance).
        neg_margin: hardest negatives by ``relu(neg_margin - ||f0_i - f1_k||)^2`` (plain distance).
        num_pos: positives sampled (without replacement) when there are more.
        num_hn_samples: size of the random subset of each cloud searched for hardest negatives.
        generator: randomness for the sampling (the global generator when ``None``).

    Returns:
        Scalar tensor ``positive + negative`` (see :class:`ContrastiveTerms`).

    Raises:
        ValueError / TypeError: mismatched shapes, dtypes or devices, empty or out-of-range pairs.
    """
    return hardest_contrastive_terms(
        f0, f1, positive_pairs, pos_margin, neg_margin, num_pos, num_hn_samples, generator
    ).loss


@torch.no_grad()
def positive_pairs(
    source: Tensor, target: Tensor, T_target_source: Tensor, radius: float, *, chunk: int = 8192
) -> Tensor:
    """All ground-truth matches ``(i, j)`` with ``||T source_i - target_j|| < radius``.

    FCGF uses ``radius = 1.5 * voxel_size``. Pure torch: target points are hashed into cells of edge ``radius``
    and each transformed source point checks the 27 cells around its own.

    Args:
        source: ``(N, 3)`` float points, metres, source frame.
        target: ``(M, 3)`` float points, metres, target frame.
        T_target_source: ``(4, 4)`` transform ``y = R x + t`` mapping source points into the target frame.
        radius: metres, > 0.
        chunk: source points processed at once (bounds memory).

    Returns:
        ``(P, 2)`` int64 ``(source_index, target_index)`` sorted by source then target index (may be empty).
    """
    check_points(source, "source", min_points=1)
    check_points(target, "target", min_points=1)
    check_transform(T_target_source, "T_target_source")
    if not (isinstance(radius, (int, float)) and radius > 0 and math.isfinite(radius)):
        raise ValueError(f"radius must be a positive finite number (metres), got {radius!r}")
    dtype = torch.promote_types(source.dtype, target.dtype)
    src = apply_transform(T_target_source.to(device=source.device, dtype=dtype), source.to(dtype))
    tgt = target.to(device=source.device, dtype=dtype)

    # Both clouds are hashed into radius-sized cells; indices beyond the dtype's exact range would merge cells.
    check_voxel_range(tgt, radius, "target")
    check_voxel_range(src, radius, "transformed source")
    cells = torch.floor(tgt / radius).to(torch.int64)
    lo = cells.min(dim=0).values
    hi = cells.max(dim=0).values
    dims = (hi - lo + 1).tolist()
    if math.prod(dims) >= 2**62:
        raise ValueError(f"the target spans {dims} cells of {radius} m, too many to hash; is radius in metres?")

    def key(c: Tensor) -> Tensor:
        c = c - lo
        return c[..., 0] + dims[0] * (c[..., 1] + dims[1] * c[..., 2])

    sorted_keys, order = torch.sort(key(cells))
    offsets = kernel_offsets(3, source.device)
    r2 = radius * radius
    out = []
    for start in range(0, src.shape[0], chunk):
        q = src[start : start + chunk]
        qc = torch.floor(q / radius).to(torch.int64).unsqueeze(1) + offsets  # (Q, 27, 3)
        inside = ((qc >= lo) & (qc <= hi)).all(dim=2)
        k = key(torch.maximum(torch.minimum(qc, hi), lo))
        first = torch.searchsorted(sorted_keys, k.reshape(-1))
        last = torch.searchsorted(sorted_keys, k.reshape(-1), right=True)
        counts = torch.where(inside.reshape(-1), last - first, torch.zeros_like(first))
        total = int(counts.sum())
        if total == 0:
            continue
        query_row = torch.arange(q.shape[0], device=q.device).repeat_interleave(offsets.shape[0])
        rows = query_row.repeat_interleave(counts)
        group_start = torch.cumsum(counts, 0) - counts
        within = torch.arange(total, device=q.device) - group_start.repeat_interleave(counts)
        cols = order[first.repeat_interleave(counts) + within]
        close = (q[rows] - tgt[cols]).pow(2).sum(dim=1) < r2
        out.append(torch.stack([rows[close] + start, cols[close]], dim=1))
    if not out:
        return torch.zeros(0, 2, dtype=torch.int64, device=source.device)
    pairs = torch.cat(out)
    n_tgt = tgt.shape[0]
    return pairs[torch.argsort(pairs[:, 0] * n_tgt + pairs[:, 1])]
