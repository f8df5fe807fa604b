"""DHVR (Deep Hough Voting for Robust Global Registration, Lee et al., ICCV 2021) in pure PyTorch.

Pipeline (``T_target_source`` is 4x4, ``y = R x + t``, mapping source points into the target frame, metres)::

    voxel_downsample -> FCGF (N, C) -> NN matching both ways, concatenated (K, 2)
      -> triplet sampling with DHVR's edge checks (explicit torch.Generator)
      -> batched Kabsch per triplet -> (axis-angle r, t) 6-D votes
      -> sparse 6-D Hough accumulation (floor into bins; the vote count per occupied bin)
      -> refiner: per-bin logits over the occupied bins
      -> peak bin centre [-> optional Procrustes re-estimation on the correspondences that agree with it]

Two refiners:

* :class:`DHVRSparseRefiner`, the official one: DHVR's ``SimpleNetBN(1, 1, D=6)`` (a 3-level sparse U-Net, no
  residual blocks) on the pure-PyTorch 6-D sparse convolution, fed the vote counts as the feature of each occupied
  bin. The official Lightning checkpoint's ``model.``-prefixed weights load into it strictly.
* :class:`HoughRefiner`, a small, fast alternative (not DHVR's network): EdgeConv layers over each occupied bin's
  ``k`` nearest occupied bins, predicting a residual on the log vote count, so an untrained one reproduces plain
  Hough voting. No official weights load into it.

:meth:`DHVRConfig.upstream` gives upstream's test settings (200k triplets, evenly spaced subsampling of the
survivors, the bin centre as the answer, DHVR's L1 bin distance for the training target).

What is differentiable (and what each loss trains):

* ``extras["bin_logits"]`` depend on the refiner parameters -> :meth:`DHVRModel.primary_loss` (DHVR's BCE over the
  Hough bins) trains the refiner.
* Matching, triplet sampling and voting produce indices and counts, so nothing upstream of the refiner (in
  particular the encoder) receives gradient from the registration path, as in DHVR where FCGF is frozen.
* The peak is an argmax and the re-estimation uses a hard inlier set, so ``result.transform`` and the pseudo
  per-correspondence ``inlier_logits`` carry no gradient to any parameter. The pseudo logits exist as *targets* for
  self-supervised correspondence tasks (e.g. to supervise an auxiliary head on the encoder features).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check_shape, check_transform, check_voxel_range
from ..geometry import InsufficientPointsError, apply_transform, axis_angle_to_matrix, make_transform, weighted_procrustes
from ..matching import bidirectional_nearest_neighbors, _keep_best
from ..types import RegistrationResult
from ._common import VoxelEncoderModel
from .dgr import _context_norm, knn_graph
from .sparse import (
    CoordinateCache,
    SparseBatchNorm,
    SparseConvolution,
    SparseConvolutionTranspose,
    SparseTensor,
    sparse_cat,
    sparse_relu,
)

__all__ = [
    "DHVRConfig",
    "DHVRModel",
    "HoughRefiner",
    "DHVRSparseRefiner",
    "official_refiner_state_dict_shapes",
    "HoughVotes",
    "triplet_edge_mask",
    "sample_triplets",
    "triplet_transforms",
    "matrix_to_axis_angle",
    "transform_to_params",
    "hough_vote",
    "bin_centres",
]

_EDGES = ((0, 1), (1, 2), (2, 0))


# ------------------------------------------------------------------------------------------------ triplets
def _gather_rows(points: Tensor, index: Tensor) -> Tensor:
    """``points[index]`` ``(*index.shape, C)`` for ``(N, C)`` points and an integer index of any shape.

    As ``index_select`` on the flattened index: 2-D advanced indexing is 2-3x slower on CPU, and these gathers
    (500k triplets) are the largest cost of DHVR's sampling and voting.
    """
    return points.index_select(0, index.reshape(-1)).view(*index.shape, points.shape[-1])


def triplet_edge_mask(src_tri: Tensor, tgt_tri: Tensor, *, min_edge: float, max_edge_diff: float) -> Tensor:
    """DHVR's edge checks for candidate triplets.

    A triplet survives when, for each of its three edges, the source and target edge lengths differ by less than
    ``max_edge_diff`` and both are longer than ``min_edge`` (a rigid motion preserves lengths; short edges give
    ill-conditioned rotations; repeated indices give zero-length edges and are rejected too).

    Args:
        src_tri: ``(T, 3, 3)`` source points of each triplet (metres).
        tgt_tri: ``(T, 3, 3)`` matching target points.
        min_edge: metres (DHVR: ``1.5 * voxel``).
        max_edge_diff: metres (DHVR: ``3 * voxel``).

    Returns:
        ``(T,)`` bool mask.
    """
    check_shape(src_tri, ["T", 3, 3], "src_tri")
    check_shape(tgt_tri, [src_tri.shape[0], 3, 3], "tgt_tri")
    ok = torch.ones(src_tri.shape[0], dtype=torch.bool, device=src_tri.device)
    for a, b in _EDGES:
        ls = (src_tri[:, a] - src_tri[:, b]).norm(dim=1)
        lt = (tgt_tri[:, a] - tgt_tri[:, b]).norm(dim=1)
        ok &= ((ls - lt).abs() < max_edge_diff) & (ls > min_edge) & (lt > min_edge)
    return ok


@torch.no_grad()
def sample_triplets(
    src_pts: Tensor,
    tgt_pts: Tensor,
    corr: Tensor,
    num_trial: int,
    *,
    voxel_size: float,
    generator: torch.Generator | None = None,
    sample_factor: int | float = 5,
    min_edge: float = 1.5,
    max_edge_diff: float = 3.0,
    subsample: str = "random",
) -> Tensor:
    """Draw ``int(num_trial * sample_factor)`` random correspondence triplets, keep those passing the edge checks
    and subsample the survivors to at most ``num_trial`` (DHVR's sampling).

    Args:
        src_pts: ``(N, 3)`` source points, metres.
        tgt_pts: ``(M, 3)`` target points, metres.
        corr: ``(K, 2)`` int64 ``(source_index, target_index)``, ``K >= 3``.
        num_trial: maximum number of triplets returned.
        voxel_size: metres; ``min_edge`` and ``max_edge_diff`` are in voxels.
        generator: CPU ``torch.Generator`` (the only source of randomness).
        sample_factor: oversampling factor before the checks (DHVR draws ``5 * 1.2``, then drops triplets with a
            repeated index, which the edge checks reject too).
        min_edge: minimum edge length in voxels (DHVR: 1.5).
        max_edge_diff: maximum source/target edge-length difference in voxels (DHVR: 3).
        subsample: ``"random"`` (a random subset) or ``"linspace"`` (DHVR: survivors at evenly spaced positions).

    Returns:
        ``(T, 3)`` int64 row indices into ``corr``, ``T <= num_trial`` (possibly 0).
    """
    check_shape(corr, ["K", 2], "corr")
    if corr.shape[0] < 3:
        raise InsufficientPointsError(f"triplet sampling needs at least 3 correspondences, got {corr.shape[0]}")
    if num_trial < 1 or sample_factor < 1:
        raise ValueError(f"num_trial and sample_factor must be >= 1, got {num_trial}, {sample_factor}")
    if subsample not in ("random", "linspace"):
        raise ValueError(f"subsample must be 'random' or 'linspace', got {subsample!r}")
    draws = torch.randint(corr.shape[0], (int(num_trial * sample_factor), 3), generator=generator).to(corr.device)
    # triplet_edge_mask's checks, one edge at a time on the draws still alive: outdoors about 2 % of the draws pass
    # all three, so most are dropped after two of their points are gathered (half the time of gathering all
    # nine coordinates of every draw first). Same survivors, in the same order.
    src_c, tgt_c = src_pts.index_select(0, corr[:, 0]), tgt_pts.index_select(0, corr[:, 1])  # (K, 3) each
    min_len, max_diff = min_edge * voxel_size, max_edge_diff * voxel_size
    survivors = draws
    for a, b in _EDGES:
        ia, ib = survivors[:, a].contiguous(), survivors[:, b].contiguous()
        ls = (src_c.index_select(0, ia) - src_c.index_select(0, ib)).norm(dim=1)
        lt = (tgt_c.index_select(0, ia) - tgt_c.index_select(0, ib)).norm(dim=1)
        survivors = survivors[((ls - lt).abs() < max_diff) & (ls > min_len) & (lt > min_len)]
    if survivors.shape[0] > num_trial:
        if subsample == "linspace":
            pick = torch.linspace(0, survivors.shape[0] - 1, num_trial, dtype=torch.float64).round().long()
        else:
            pick = torch.randperm(survivors.shape[0], generator=generator)[:num_trial]
        survivors = survivors[pick.to(corr.device)]
    return survivors


def triplet_transforms(src_tri: Tensor, tgt_tri: Tensor) -> Tensor:
    """Batched Kabsch: ``(T, 4, 4)`` ``T_target_source`` aligning each ``(3, 3)`` source triplet to its target."""
    check_shape(src_tri, ["T", 3, 3], "src_tri")
    check_shape(tgt_tri, [src_tri.shape[0], 3, 3], "tgt_tri")
    if src_tri.shape[0] == 0:
        return torch.zeros(0, 4, 4, dtype=src_tri.dtype, device=src_tri.device)
    return weighted_procrustes(src_tri, tgt_tri).transform


# ---------------------------------------------------------------------------------------------- parameters
def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` to axis-angle vectors ``(..., 3)`` (radians, angle in ``[0, pi]``).

    Handles the small-angle and near-``pi`` cases (at exactly ``pi`` the sign of the axis is ambiguous; one of the two
    equivalent vectors is returned).
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    R64 = R.to(torch.float64)
    cos = ((R64.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    angle = torch.arccos(cos)
    v = torch.stack([R64[..., 2, 1] - R64[..., 1, 2], R64[..., 0, 2] - R64[..., 2, 0], R64[..., 1, 0] - R64[..., 0, 1]], -1)
    sin = torch.sqrt((1.0 - cos * cos).clamp_min(0.0))
    # General case: v = 2 sin(angle) axis. Small angles: angle / sin -> 1.
    factor = torch.where(sin > 1e-6, angle / (2.0 * sin.clamp_min(1e-12)), torch.full_like(angle, 0.5))
    general = v * factor.unsqueeze(-1)
    # Near pi, v vanishes; recover the axis from the symmetric part instead: (R + R^T) / 2 - cos I = (1 - cos) a a^T.
    S = (R64 + R64.transpose(-1, -2)) / 2.0 - cos[..., None, None] * torch.eye(3, dtype=R64.dtype, device=R64.device)
    diag = S.diagonal(dim1=-2, dim2=-1).clamp_min(0.0)
    col = diag.argmax(dim=-1, keepdim=True)  # (..., 1)
    a = torch.gather(S, -1, col.unsqueeze(-2).expand(*S.shape[:-1], 1)).squeeze(-1)  # column `col`
    a = a / torch.sqrt(torch.gather(diag, -1, col) * (1.0 - cos).unsqueeze(-1)).clamp_min(1e-12)
    sign = torch.where((a * v).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R64.dtype)
    near_pi = a * sign * angle.unsqueeze(-1)
    out = torch.where((cos < -0.99).unsqueeze(-1), near_pi, general)
    return out.to(R.dtype)


def transform_to_params(T: Tensor) -> Tensor:
    """``(..., 4, 4)`` transforms to DHVR's 6-D vote vectors ``(..., 6)``: axis-angle (radians) then t (metres)."""
    return torch.cat([matrix_to_axis_angle(T[..., :3, :3]), T[..., :3, 3]], dim=-1)


class HoughVotes(NamedTuple):
    """Sparse 6-D Hough accumulator: ``coords`` ``(B, 6)`` int64 bin indices of the occupied bins, ``counts``
    ``(B,)`` votes per bin (float), ``inverse`` ``(T,)`` the bin of every vote, and the bin sizes."""

    coords: Tensor
    counts: Tensor
    inverse: Tensor
    r_binsize: float
    t_binsize: float


def _bin_scale(r_binsize: float, t_binsize: float, like: Tensor) -> Tensor:
    return torch.tensor([r_binsize] * 3 + [t_binsize] * 3, dtype=like.dtype, device=like.device)


@torch.no_grad()
def hough_vote(params: Tensor, r_binsize: float = 0.02, t_binsize: float = 0.02) -> HoughVotes:
    """Accumulate 6-D votes ``(T, 6)`` (axis-angle radians | t metres) into sparse bins.

    Each vote is floored into bins of ``r_binsize`` (radians) and ``t_binsize`` (metres); bins are linearised into
    int64 keys over the occupied range (falling back to row-wise ``unique`` if the range would overflow int64),
    deduplicated with ``torch.unique`` and counted with ``index_add``.
    """
    check_shape(params, ["T", 6], "params")
    if not (r_binsize > 0 and t_binsize > 0):
        raise ValueError(f"bin sizes must be positive, got r_binsize={r_binsize}, t_binsize={t_binsize}")
    if params.shape[0] == 0:
        raise ValueError("hough_vote needs at least one vote, got 0")
    if not bool(torch.isfinite(params).all()):
        raise ValueError("params contains NaN or infinite votes")
    check_voxel_range(params[:, 3:].to(torch.float64), t_binsize, "translation votes")
    q = torch.floor(params.to(torch.float64) / _bin_scale(r_binsize, t_binsize, params).to(torch.float64)).long()
    lo = q.min(dim=0).values
    span = (q.max(dim=0).values - lo + 1).tolist()
    total = 1
    for s in span:
        total *= int(s)
    if total < (1 << 62):
        strides = [1] * 6
        for i in range(4, -1, -1):
            strides[i] = strides[i + 1] * int(span[i + 1])
        key = ((q - lo) * torch.tensor(strides, dtype=torch.long, device=q.device)).sum(dim=1)
        _, inverse = torch.unique(key, return_inverse=True)
        coords = torch.zeros(int(inverse.max()) + 1, 6, dtype=torch.long, device=q.device)
        coords[inverse] = q  # every vote of a bin writes the same coordinates
    else:
        coords, inverse = torch.unique(q, dim=0, return_inverse=True)
    counts = torch.zeros(coords.shape[0], dtype=params.dtype, device=params.device)
    counts.index_add_(0, inverse, torch.ones_like(params[:, 0]))
    return HoughVotes(coords, counts, inverse, float(r_binsize), float(t_binsize))


def bin_centres(votes: HoughVotes, index: Tensor | None = None, dtype: torch.dtype = torch.float64) -> Tensor:
    """6-D parameter vectors ``(B, 6)`` (or of ``votes.coords[index]``) at the centres of the bins."""
    coords = votes.coords if index is None else votes.coords[index]
    return (coords.to(dtype) + 0.5) * _bin_scale(votes.r_binsize, votes.t_binsize, coords.to(dtype))


# --------------------------------------------------------------------------------------------------- refiner
class _BinBlock(nn.Module):
    def __init__(self, channels: int, geo_dim: int) -> None:
        super().__init__()
        self.edge = nn.Linear(2 * channels + geo_dim, channels)
        self.bn = nn.BatchNorm1d(channels)

    def forward(self, h: Tensor, idx: Tensor, geo: Tensor) -> Tensor:
        centre = h.unsqueeze(1).expand(-1, idx.shape[1], -1)
        m = F.relu(self.edge(torch.cat([centre, h[idx] - centre, geo], dim=-1))).amax(dim=1)
        return h + F.relu(self.bn(_context_norm(m)))


class HoughRefiner(nn.Module):
    """Learned refiner of the sparse 6-D vote space on a k-NN graph of the occupied bins: per-bin logits (a fast
    alternative to :class:`DHVRSparseRefiner`, not DHVR's network; official weights do not load into it).

    ``logit = log(1 + score) + head(features)``, where ``score`` is the vote count (Gaussian-smoothed over the
    neighbouring occupied bins when ``smoothing``, DHVR's optional smoothing) and the head starts at zero.

    Args:
        channels: hidden width.
        num_layers: residual EdgeConv blocks.
        k: neighbouring occupied bins per bin.
        smoothing: smooth the baseline score with a Gaussian (sigma 1 bin) over neighbours within 1 bin
            (Chebyshev), like DHVR's kernel-3 smoothing.
        max_bins: only the ``max_bins`` most-voted bins go through the network (the rest keep the baseline), which
            bounds the k-NN cost; single-vote bins far from the peak carry little information.
    """

    def __init__(
        self, channels: int = 32, num_layers: int = 2, k: int = 16, smoothing: bool = False, max_bins: int = 20_000
    ) -> None:
        super().__init__()
        if channels < 1 or num_layers < 0 or k < 2 or max_bins < 2:
            raise ValueError(f"need channels >= 1, num_layers >= 0, k >= 2, max_bins >= 2; got {channels}, {num_layers}, {k}, {max_bins}")
        self.k, self.smoothing, self.max_bins = k, smoothing, max_bins
        geo_dim = 6 + 1 + 2  # bin offset, its length, neighbour log-count and log-count difference
        self.stem = nn.Linear(geo_dim, channels)
        self.stem_bn = nn.BatchNorm1d(channels)
        self.blocks = nn.ModuleList(_BinBlock(channels, geo_dim) for _ in range(num_layers))
        self.head = nn.Linear(channels, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, coords: Tensor, counts: Tensor) -> Tensor:
        """Per-bin logits ``(B,)`` for occupied bins ``coords`` ``(B, 6)`` int64 with vote ``counts`` ``(B,)``."""
        check_shape(coords, ["B", 6], "coords")
        check_shape(counts, [coords.shape[0]], "counts")
        dtype = counts.dtype if counts.is_floating_point() else torch.float32
        counts = counts.to(dtype)
        if coords.shape[0] == 0:
            return counts.new_zeros(0)
        x = coords.to(dtype)
        sel = None
        if coords.shape[0] > self.max_bins:
            sel = counts.topk(self.max_bins).indices
            x_net, c_net = x[sel], counts[sel]
        else:
            x_net, c_net = x, counts
        idx = knn_graph(x_net, self.k)  # (B', k)
        off = x_net[idx] - x_net.unsqueeze(1)  # (B', k, 6), in bins
        dist = torch.sqrt((off * off).sum(-1, keepdim=True) + 1e-12)
        if self.smoothing:
            near = (off.abs().amax(dim=-1) <= 1.0).to(dtype)
            score = (near * torch.exp(-0.5 * dist.squeeze(-1) ** 2) * c_net[idx]).sum(dim=1)
        else:
            score = c_net
        base = torch.log1p(score)
        logc = torch.log1p(c_net)
        geo = torch.cat([off / 3.0, dist / 3.0, logc[idx].unsqueeze(-1), (logc[idx] - logc.unsqueeze(1)).unsqueeze(-1)], -1)
        out_net = base
        if x_net.shape[0] >= 2:  # BatchNorm needs two rows; one occupied bin needs no refinement anyway
            h = F.relu(self.stem_bn(_context_norm(F.relu(self.stem(geo)).amax(dim=1))))
            for block in self.blocks:
                h = block(h, idx, geo)
            out_net = base + self.head(h).squeeze(-1)
        if sel is None:
            return out_net
        out = torch.log1p(counts)
        return out.index_put((sel,), out_net)


def official_refiner_state_dict_shapes(
    in_channels: int = 1,
    out_channels: int = 1,
    conv1_kernel_size: int = 3,
    channels: tuple[int, int, int] = (32, 64, 128),
    tr_channels: tuple[int, int, int] = (32, 32, 64),
    dimension: int = 6,
) -> dict[str, tuple[int, ...]]:
    """Names and shapes of DHVR's ``SimpleNetBN`` state dict (the Lightning checkpoint's keys without ``model.``)."""
    c1, c2, c3 = channels
    t1, t2, t3 = tr_channels
    k3 = 3**dimension
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(name: str, c: int) -> None:
        for p in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{name}.bn.{p}"] = (c,)
        shapes[f"{name}.bn.num_batches_tracked"] = ()

    k1 = conv1_kernel_size**dimension
    shapes["conv1.kernel"] = (k1, in_channels, c1) if k1 > 1 else (in_channels, c1)
    bn("norm1", c1)
    shapes["conv2.kernel"] = (k3, c1, c2)
    bn("norm2", c2)
    shapes["conv3.kernel"] = (k3, c2, c3)
    bn("norm3", c3)
    shapes["conv3_tr.kernel"] = (k3, c3, t3)
    bn("norm3_tr", t3)
    shapes["conv2_tr.kernel"] = (k3, c2 + t3, t2)
    bn("norm2_tr", t2)
    shapes["conv1_tr.kernel"] = (k3, c1 + t2, t1)
    bn("norm1_tr", t1)
    shapes["final.kernel"] = (t1, out_channels)
    shapes["final.bias"] = (1, out_channels)
    return shapes


class DHVRSparseRefiner(nn.Module):
    """DHVR's official vote refiner, ``SimpleNetBN(1, 1, D=6)``, on the pure-PyTorch 6-D sparse convolution.

    A 3-level sparse U-Net without residual blocks: conv1 (kernel ``conv1_kernel_size``) / conv2 / conv3
    (stride 2), each BN + ReLU; two transposed stride-2 convs back, each BN + ReLU and concatenated with the
    encoder tensor of the same stride (taken after BN, before its ReLU, as upstream does); ``conv1_tr`` (kernel 3)
    + BN + ReLU; ``final`` (kernel 1, bias). Parameter names, kernel layouts ``(3^6, in, out)`` and BatchNorm
    placement match upstream, so the official weights load with ``load_state_dict(strict=True)``.

    Called as ``refiner(coords (B, 6) int64 bins, counts (B,)) -> (B,)`` logits, the interface of
    :class:`HoughRefiner`: the occupied bins become a stride-1 6-D sparse tensor whose feature is the vote count
    (what upstream's ``UNWEIGHTED_SUM`` quantisation of one-valued votes produces). Kernel maps of the last bin set
    are kept, so repeated calls on the same votes (a TTA loop) skip rebuilding them.

    Args:
        bn_momentum: BatchNorm momentum (upstream leaves ``SimpleNetBase``'s default, 0.1).
        conv1_kernel_size: first kernel (3).
        channels / tr_channels: widths (official ``(32, 64, 128)`` / ``(32, 32, 64)``; smaller for tests).
        dimension: coordinate dimension (6).
    """

    def __init__(
        self,
        in_channels: int = 1,
        out_channels: int = 1,
        bn_momentum: float = 0.1,
        conv1_kernel_size: int = 3,
        *,
        channels: tuple[int, int, int] = (32, 64, 128),
        tr_channels: tuple[int, int, int] = (32, 32, 64),
        dimension: int = 6,
    ) -> None:
        super().__init__()
        c1, c2, c3 = channels
        t1, t2, t3 = tr_channels
        m, D = bn_momentum, dimension
        self.in_channels, self.out_channels, self.dimension = in_channels, out_channels, dimension
        self.conv1 = SparseConvolution(in_channels, c1, conv1_kernel_size, dimension=D)
        self.norm1 = SparseBatchNorm(c1, momentum=m)
        self.conv2 = SparseConvolution(c1, c2, 3, stride=2, dimension=D)
        self.norm2 = SparseBatchNorm(c2, momentum=m)
        self.conv3 = SparseConvolution(c2, c3, 3, stride=2, dimension=D)
        self.norm3 = SparseBatchNorm(c3, momentum=m)
        self.conv3_tr = SparseConvolutionTranspose(c3, t3, 3, stride=2, dimension=D)
        self.norm3_tr = SparseBatchNorm(t3, momentum=m)
        self.conv2_tr = SparseConvolutionTranspose(c2 + t3, t2, 3, stride=2, dimension=D)
        self.norm2_tr = SparseBatchNorm(t2, momentum=m)
        self.conv1_tr = SparseConvolution(c1 + t2, t1, 3, dimension=D)
        self.norm1_tr = SparseBatchNorm(t1, momentum=m)
        self.final = SparseConvolution(t1, out_channels, 1, bias=True, dimension=D)
        self._last: tuple[Tensor, CoordinateCache] | None = None

    def forward_sparse(self, x: SparseTensor) -> SparseTensor:
        """The network on a stride-1 sparse tensor (features ``(B, in_channels)``) -> ``(B, out_channels)``."""
        if x.stride != 1:
            raise ValueError(f"DHVRSparseRefiner expects a stride-1 input, got tensor stride {x.stride}")
        out_s1 = self.norm1(self.conv1(x))
        out_s2 = self.norm2(self.conv2(sparse_relu(out_s1)))
        out_s4 = self.norm3(self.conv3(sparse_relu(out_s2)))
        out = sparse_relu(self.norm3_tr(self.conv3_tr(sparse_relu(out_s4))))
        out = sparse_relu(self.norm2_tr(self.conv2_tr(sparse_cat(out, out_s2))))
        out = sparse_relu(self.norm1_tr(self.conv1_tr(sparse_cat(out, out_s1))))
        return self.final(out)

    def _cache(self, coords: Tensor) -> CoordinateCache:
        last = self._last
        if last is not None and last[0].shape == coords.shape and last[0].device == coords.device \
                and torch.equal(last[0], coords):
            return last[1]
        cache = CoordinateCache(coords)
        self._last = (coords.clone(), cache)
        return cache

    def forward(self, coords: Tensor, counts: Tensor) -> Tensor:
        """Per-bin logits ``(B,)`` for unique occupied bins ``coords`` ``(B, 6)`` int64 with vote ``counts``."""
        check_shape(coords, ["B", self.dimension], "coords")
        check_shape(counts, [coords.shape[0]], "counts")
        if coords.shape[0] == 0:
            raise ValueError("DHVRSparseRefiner needs at least one occupied bin")
        weight = self.conv1.kernel
        feats = counts.to(weight.dtype).unsqueeze(1).expand(-1, self.in_channels)
        out = self.forward_sparse(SparseTensor.from_cache(feats, self._cache(coords), 1))
        return out.feats[:, 0]


# ---------------------------------------------------------------------------------------------------- model
@dataclass
class DHVRConfig:
    """DHVR settings; distances in voxels of the model's ``voxel_size`` unless noted.

    Attributes:
        num_trial: triplets kept for voting (DHVR: 100k train, 200k test; lower on CPU).
        sample_factor: triplets drawn per kept triplet before the edge checks (DHVR: 5).
        min_edge: minimum triplet edge length, voxels (DHVR: 1.5).
        max_edge_diff: maximum source/target edge-length difference, voxels (DHVR: 3).
        r_binsize: rotation bin size, radians of axis-angle (DHVR: 0.02; 0.05 for 3DLoMatch).
        t_binsize: translation bin size, metres (DHVR: 0.02).
        inlier_threshold: residual (voxels) under which a correspondence agrees with the peak; used for the
            re-estimation, the pseudo logits and the model's ``inlier_threshold`` (auxiliary labels).
        refine_iterations: Procrustes re-estimation rounds after the peak (0: return the bin centre).
        pseudo_logit_sharpness: pseudo logit = ``sharpness * (1 - residual / threshold)``.
        max_target_bin_distance: bins; the BCE target is skipped when the nearest occupied bin to the ground truth
            is farther (DHVR: 3).
        target_distance: how that distance is measured: ``"euclidean"`` (between bin centres and the ground-truth
            6-D vector, in bins) or ``"index_l1"`` (DHVR: L1 between integer bin indices and ``floor(gt / bin)``).
        subsample: ``"random"`` or ``"linspace"`` (DHVR) subsampling of the triplets that pass the checks.
        concatenate_matches: match as DHVR does, the source -> target and target -> source nearest neighbours
            concatenated with duplicates kept (a mutual match appears twice, so triplet sampling draws it twice as
            often); ``False`` uses the deduplicated union (``match_mode="bidirectional"``). With
            ``max_correspondences`` each direction is capped separately.
        bin_pos_weight: ``pos_weight`` of the bin BCE (DHVR: 1, plain BCE), or ``"balanced"``: the number of
            negative bins, so the one positive weighs as much as all the others together. With plain BCE over
            tens of thousands of occupied bins and one positive, the cheapest fit is every logit low, and the
            refiner can lose the vote-count ranking it starts from (``dhvr-indoor``: validation RR 34 % before
            training, 16 % after 250 steps).
        seed: seed of the per-call generator when ``forward`` gets none (deterministic by default).
        max_correspondences: optional cap on correspondences (best feature distance first).
    """

    num_trial: int = 100_000
    sample_factor: int | float = 5
    min_edge: float = 1.5
    max_edge_diff: float = 3.0
    r_binsize: float = 0.02
    t_binsize: float = 0.02
    inlier_threshold: float = 2.0
    refine_iterations: int = 2
    pseudo_logit_sharpness: float = 4.0
    max_target_bin_distance: float = 3.0
    target_distance: str = "euclidean"
    subsample: str = "random"
    concatenate_matches: bool = False
    bin_pos_weight: float | str = 1.0
    seed: int = 0
    max_correspondences: int | None = None

    def __post_init__(self) -> None:
        if self.num_trial < 1 or self.sample_factor < 1:
            raise ValueError(f"num_trial and sample_factor must be >= 1, got {self.num_trial}, {self.sample_factor}")
        for name in ("min_edge", "max_edge_diff", "r_binsize", "t_binsize", "inlier_threshold",
                     "pseudo_logit_sharpness", "max_target_bin_distance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        w = self.bin_pos_weight
        if w != "balanced" and (isinstance(w, str) or not w > 0):
            raise ValueError(f"bin_pos_weight must be positive or 'balanced', got {w!r}")
        if self.refine_iterations < 0:
            raise ValueError(f"refine_iterations must be >= 0, got {self.refine_iterations}")
        if self.target_distance not in ("euclidean", "index_l1"):
            raise ValueError(f"target_distance must be 'euclidean' or 'index_l1', got {self.target_distance!r}")
        if self.subsample not in ("random", "linspace"):
            raise ValueError(f"subsample must be 'random' or 'linspace', got {self.subsample!r}")

    @classmethod
    def upstream(cls, **overrides: Any) -> DHVRConfig:
        """Upstream's test settings (``config/test_3dmatch.gin`` and ``DHVR``): both-way matches concatenated, 200k
        triplets from ``5 * 1.2`` times as many draws, evenly spaced subsampling, 0.02 bins, the peak bin centre as
        the answer (no re-estimation), and DHVR's L1 bin-index distance (at most 3) for the training target."""
        values: dict[str, Any] = dict(num_trial=200_000, sample_factor=6, subsample="linspace", refine_iterations=0,
                                      target_distance="index_l1", r_binsize=0.02, t_binsize=0.02,
                                      concatenate_matches=True)
        values.update(overrides)
        return cls(**values)


class DHVRModel(VoxelEncoderModel):
    """DHVR-style registration model (see the module docstring for the pipeline and what is differentiable).

    Returns ``T_target_source`` (4x4, ``y = R x + t``, source -> target, metres). ``result.inlier_logits`` are pseudo
    logits ``(K,)`` (agreement with the final transform, no gradient). ``result.extras`` holds ``votes``
    (:class:`HoughVotes`), ``bin_logits`` ``(B,)`` (differentiable w.r.t. the refiner), ``peak_index``,
    ``peak_transform`` (bin centre), ``num_triplets``, ``agree`` (bool ``(K,)``), ``solver`` (``"hough"`` or
    ``"procrustes_fallback"`` when no triplet survives) and the features.

    Args:
        encoder: module mapping ``(N, 3)`` points (metres) to ``(N, C)`` features (FCGF in DHVR).
        refiner: vote-space refiner ``(coords (B, 6), counts (B,)) -> (B,)`` (default: :class:`HoughRefiner`).
        voxel_size: metres (DHVR: 0.05).
        config: :class:`DHVRConfig`.
        feature_dim: encoder output channels (default: read from the encoder's ``feature_dim`` / ``out_channels``
            / ``out_dim``).
    """

    match_mode = "bidirectional"
    #: The pseudo logits are residuals under the Hough peak (an argmax): no gradient reaches any parameter.
    differentiable_rejection = False

    def __init__(
        self,
        encoder: nn.Module,
        refiner: nn.Module | None = None,
        voxel_size: float = 0.05,
        config: DHVRConfig | None = None,
        *,
        feature_dim: int | None = None,
    ) -> None:
        super().__init__(encoder, voxel_size, feature_dim=feature_dim)
        self.refiner = refiner if refiner is not None else HoughRefiner()
        self.config = config if config is not None else DHVRConfig()
        self.max_correspondences = self.config.max_correspondences
        self.inlier_threshold = self.config.inlier_threshold * self.voxel_size

    # ------------------------------------------------------------------------------------------- stages
    def match(self, src_feats: Tensor, tgt_feats: Tensor) -> Tensor:
        """Correspondences ``(K, 2)``: the deduplicated union of both NN directions, or with
        ``config.concatenate_matches`` DHVR's concatenation ``[src -> tgt ; tgt -> src]`` (``K = N + M``)."""
        if not self.config.concatenate_matches:
            return super().match(src_feats, tgt_feats)
        check_shape(src_feats, ["N", "C"], "src_feats")
        check_shape(tgt_feats, ["M", src_feats.shape[1]], "tgt_feats")
        if src_feats.shape[0] == 0 or tgt_feats.shape[0] == 0:
            return torch.zeros(0, 2, dtype=torch.long, device=src_feats.device)
        s2t, d_s2t, t2s, d_t2s = bidirectional_nearest_neighbors(src_feats, tgt_feats)  # both ways, one pass
        src_idx = torch.arange(src_feats.shape[0], device=src_feats.device)
        tgt_idx = torch.arange(tgt_feats.shape[0], device=tgt_feats.device)
        cap = self.max_correspondences
        forward = _keep_best(torch.stack([src_idx, s2t], 1), d_s2t, cap)
        backward = _keep_best(torch.stack([t2s, tgt_idx], 1), d_t2s, cap)
        return torch.cat([forward, backward])

    def hough(
        self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, generator: torch.Generator | None = None
    ) -> dict[str, Any]:
        """Combined reject + solve stage: vote, refine, take the peak, re-estimate.

        Returns a dict with ``transform`` (4x4, constant), ``inlier_logits`` (pseudo, ``(K,)``), ``agree``,
        ``votes``, ``bin_logits``, ``peak_index``, ``peak_transform``, ``num_triplets``, ``solver``.
        """
        c = self.config
        if generator is None:
            generator = torch.Generator().manual_seed(c.seed)
        tri = sample_triplets(
            src_pts, tgt_pts, corr, c.num_trial, voxel_size=self.voxel_size, generator=generator,
            sample_factor=c.sample_factor, min_edge=c.min_edge, max_edge_diff=c.max_edge_diff, subsample=c.subsample,
        )
        s_all, t_all = src_pts[corr[:, 0]].detach(), tgt_pts[corr[:, 1]].detach()
        out: dict[str, Any] = {"num_triplets": int(tri.shape[0])}
        if tri.shape[0] == 0:
            T = weighted_procrustes(s_all, t_all).transform
            out.update(solver="procrustes_fallback", votes=None, bin_logits=None, peak_index=None, peak_transform=None)
        else:
            with torch.no_grad():
                Ts = triplet_transforms(_gather_rows(s_all, tri), _gather_rows(t_all, tri))
                votes = hough_vote(transform_to_params(Ts), c.r_binsize, c.t_binsize)
            bin_logits = self.refiner(votes.coords, votes.counts.to(src_pts.dtype))
            peak = int(bin_logits.detach().argmax())
            centre = bin_centres(votes, torch.tensor([peak], device=votes.coords.device))[0]
            T_peak = make_transform(axis_angle_to_matrix(centre[:3]), centre[3:]).to(src_pts.dtype)
            T = T_peak
            with torch.no_grad():
                for _ in range(c.refine_iterations):
                    agree = (apply_transform(T, s_all) - t_all).norm(dim=1) < self.inlier_threshold
                    if int(agree.sum()) < 3:
                        break
                    T = weighted_procrustes(s_all[agree], t_all[agree]).transform
            out.update(solver="hough", votes=votes, bin_logits=bin_logits, peak_index=peak, peak_transform=T_peak)
        T = T.detach()
        residual = (apply_transform(T, s_all) - t_all).norm(dim=1)
        out["transform"] = T
        out["agree"] = residual < self.inlier_threshold
        out["inlier_logits"] = c.pseudo_logit_sharpness * (1.0 - residual / self.inlier_threshold)
        return out

    def reject(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        """Pseudo inlier logits ``(K,)``: ``sharpness * (1 - residual / threshold)`` under the Hough estimate."""
        return self.hough(src_pts, tgt_pts, corr)["inlier_logits"]

    # ------------------------------------------------------------------------------------------ forward
    def forward(self, source: Tensor, target: Tensor, generator: torch.Generator | None = None) -> RegistrationResult:
        """Register ``source`` ``(N, 3)`` onto ``target`` ``(M, 3)`` (metres); returns ``T_target_source``.

        ``generator`` drives triplet sampling; without one a fresh generator seeded with ``config.seed`` is used,
        so repeated calls on the same input give the same result.
        """
        src, tgt = self._voxelised_pair(source, target)
        f_src, f_tgt, corr = self._encode_and_match(src, tgt)
        h = self.hough(src, tgt, corr, generator)
        extras = {k: v for k, v in h.items() if k not in ("transform", "inlier_logits")}
        extras.update(source_features=f_src, target_features=f_tgt)
        return RegistrationResult(
            transform=h["transform"], correspondences=corr, inlier_logits=h["inlier_logits"],
            source_points=src, target_points=tgt, extras=extras,
        )

    # ------------------------------------------------------------------------------------------- losses
    def hough_target(self, result: RegistrationResult, T_target_source: Tensor) -> tuple[int | None, float]:
        """The occupied bin nearest the ground truth: ``(bin index or None if beyond max_target_bin_distance,
        distance in bins)``. With ``target_distance="euclidean"`` distances are Euclidean in bin units between the
        ground-truth 6-D vector and bin centres; with ``"index_l1"`` (DHVR) they are the L1 distance between bin
        indices and ``floor(gt / bin size)``."""
        check_transform(T_target_source, "T_target_source")
        votes = result.extras.get("votes")
        if votes is None:
            return None, float("inf")
        gt = transform_to_params(T_target_source.to(torch.float64))
        scale = _bin_scale(votes.r_binsize, votes.t_binsize, gt)
        if self.config.target_distance == "index_l1":
            d = (votes.coords.to(torch.float64) - torch.floor(gt / scale)).abs().sum(dim=1)
        else:
            d = ((votes.coords.to(torch.float64) + 0.5) - gt / scale).norm(dim=1)
        j = int(d.argmin())
        dist = float(d[j])
        return (j if dist <= self.config.max_target_bin_distance else None), dist

    def head_loss(
        self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor
    ) -> Tensor:
        """DHVR's loss: BCE with logits over the occupied Hough bins, one-hot target at the occupied bin nearest the
        ground truth (``config.bin_pos_weight`` weights the positive; DHVR uses 1; ``"balanced"``: the number of
        negative bins).

        Returns a zero that is still attached to the refiner when the target is skipped (nearest bin more than
        ``max_target_bin_distance`` bins away, or no votes), so ``loss.backward()`` always works. Only the refiner
        receives gradient. Use :meth:`hough_target` to see whether a pair was skipped.
        """
        target_bin, _ = self.hough_target(result, T_target_source)
        logits = result.extras.get("bin_logits")
        if logits is None or target_bin is None:
            anchor = sum((p.sum() for p in self.refiner.parameters()), torch.zeros((), dtype=source.dtype))
            base = logits.sum() if logits is not None else anchor
            return 0.0 * base
        labels = torch.zeros_like(logits)
        labels[target_bin] = 1.0
        weight = self.config.bin_pos_weight
        if weight == "balanced":
            weight = max(logits.numel() - 1, 1)  # a lone occupied bin has no negatives to balance
        pos_weight = torch.tensor(float(weight), dtype=logits.dtype, device=logits.device)
        return F.binary_cross_entropy_with_logits(logits, labels, pos_weight=pos_weight)
