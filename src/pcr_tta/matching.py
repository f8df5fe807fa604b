"""Correspondence search in feature space (pure torch, chunked, no faiss)."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from ._checks import check_shape
from .geometry import pairwise_distances

__all__ = ["nearest_neighbors", "mutual_nearest_neighbors", "bidirectional_nearest_neighbors", "match_features",
           "MatchMode"]

MatchMode = Literal["mutual", "nn", "bidirectional"]


@torch.no_grad()
def nearest_neighbors(
    query: Tensor, reference: Tensor, *, chunk: int = 4096, exact: bool = True
) -> tuple[Tensor, Tensor]:
    """For each row of ``query`` ``(N, C)`` the index and Euclidean distance of its nearest row in ``reference``.

    Runs in chunks of at most ``chunk`` query rows so memory stays ``O(chunk * M)``. ``exact=True`` (use for
    coordinates) avoids the matrix-product distance form that loses precision far from the origin; descriptors,
    which are unit-norm, can use the faster ``exact=False``: the neighbour maximises ``q·r − |r|²/2`` (one
    ``addmm`` per chunk, no square roots over the ``(chunk, M)`` block), and only the chosen pairs' distances are
    computed, exactly.

    Returns:
        ``(index (N,) int64, distance (N,))``.
    """
    if query.shape[0] == 0:
        return query.new_zeros(0, dtype=torch.long), query.new_zeros(0)
    if exact:
        idx, dist = [], []
        for start in range(0, query.shape[0], chunk):
            v, i = pairwise_distances(query[start : start + chunk], reference).min(dim=1)  # over (chunk, M)
            idx.append(i)
            dist.append(v)
        return torch.cat(idx), torch.cat(dist)
    # The scores block is written once and reduced once: memory-bound for descriptor widths (C ~ 32), so rows
    # are capped to keep it near cache size (~4 MB); 2.6x faster than cdist + min for 11k x 11k, C = 32, 2 threads
    # (benchmarks/bench_matching.py).
    rows = max(32, min(chunk, (1 << 20) // max(reference.shape[0], 1)))
    neg_half_r2, reference_t = _padded_to_groups(-0.5 * (reference * reference).sum(1), reference)  # (1, M'), (C, M')
    idx = torch.cat([_row_argmax(torch.addmm(neg_half_r2, query[start : start + rows], reference_t))
                     for start in range(0, query.shape[0], rows)])
    return idx, (query - reference[idx]).norm(dim=1)


#: Columns per group in :func:`_row_argmax`.
_GROUP = 128


def _padded_to_groups(col_offset: Tensor, reference: Tensor) -> tuple[Tensor, Tensor]:
    """The operands of the score block ``addmm(offset, query, reference_t)`` with the columns padded to whole
    groups of :data:`_GROUP` when :func:`_row_argmax` will group them (``M >= 2 * _GROUP``).

    Args:
        col_offset: ``(M,)`` per-column term of the score (e.g. ``-|r|²/2``).
        reference: ``(M, C)`` rows whose products with the query make the scores.

    Returns:
        ``((1, M'), (C, M'))``, contiguous; padding columns score ``-inf`` (a zero row plus ``-inf``), so they
        never win a row.
    """
    m = reference.shape[0]
    pad = -m % _GROUP if m >= 2 * _GROUP else 0
    offset = torch.nn.functional.pad(col_offset.unsqueeze(0), (0, pad), value=float("-inf"))
    return offset, torch.nn.functional.pad(reference.T, (0, pad)).contiguous()


def _row_argmax(score: Tensor) -> Tensor:
    """``score.argmax(dim=1)`` of a ``(R, M)`` block, in two stages when ``M`` is whole groups of :data:`_GROUP`.

    torch's index reduction along a row is not vectorised on CPU and cost more than the matrix product that made
    the block; a value reduction (``amax``) is. So: the maximum of each group of :data:`_GROUP` columns (``amax``),
    the first group holding the row's maximum (``argmax`` over ``M / _GROUP`` values), then ``argmax`` within that
    group alone. The first maximal column wins, as with ``argmax``, and the neighbours are the same (measured in
    benchmarks/bench_matching.py, with the one-``argmax`` form as its reference). Blocks narrower than two groups
    or not padded to whole groups (:func:`_padded_to_groups`) take one ``argmax``.
    """
    r, m = score.shape
    if m < 2 * _GROUP or m % _GROUP:
        return score.argmax(dim=1)
    grouped = score.view(r, -1, _GROUP)  # (R, M / G, G)
    group = grouped.amax(dim=2).argmax(dim=1)  # (R,)
    within = grouped[torch.arange(r, device=score.device), group].argmax(dim=1)  # (R,) over (R, G)
    return group * _GROUP + within


@torch.no_grad()
def mutual_nearest_neighbors(a: Tensor, b: Tensor, *, chunk: int = 2048) -> tuple[Tensor, Tensor, Tensor]:
    """Pairs ``(i, j)`` of rows of ``a`` ``(N, C)`` and ``b`` ``(M, C)`` that are each other's nearest neighbour.

    One pass over the ``(N, M)`` scores instead of two nearest-neighbour searches: with
    ``d²(i, j) = |a_i|² + |b_j|² − 2 a_i·b_j``, per chunk of ``a`` rows one matrix product gives ``a_i·b_j``; the row
    maxima (with indices) of ``a_i·b_j − |b_j|²/2`` are the ``a → b`` neighbours, and only the column maxima *values*
    of ``a_i·b_j − |a_i|²/2`` are needed to tell whether ``i`` is also ``j``'s nearest (a value reduction is several
    times cheaper than an index reduction across rows). Ties keep the smallest ``i`` for each ``j``, as an
    index-based search would. Precision is that of the matrix-product form: right for descriptors (unit norm, near
    the origin), not for coordinates far from the origin (use :func:`nearest_neighbors` there).

    Returns:
        ``(src_index (K,), tgt_index (K,), distance (K,))``, sorted by ``src_index``.
    """
    m = b.shape[0]
    a2, b2 = (a * a).sum(1), (b * b).sum(1)
    padded_neg_half_b2, b_t = _padded_to_groups(-0.5 * b2, b)  # (1, M'), (C, M')
    neg_half_b2 = padded_neg_half_b2[:, :m]  # (1, M): the padding columns are cut off before the column pass
    rows, cols, own, vals = [], [], [], []
    col_best = a.new_full((m,), float("-inf"))
    for start in range(0, a.shape[0], chunk):
        padded = torch.addmm(padded_neg_half_b2, a[start : start + chunk], b_t)  # (c, M'): a·b − |b|²/2
        j = _row_argmax(padded)
        v = padded.gather(1, j.unsqueeze(1)).squeeze(1)
        score = padded[:, :m]
        score.sub_(neg_half_b2).sub_(0.5 * a2[start : start + chunk].unsqueeze(1))  # a·b − |a|²/2
        col_best = torch.maximum(col_best, score.amax(dim=0))
        rows.append(torch.arange(start, start + score.shape[0], device=a.device))
        cols.append(j)
        own.append(score.gather(1, j.unsqueeze(1)).squeeze(1))  # the column score of each row's own match
        vals.append(v)
    i, j, own_score, v = torch.cat(rows), torch.cat(cols), torch.cat(own), torch.cat(vals)
    keep = own_score >= col_best[j]  # the very same float, so equality is exact for the column's best row
    i, j, v = i[keep], j[keep], v[keep]
    if i.numel():
        first = torch.full((m,), a.shape[0], dtype=torch.long, device=a.device).scatter_reduce(0, j, i, reduce="amin")
        unique = first[j] == i
        i, j, v = i[unique], j[unique], v[unique]
    dist = (a2[i] - 2.0 * v).clamp_min(0.0).sqrt()
    return i, j, dist


@torch.no_grad()
def bidirectional_nearest_neighbors(
    a: Tensor, b: Tensor, *, chunk: int = 4096
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Both nearest-neighbour directions between descriptors ``a`` ``(N, C)`` and ``b`` ``(M, C)`` from one pass.

    The neighbours of ``nearest_neighbors(a, b, exact=False)`` and ``nearest_neighbors(b, a, exact=False)`` (up to
    the rounding of near ties) at about the cost of one search: the matrix product is most of a search's cost, so
    it is computed once. Each block of ``a`` rows is ``−d²/2 = a·b − |a|²/2 − |b|²/2``, one product of
    ``[a, −|a|²/2, 1]`` with ``[b, 1, −|b|²/2]``; its row maxima (with indices, :func:`_row_argmax`) give
    ``a → b``; only its column maxima *values* are kept per block, since an index reduction across rows costs
    more than the product. The block holding each column's maximum then gives the ``b → a`` index, from a small
    product of that block's rows with the columns it won. Ties keep the smallest index, as
    :func:`nearest_neighbors` does. Precision is the matrix-product form's: for descriptors (unit norm), not for
    coordinates far from the origin.

    Returns:
        ``(a_to_b (N,) int64, a_to_b_distance (N,), b_to_a (M,) int64, b_to_a_distance (M,))``; distances are
        Euclidean, computed exactly for the chosen pairs (``inf`` when the other side is empty).
    """
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        return (a.new_zeros(n, dtype=torch.long), a.new_full((n,), float("inf")),
                b.new_zeros(m, dtype=torch.long), b.new_full((m,), float("inf")))
    rows = max(32, min(chunk, (1 << 20) // m))  # as nearest_neighbors: the block stays near cache size
    a_aug = torch.cat([a, -0.5 * (a * a).sum(1, keepdim=True), a.new_ones(n, 1)], dim=1)  # (N, C + 2)
    b_aug = torch.cat([b, b.new_ones(m, 1), -0.5 * (b * b).sum(1, keepdim=True)], dim=1)  # (M, C + 2)
    # Padding columns (whole groups for _row_argmax) get -inf through the offset; real columns get + 0, exactly.
    offset, b_aug_t = _padded_to_groups(b.new_zeros(m), b_aug)  # (1, M'), (C + 2, M')
    # One buffer for every block: a fresh ~4 MB block per step costs page faults that took as long as the product.
    # (pcr_tta.tune_malloc avoids such faults for every allocation, but library calls do not assume it was called.)
    buffer = a.new_empty(min(rows, n), b_aug_t.shape[1])
    starts = range(0, n, rows)
    col_max = a.new_empty(len(starts), m)  # (blocks, M): each block's column maxima
    a_to_b = []
    for k, start in enumerate(starts):
        query = a_aug[start : start + rows]
        block = torch.addmm(offset, query, b_aug_t, out=buffer[: query.shape[0]])  # (r, M'): −d²/2
        a_to_b.append(_row_argmax(block))
        torch.amax(block[:, :m], dim=0, out=col_max[k])
    i = torch.cat(a_to_b)
    col_block = col_max.argmax(dim=0)  # (M,): the first block holding the column's maximum
    b_to_a = torch.empty(m, dtype=torch.long, device=a.device)
    for k in col_block.unique().tolist():
        cols = (col_block == k).nonzero().squeeze(1)
        start = starts[k]
        b_to_a[cols] = start + (a_aug[start : start + rows] @ b_aug[cols].T).argmax(dim=0)  # over (r, |cols|)
    return i, (a - b[i]).norm(dim=1), b_to_a, (b - a[b_to_a]).norm(dim=1)


@torch.no_grad()
def match_features(
    src_feats: Tensor,
    tgt_feats: Tensor,
    *,
    mode: MatchMode = "mutual",
    ratio: float | None = None,
    max_correspondences: int | None = None,
    chunk: int = 4096,
) -> Tensor:
    """Match source to target points by nearest neighbour in feature space.

    Args:
        src_feats: ``(N, C)`` source features.
        tgt_feats: ``(M, C)`` target features.
        mode: ``"mutual"`` keeps pairs that are each other's nearest neighbour; ``"nn"`` one-way source → target
            (DGR, PointDSC); ``"bidirectional"`` the union of both directions (DHVR).
        ratio: optional Lowe ratio test (keep if ``d1 / d2 < ratio``, one-way source → target distances).
        max_correspondences: keep at most this many, the best (smallest feature distance) first.

    Returns:
        ``(K, 2)`` int64 ``(source_index, target_index)``. Matching is not differentiable (indices only).
    """
    check_shape(src_feats, ["N", "C"], "src_feats")
    check_shape(tgt_feats, ["M", src_feats.shape[1]], "tgt_feats")
    device = src_feats.device
    if src_feats.shape[0] == 0 or tgt_feats.shape[0] == 0:
        return torch.zeros(0, 2, dtype=torch.long, device=device)
    if mode not in ("mutual", "nn", "bidirectional"):
        raise ValueError(f"mode must be 'mutual', 'nn' or 'bidirectional', got {mode!r}")
    src_idx = torch.arange(src_feats.shape[0], device=device)
    if mode == "nn":
        s2t, d_s2t = nearest_neighbors(src_feats, tgt_feats, chunk=chunk, exact=False)
        corr, dist = torch.stack([src_idx, s2t], dim=1), d_s2t
    elif mode == "mutual":
        i, j, dist = mutual_nearest_neighbors(src_feats, tgt_feats, chunk=min(chunk, 2048))
        corr = torch.stack([i, j], dim=1)
    else:
        s2t, d_s2t, t2s, d_t2s = bidirectional_nearest_neighbors(src_feats, tgt_feats, chunk=chunk)
        m = tgt_feats.shape[0]
        tgt_idx = torch.arange(m, device=device)
        # One int64 key per pair, i * M + j: a 1-D unique sorts as the lexicographic unique(dim=0) did, several
        # times faster.
        key = torch.cat([src_idx * m + s2t, t2s * m + tgt_idx])
        dist = torch.cat([d_s2t, d_t2s])
        key, inverse = torch.unique(key, return_inverse=True)
        corr = torch.stack([key // m, key % m], dim=1)
        dist = torch.full((key.shape[0],), float("inf"), device=device, dtype=dist.dtype).scatter_reduce(
            0, inverse, dist, reduce="amin"
        )
    if ratio is not None:
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        if tgt_feats.shape[0] >= 2:
            d2 = []
            for start in range(0, src_feats.shape[0], chunk):
                d = torch.cdist(src_feats[start : start + chunk], tgt_feats)
                d2.append(d.topk(2, dim=1, largest=False).values)
            top2 = torch.cat(d2)  # (N, 2)
            keep = top2[corr[:, 0], 0] < ratio * top2[corr[:, 0], 1]
            corr, dist = corr[keep], dist[keep]
    return _keep_best(corr, dist, max_correspondences)


def _keep_best(corr: Tensor, dist: Tensor, max_correspondences: int | None) -> Tensor:
    """At most ``max_correspondences`` rows of ``corr`` ``(K, 2)``, smallest feature distance ``dist`` ``(K,)``
    first; all of them, in their order, when there are no more than that (or no cap)."""
    if max_correspondences is not None and corr.shape[0] > max_correspondences:
        corr = corr[dist.argsort()[:max_correspondences]]
    return corr
