"""DGR (Deep Global Registration, Choy et al., CVPR 2020) in pure PyTorch, faithful to the official pipeline.

Pipeline (``T_target_source`` is 4x4, ``y = R x + t``, mapping source points into the target frame, metres)::

    voxel_downsample -> FCGF (N, C) -> one-way NN matching (K, 2) -> inlier network logits (K,)
      -> sigmoid, weights < 0.05 set to 0 -> weight-sum guard sum(w) >= max(200, 0.05 K)
           passed: weighted Procrustes (differentiable through the weights)
                   [+ GlobalRegistration: Adam over a 6-D rotation + t on a weighted smooth-L1, eval only]
           failed: safeguard = Open3D RANSAC on the correspondences (not differentiable)
      -> [point-to-point ICP at 2 voxels, eval only]

Two inlier networks:

* :class:`DGRSparseInlierNet`, the official one: FCGF's ``ResUNetBN2C`` with ``D = 6`` on the pure-PyTorch sparse
  convolution, fed DGR's own input -- the integer 6-D coordinates ``[floor(src / v) | floor(tgt / v)]`` of every
  correspondence with a constant-one feature (``inlier_feature_type='ones'``; ``'coords'`` gives
  ``cos(xyz)`` features). Official ``state_dict_inlier`` weights load into it strictly (see
  :meth:`DGRSparseInlierNet.load_official_state_dict`).
* :class:`KNNGraphInlierNet`, a small, fast alternative (not DGR's network): EdgeConv layers over each
  correspondence's ``k`` nearest correspondences in 6-D, with PointCN context normalisation. It trains quickly
  from scratch and costs a fraction of the 6-D ConvNet, but no official weights load into it.
  ``DGRInlierNet`` is a deprecated alias of it.

:meth:`DGRConfig.upstream` gives the settings of upstream's ``DeepGlobalRegistration.register`` (GlobalRegistration
and ICP on, upstream's RANSAC budget).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check_points, check_shape, check_transform
from .._open3d import fpfh, open3d, point_cloud, single_threaded
from ..geometry import InsufficientPointsError, pairwise_distances, rotation_error_rad, weighted_procrustes
from ..protocol import inlier_labels
from ..types import RegistrationResult
from ._common import VoxelEncoderModel, infer_feature_dim
from .fcgf import ResUNetBN2C, from_official_state_dict, official_state_dict_shapes
from .sparse import CoordinateCache, SparseTensor, unique_coordinates

__all__ = [
    "DGRConfig",
    "DGRSparseInlierNet",
    "KNNGraphInlierNet",
    "DGRInlierNet",
    "DGRModel",
    "FPFHEncoder",
    "correspondence_coordinates",
    "voxel_correspondence_coordinates",
    "official_inlier_state_dict_shapes",
    "global_registration",
    "rotation_from_6d",
    "knn_graph",
    "ransac_on_correspondences",
    "icp_point_to_point",
    "infer_feature_dim",
    "rotation_error_rad",
]


# ------------------------------------------------------------------------------------------------- helpers
@torch.no_grad()
def knn_graph(x: Tensor, k: int, *, chunk: int = 2048) -> Tensor:
    """Indices ``(K, k')`` of the ``k' = min(k, K)`` nearest rows of ``x`` ``(K, D)`` (each row includes itself).

    Runs in chunks of ``chunk`` query rows (memory ``O(chunk * K)``); not differentiable (indices only). Rows on
    an integer lattice (Hough bins, voxel coordinates) take the matrix-product form of the squared distances,
    which is exact there (see :func:`_lattice_exact`): the same neighbours, in the same order, 2-3x faster.
    """
    check_shape(x, ["K", "D"], "x")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    kk = min(k, x.shape[0])
    # Bound the distance block to ~4M entries so large K (e.g. 100k Hough bins) does not allocate gigabytes.
    chunk = max(1, min(chunk, (1 << 22) // max(x.shape[0], 1)))
    lattice = _lattice_exact(x)
    if lattice:
        # A row's order of |a - b|² = |a|² + |b|² - 2 a·b is that of |b|² - 2 a·b (|a|² is constant along it),
        # which is one product of [a, 1] with [-2 b, |b|²]. Every term and partial sum is an integer below
        # 2 / eps, so the block is exact whatever the summation order and ranks (ties included) as the true
        # distances do (sqrt is monotone).
        query = torch.cat([x, x.new_ones(x.shape[0], 1)], dim=1)  # (K, D + 1)
        reference_t = torch.cat([-2 * x, (x * x).sum(dim=1, keepdim=True)], dim=1).t()  # (D + 1, K)
    out = []
    for start in range(0, x.shape[0], chunk):
        if lattice:
            d = query[start : start + chunk] @ reference_t
        else:
            d = pairwise_distances(x[start : start + chunk], x)
        out.append(d.topk(kk, dim=1, largest=False).indices)
    return torch.cat(out) if out else torch.zeros(0, kk, dtype=torch.long, device=x.device)


def _lattice_exact(x: Tensor) -> bool:
    """Whether ``x`` ``(K, D)`` is floating point, integer-valued and small enough that ``4 · D · max|x|²`` (a bound
    on every term of the squared-distance matrix product) is below ``2 / eps`` (``2**24`` in float32), where all
    integers are exact."""
    if not x.is_floating_point() or x.numel() == 0:
        return False
    if x.is_cuda and x.dtype == torch.float32 and torch.backends.cuda.matmul.allow_tf32:
        return False  # TF32 products keep 10 mantissa bits: not exact
    m = float(x.abs().max())
    return math.isfinite(m) and 4 * x.shape[1] * m * m < 2.0 / torch.finfo(x.dtype).eps and bool(
        torch.equal(x, x.round())
    )


def correspondence_coordinates(src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, voxel_size: float) -> Tensor:
    """DGR's 6-D correspondence coordinates ``(K, 6)``: ``[src xyz | tgt xyz]``, each half centred, in voxels.

    Args:
        src_pts: ``(N, 3)`` source points, metres.
        tgt_pts: ``(M, 3)`` target points, metres.
        corr: ``(K, 2)`` int64 ``(source_index, target_index)``.
        voxel_size: metres; coordinates are divided by it (DGR quantises the 6-D coordinates at this size).
    """
    check_shape(corr, ["K", 2], "corr")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    s = src_pts[corr[:, 0]]
    t = tgt_pts[corr[:, 1]]
    # Centring each half separately makes the network blind to the absolute placement of either cloud.
    s = s - s.mean(dim=0, keepdim=True)
    t = t - t.mean(dim=0, keepdim=True)
    return torch.cat([s, t], dim=1) / voxel_size


def voxel_correspondence_coordinates(src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, voxel_size: float) -> Tensor:
    """DGR's inlier-network coordinates ``(K, 6)`` int64: ``[floor(src / v) | floor(tgt / v)]`` per correspondence.

    Exactly upstream's ``cat(coords0[idx0], coords1[idx1, 1:])``: the voxel indices of the two matched points,
    not centred (the 6-D ConvNet sees the lattice DGR was trained on).

    Args:
        src_pts: ``(N, 3)`` source points, metres.
        tgt_pts: ``(M, 3)`` target points, metres.
        corr: ``(K, 2)`` int64 ``(source_index, target_index)``.
        voxel_size: metres.
    """
    check_shape(corr, ["K", 2], "corr")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    s = torch.floor(src_pts.detach()[corr[:, 0]] / voxel_size)
    t = torch.floor(tgt_pts.detach()[corr[:, 1]] / voxel_size)
    return torch.cat([s, t], dim=1).to(torch.int64)


def _as_numpy64(x: Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().to(torch.float64).cpu().numpy())


def ransac_on_correspondences(
    src_pts: Tensor,
    tgt_pts: Tensor,
    corr: Tensor,
    distance: float,
    *,
    ransac_n: int = 4,
    max_iteration: int = 100_000,
    confidence: float = 0.999,
    seed: int | None = None,
) -> tuple[Tensor, float]:
    """DGR's safeguard: Open3D RANSAC on given correspondences (not differentiable).

    Args:
        src_pts: ``(N, 3)`` source points, metres.
        tgt_pts: ``(M, 3)`` target points, metres.
        corr: ``(K, 2)`` int64 ``(source_index, target_index)``; ``K >= ransac_n``.
        distance: inlier distance, metres (DGR: ``2 * voxel_size``).
        ransac_n: points per hypothesis (DGR: 4).
        max_iteration: RANSAC iterations.
        confidence: early-stop confidence.
        seed: if given, ``open3d.utility.random.seed(seed)`` is called first. That seeds Open3D's *process-global*
            generator (Open3D's RANSAC takes no generator argument), so it is off by default; even seeded, the
            multi-threaded RANSAC is not guaranteed to be bit-reproducible (Open3D issues #6169, #7098).

    Returns:
        ``(T_target_source (4, 4) in src_pts' dtype/device, fitness in [0, 1])``.
    """
    check_shape(corr, ["K", 2], "corr")
    if corr.shape[0] < ransac_n:
        raise InsufficientPointsError(f"RANSAC needs at least ransac_n={ransac_n} correspondences, got {corr.shape[0]}")
    o3d = open3d()
    reg = o3d.pipelines.registration
    # Seeded: one Open3D thread, because its RANSAC threads share one RNG in scheduling order (a fixed seed gave
    # different transforms from run to run with two threads).
    with single_threaded() if seed is not None else contextlib.nullcontext():
        if seed is not None:
            o3d.utility.random.seed(int(seed))
        result = reg.registration_ransac_based_on_correspondence(
            point_cloud(_as_numpy64(src_pts)),
            point_cloud(_as_numpy64(tgt_pts)),
            o3d.utility.Vector2iVector(np.ascontiguousarray(corr.detach().cpu().numpy().astype(np.int32))),
            float(distance),
            reg.TransformationEstimationPointToPoint(False),
            int(ransac_n),
            [],
            reg.RANSACConvergenceCriteria(int(max_iteration), float(confidence)),
        )
    T = torch.as_tensor(np.array(result.transformation), dtype=src_pts.dtype, device=src_pts.device)
    return T, float(result.fitness)


def icp_point_to_point(
    src_pts: Tensor, tgt_pts: Tensor, T_init: Tensor, distance: float, *, max_iteration: int = 30
) -> Tensor:
    """Open3D point-to-point ICP from ``T_init`` (4x4 ``T_target_source``); returns the refined 4x4 (no grad).

    Args:
        src_pts: ``(N, 3)`` source points, metres.
        tgt_pts: ``(M, 3)`` target points, metres.
        T_init: ``(4, 4)`` initial ``T_target_source``.
        distance: maximum correspondence distance, metres (DGR: ``2 * voxel_size``).
        max_iteration: ICP iterations.
    """
    check_transform(T_init, "T_init")
    o3d = open3d()
    reg = o3d.pipelines.registration
    result = reg.registration_icp(
        point_cloud(_as_numpy64(src_pts)),
        point_cloud(_as_numpy64(tgt_pts)),
        float(distance),
        _as_numpy64(T_init),
        reg.TransformationEstimationPointToPoint(False),
        reg.ICPConvergenceCriteria(max_iteration=int(max_iteration)),
    )
    return torch.as_tensor(np.array(result.transformation), dtype=T_init.dtype, device=T_init.device)


# ------------------------------------------------------------------------------------------------ networks
def _context_norm(x: Tensor, eps: float = 1e-5) -> Tensor:
    # PointCN: normalise each channel over all correspondences, injecting global context into every layer.
    mean = x.mean(dim=0, keepdim=True)
    var = x.var(dim=0, unbiased=False, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps)


class _EdgeBlock(nn.Module):
    def __init__(self, channels: int, geo_dim: int) -> None:
        super().__init__()
        self.edge = nn.Linear(2 * channels + geo_dim, channels)
        self.out = nn.Linear(channels, channels)
        self.bn = nn.BatchNorm1d(channels)

    def forward(self, h: Tensor, idx: Tensor, geo: Tensor) -> Tensor:
        centre = h.unsqueeze(1).expand(-1, idx.shape[1], -1)  # (K, k, C)
        e = torch.cat([centre, h[idx] - centre, geo], dim=-1)
        m = F.relu(self.edge(e)).amax(dim=1)  # (K, C)
        m = F.relu(self.bn(_context_norm(self.out(m))))
        return h + m


class KNNGraphInlierNet(nn.Module):
    """Correspondence inlier classifier on a k-NN graph in DGR's 6-D correspondence space (not DGR's network).

    Each correspondence is connected to its ``k`` nearest correspondences in 6-D (the neighbourhood a sparse
    convolution would see); residual EdgeConv blocks aggregate the neighbours' offsets and features with a max and
    PointCN context normalisation gives every layer global context. Inliers lie on a 3-D affine subspace of the 6-D
    space and have dense, consistent neighbourhoods; outliers are scattered. A fast, trainable alternative to
    :class:`DGRSparseInlierNet`; official DGR weights do not load into it. Input ``(K, 6)`` coordinates from
    :func:`correspondence_coordinates` (voxel units); output ``(K,)`` inlier logits. Differentiable (also to second
    order) with respect to its parameters and the coordinates; the k-NN graph itself is a constant.

    Args:
        channels: hidden width.
        num_layers: number of residual EdgeConv blocks.
        k: neighbours per correspondence in 6-D.
        offset_scale: 6-D offsets are divided by this many voxels before the first layer (DGR's label radius is
            4 voxels, so offsets of that size map to O(1) inputs).
        in_dim: coordinate dimension (6).
    """

    def __init__(
        self, channels: int = 32, num_layers: int = 3, k: int = 16, offset_scale: float = 4.0, in_dim: int = 6
    ) -> None:
        super().__init__()
        if channels < 1 or num_layers < 0 or k < 2 or not offset_scale > 0:
            raise ValueError(
                f"need channels >= 1, num_layers >= 0, k >= 2, offset_scale > 0; got {channels}, {num_layers}, "
                f"{k}, {offset_scale}"
            )
        self.in_dim, self.k, self.offset_scale = in_dim, k, offset_scale
        geo_dim = in_dim + 1
        self.stem = nn.Linear(geo_dim, channels)
        self.stem_bn = nn.BatchNorm1d(channels)
        self.blocks = nn.ModuleList(_EdgeBlock(channels, geo_dim) for _ in range(num_layers))
        self.head = nn.Linear(channels, 1)

    def forward(self, coords: Tensor) -> Tensor:
        """Inlier logits ``(K,)`` for ``(K, 6)`` correspondence coordinates (voxel units, ``K >= 2``)."""
        check_shape(coords, ["K", self.in_dim], "coords")
        if coords.shape[0] < 2:
            raise ValueError(f"KNNGraphInlierNet needs at least 2 correspondences, got {coords.shape[0]}")
        idx = knn_graph(coords.detach(), self.k)  # (K, k)
        off = (coords[idx] - coords.unsqueeze(1)) / self.offset_scale  # (K, k, 6)
        # sqrt(x + eps): the self-edge has zero offset, where a plain norm has a NaN gradient.
        dist = torch.sqrt((off * off).sum(dim=-1, keepdim=True) + 1e-12)
        geo = torch.cat([off, dist], dim=-1)
        h = F.relu(self.stem_bn(_context_norm(F.relu(self.stem(geo)).amax(dim=1))))
        for block in self.blocks:
            h = block(h, idx, geo)
        return self.head(h).squeeze(-1)


#: Deprecated alias of :class:`KNNGraphInlierNet` (the name predates the faithful :class:`DGRSparseInlierNet`).
DGRInlierNet = KNNGraphInlierNet


def official_inlier_state_dict_shapes(
    in_channels: int = 1,
    conv1_kernel_size: int = 3,
    channels: tuple[int, int, int, int] = (32, 64, 128, 256),
    tr_channels: tuple[int, int, int, int] = (64, 64, 64, 128),
) -> dict[str, tuple[int, ...]]:
    """Names and shapes of DGR's official ``state_dict_inlier`` (``ResUNetBN2C(in, 1, D=6)``; 3^6 = 729 offsets).

    ``in_channels`` is 1 for ``inlier_feature_type='ones'`` (the released models), 6 for ``'coords'``.
    """
    return official_state_dict_shapes(in_channels, 1, conv1_kernel_size, channels, tr_channels, dimension=6)


class DGRSparseInlierNet(nn.Module):
    """DGR's official inlier network: ``ResUNetBN2C(in_channels, 1, normalize_feature=False, D=6)`` over the
    6-D correspondence coordinates, on the pure-PyTorch sparse convolution.

    Called as ``net(src_pts, tgt_pts, corr, voxel_size) -> (K,)`` logits (flag :attr:`takes_points`): it builds
    upstream's input itself -- :func:`voxel_correspondence_coordinates` with one feature row per correspondence
    (ones, or ``cos`` of both points' xyz for ``feature_type='coords'``). Correspondences that share a 6-D voxel
    share one site (their features averaged) and receive its logit. The kernel maps of the last coordinate set
    are kept, so repeated calls on unchanged correspondences (a TTA loop with a frozen encoder) skip rebuilding.
    Differentiable (also to second order) w.r.t. the parameters.

    Args:
        in_channels: 1 for ``feature_type='ones'``, 6 for ``'coords'`` (checked).
        bn_momentum: BatchNorm momentum (DGR: 0.05).
        conv1_kernel_size: first kernel (DGR's ``inlier_conv1_kernel_size``, default 3).
        feature_type: ``"ones"`` (the released models) or ``"coords"``.
        channels / tr_channels: widths (official ``(32, 64, 128, 256)`` / ``(64, 64, 64, 128)``; smaller for tests).
    """

    takes_points = True

    def __init__(
        self,
        in_channels: int = 1,
        bn_momentum: float = 0.05,
        conv1_kernel_size: int = 3,
        *,
        feature_type: str = "ones",
        channels: tuple[int, int, int, int] = (32, 64, 128, 256),
        tr_channels: tuple[int, int, int, int] = (64, 64, 64, 128),
    ) -> None:
        super().__init__()
        expected = {"ones": 1, "coords": 6}
        if feature_type not in expected:
            raise ValueError(f"feature_type must be 'ones' or 'coords' (DGR's inlier_feature_type), got {feature_type!r}")
        if in_channels != expected[feature_type]:
            raise ValueError(f"feature_type={feature_type!r} needs in_channels={expected[feature_type]}, got {in_channels}")
        self.feature_type = feature_type
        self.net = ResUNetBN2C(in_channels, 1, bn_momentum, False, conv1_kernel_size, D=6, channels=channels,
                               tr_channels=tr_channels)
        self._last: tuple[Tensor, Tensor, CoordinateCache] | None = None

    @classmethod
    def from_official_state_dict(
        cls, state_dict: dict[str, Tensor], *, feature_type: str = "ones", bn_momentum: float = 0.05
    ) -> DGRSparseInlierNet:
        """Build the network sized from an official ``state_dict_inlier`` and load it strictly.

        Raises:
            ValueError: a key is missing or unexpected, or a shape disagrees with the 6-D ``ResUNetBN2C`` layout.
        """
        net = from_official_state_dict(state_dict, normalize_feature=False, bn_momentum=bn_momentum, dimension=6)
        if net.out_channels != 1:
            raise ValueError(f"an inlier network has 1 output channel, this state dict has {net.out_channels}")
        out = cls(net.in_channels, bn_momentum, net.conv1_kernel_size, feature_type=feature_type,
                  channels=_widths(net)[0], tr_channels=_widths(net)[1])
        out.net = net
        return out

    def official_state_dict(self) -> dict[str, Tensor]:
        """The weights under upstream's key names (what DGR stores as ``state_dict_inlier``)."""
        return self.net.state_dict()

    def _cache(self, coords: Tensor) -> tuple[Tensor, CoordinateCache]:
        last = self._last
        if last is not None and last[0].shape == coords.shape and last[0].device == coords.device \
                and torch.equal(last[0], coords):
            return last[1], last[2]
        uniq, inverse = unique_coordinates(coords)
        cache = CoordinateCache(uniq)
        self._last = (coords.clone(), inverse, cache)
        return inverse, cache

    def forward(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, voxel_size: float) -> Tensor:
        """Inlier logits ``(K,)`` for correspondences ``corr`` ``(K, 2)`` between ``src_pts`` and ``tgt_pts``."""
        if corr.shape[0] == 0:
            raise ValueError("DGRSparseInlierNet needs at least one correspondence")
        coords = voxel_correspondence_coordinates(src_pts, tgt_pts, corr, voxel_size)
        inverse, cache = self._cache(coords)
        weight = self.net.conv1.kernel
        n_sites = cache.coords(1).shape[0]
        if self.feature_type == "ones":
            feats = weight.new_ones(n_sites, 1)
        else:
            per_corr = torch.cat([torch.cos(src_pts[corr[:, 0]]), torch.cos(tgt_pts[corr[:, 1]])], dim=1)
            summed = weight.new_zeros(n_sites, 6).index_add(0, inverse, per_corr.to(weight.dtype))
            counts = torch.bincount(inverse, minlength=n_sites).to(weight.dtype).unsqueeze(1)
            feats = summed / counts
        out = self.net(SparseTensor.from_cache(feats, cache, 1)).feats
        return out.reshape(-1).index_select(0, inverse)


def _widths(net: ResUNetBN2C) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    return (
        (net.conv1.out_channels, net.conv2.out_channels, net.conv3.out_channels, net.conv4.out_channels),
        (net.conv1_tr.out_channels, net.conv2_tr.out_channels, net.conv3_tr.out_channels, net.conv4_tr.out_channels),
    )


# ------------------------------------------------------------------------------------ GlobalRegistration
def rotation_from_6d(rot6d: Tensor) -> Tensor:
    """Rotation ``(3, 3)`` from a 6-D representation ``(6,)`` (two columns, Gram-Schmidt; Zhou et al. 2019).

    Columns ``x = a / |a|``, ``y`` = ``b`` minus its projection on ``x``, normalised, ``z = x × y``; norms are
    clamped at 1e-8 as upstream's ``ortho2rotation`` does.
    """
    a, b = rot6d[:3], rot6d[3:6]
    x = a / a.norm().clamp_min(1e-8)
    b = b - (x * b).sum() / (x * x).sum().clamp_min(1e-8) * x
    y = b / b.norm().clamp_min(1e-8)
    z = torch.linalg.cross(x, y)
    return torch.stack([x, y, z], dim=1)


def _smooth_l1_high_dim(moved: Tensor, target: Tensor, weights: Tensor, scale: float, eps: float) -> Tensor:
    # DGR's HighDimSmoothL1Loss: quadratic 0.5 d^2 inside one `scale`, 0.5 (d - 0.5) outside, weighted mean.
    sq = (((moved - target) / scale) ** 2).sum(dim=1)
    inside = sq < 1
    loss = torch.where(inside, 0.5 * sq, 0.5 * (torch.sqrt(sq + eps) - 0.5))
    return (loss * weights).sum() / weights.sum()


@torch.enable_grad()
def global_registration(
    src: Tensor,
    tgt: Tensor,
    weights: Tensor,
    T_init: Tensor,
    *,
    scale: float,
    max_iter: int = 1000,
    lr: float = 0.1,
    gamma: float = 0.999,
    break_threshold_ratio: float = 1e-4,
    max_break_count: int = 20,
) -> tuple[Tensor, dict[str, Any]]:
    """DGR's GlobalRegistration: refine ``T_init`` by Adam on a weighted smooth-L1 over the correspondences.

    The pose is a 6-D rotation (the first two columns of ``R``, see :func:`rotation_from_6d`) plus ``t``; Adam
    (``lr``, exponential decay ``gamma`` per step) minimises ``sum_i w_i rho(|R s_i + t - t_i| / scale) / sum w``
    with DGR's ``HighDimSmoothL1Loss`` ``rho``. It stops after ``max_iter`` steps, when the loss drops below 1e-7,
    or after ``max_break_count`` steps whose relative change is below ``break_threshold_ratio``. Runs on detached
    copies: the result is a constant (upstream detaches the weights too).

    Args:
        src: ``(K, 3)`` source points of the correspondences, metres.
        tgt: ``(K, 3)`` target points.
        weights: ``(K,)`` non-negative weights (DGR's pruned inlier probabilities).
        T_init: ``(4, 4)`` initial ``T_target_source`` (DGR: the weighted Procrustes solution).
        scale: residual scale, metres (DGR: ``2 * voxel_size``).

    Returns:
        ``(T (4, 4) in T_init's dtype, {"iterations", "loss", "break_count"})``.
    """
    check_transform(T_init, "T_init")
    if not scale > 0:
        raise ValueError(f"scale must be positive (metres), got {scale}")
    src, tgt, w = src.detach(), tgt.detach(), weights.detach().to(src.dtype)
    R0, t0 = T_init.detach()[:3, :3].to(src.dtype), T_init.detach()[:3, 3].to(src.dtype)
    rot6d = torch.cat([R0[:, 0], R0[:, 1]]).clone().requires_grad_(True)
    trans = t0.clone().requires_grad_(True)
    optimizer = torch.optim.Adam([rot6d, trans], lr=lr)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=gamma)
    eps = float(np.finfo(np.float32).eps)

    def loss_fn() -> Tensor:
        return _smooth_l1_high_dim(src @ rotation_from_6d(rot6d).T + trans, tgt, w, scale, eps)

    loss_prev = float(loss_fn().detach())
    break_count, it, loss_value = 0, 0, loss_prev
    for it in range(max_iter):
        loss = loss_fn()
        loss_value = float(loss.detach())
        if loss_value < 1e-7:
            break
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        scheduler.step()
        if abs(loss_prev - loss_value) < loss_prev * break_threshold_ratio:
            break_count += 1
            if break_count >= max_break_count:
                break
        loss_prev = loss_value
    T = torch.eye(4, dtype=T_init.dtype, device=T_init.device)
    with torch.no_grad():
        T[:3, :3] = rotation_from_6d(rot6d).to(T.dtype)
        T[:3, 3] = trans.to(T.dtype)
    return T, {"iterations": it, "loss": loss_value, "break_count": break_count}


class FPFHEncoder(nn.Module):
    """Weight-free CPU descriptor for demos and tests: Open3D FPFH (33-D) followed by a learnable linear map.

    FPFH itself is computed without gradient (Open3D, float64 on the CPU); the linear map (initialised to the
    identity when ``out_dim == 33``) is the only trainable part, so test-time adaptation has parameters to update.
    Not a replacement for FCGF; use it when no learned descriptor weights are available.

    Args:
        voxel_size: metres; normals use a radius of ``2 * voxel_size``, FPFH ``5 * voxel_size``.
        out_dim: output feature dimension.
    """

    def __init__(self, voxel_size: float = 0.05, out_dim: int = 33) -> None:
        super().__init__()
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = voxel_size
        self.out_dim = out_dim
        self.projection = nn.Linear(33, out_dim)
        with torch.no_grad():
            if out_dim == 33:
                self.projection.weight.copy_(torch.eye(33))
            self.projection.bias.zero_()

    def forward(self, points: Tensor) -> Tensor:
        """Features ``(N, out_dim)`` for ``(N, 3)`` points (metres), in the points' dtype and device."""
        check_points(points, "points")
        feature = fpfh(point_cloud(_as_numpy64(points)), normal_radius=2 * self.voxel_size, feature_radius=5 * self.voxel_size)
        f = torch.as_tensor(np.asarray(feature.data).T.copy(), dtype=points.dtype, device=points.device)  # (N, 33)
        f = f / f.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return self.projection(f.to(self.projection.weight.dtype)).to(points.dtype)


# -------------------------------------------------------------------------------------------------- model
@dataclass
class DGRConfig:
    """DGR settings; distances are multiples of the model's ``voxel_size`` unless noted.

    Attributes:
        weight_threshold: sigmoid weights below this are set to zero before Procrustes (DGR: 0.05).
        min_weight_sum: absolute floor of the weight-sum guard (DGR: 200; lower it for small clouds).
        min_weight_ratio: the guard requires ``sum(w) >= max(min_weight_sum, min_weight_ratio * K)`` (DGR: 0.05).
        safeguard: when the guard fails in eval mode, run Open3D RANSAC on the correspondences; otherwise, and
            always in training mode (upstream's trainer has no RANSAC), fit Procrustes anyway (on the
            top-weighted correspondences if needed).
        ransac_distance: RANSAC inlier distance in voxels (DGR: 2).
        ransac_n: RANSAC sample size (DGR: 4).
        ransac_max_iteration: RANSAC iterations.
        ransac_confidence: RANSAC early-stop confidence.
        ransac_seed: optional seed for Open3D's global RNG (see :func:`ransac_on_correspondences`); None: unseeded.
        global_refine: refine the Procrustes pose with DGR's GlobalRegistration (:func:`global_registration`) in
            eval mode (never in training mode; the refined pose is a constant).
        global_refine_scale: its residual scale in voxels (DGR: 2).
        global_refine_max_iter: its Adam steps (DGR: 1000).
        global_refine_lr: its Adam learning rate (DGR: 0.1).
        global_refine_break_ratio: its relative-change stopping ratio (DGR's ``register``: 1e-4).
        icp_refine: run point-to-point ICP after the solver in eval mode (never in training mode).
        icp_distance: ICP correspondence distance in voxels (DGR: 2).
        icp_max_iteration: ICP iterations.
        label_multiplier: inlier-label radius in voxels for :meth:`DGRModel.primary_loss` (DGR's scripts: 4).
        balanced_bce: class-balanced BCE (DGR's "Balanced" option); default unbalanced, as DGR.
        trans_weight: weight of the translation error (metres) against rotation error (radians).
        max_correspondences: optional cap on the one-way NN correspondences (best feature distance first).
    """

    weight_threshold: float = 0.05
    min_weight_sum: float = 200.0
    min_weight_ratio: float = 0.05
    safeguard: bool = True
    ransac_distance: float = 2.0
    ransac_n: int = 4
    ransac_max_iteration: int = 100_000
    ransac_confidence: float = 0.999
    ransac_seed: int | None = None
    global_refine: bool = False
    global_refine_scale: float = 2.0
    global_refine_max_iter: int = 1000
    global_refine_lr: float = 0.1
    global_refine_break_ratio: float = 1e-4
    icp_refine: bool = False
    icp_distance: float = 2.0
    icp_max_iteration: int = 30
    label_multiplier: float = 4.0
    balanced_bce: bool = False
    trans_weight: float = 1.0
    max_correspondences: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.weight_threshold < 1.0:
            raise ValueError(f"weight_threshold must be in [0, 1), got {self.weight_threshold}")
        for name in ("min_weight_sum", "min_weight_ratio", "trans_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        for name in ("ransac_distance", "icp_distance", "label_multiplier", "global_refine_scale", "global_refine_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.ransac_n < 3:
            raise ValueError(f"ransac_n must be >= 3, got {self.ransac_n}")
        if self.global_refine_max_iter < 0:
            raise ValueError(f"global_refine_max_iter must be >= 0, got {self.global_refine_max_iter}")

    @classmethod
    def upstream(cls, **overrides: Any) -> DGRConfig:
        """The settings of upstream's ``DeepGlobalRegistration.register``: GlobalRegistration and ICP on, and
        its safeguard budget ``RANSACConvergenceCriteria(4000000, 80000)`` -- Open3D clamps that confidence to
        1.0, so the safeguard runs all 4M iterations (slow on a CPU; lower ``ransac_max_iteration`` to trade
        accuracy on hard pairs for time)."""
        values: dict[str, Any] = dict(global_refine=True, icp_refine=True, ransac_max_iteration=4_000_000,
                                      ransac_confidence=1.0)
        values.update(overrides)
        return cls(**values)


class DGRModel(VoxelEncoderModel):
    """DGR-style registration model (see the module docstring for the pipeline).

    Returns ``T_target_source`` (4x4, ``y = R x + t``, source -> target, metres). ``result.extras`` holds
    ``solver`` (``"procrustes"``, ``"safeguard_ransac"`` or ``"procrustes_fallback"``), ``weights`` (pruned sigmoid
    weights ``(K,)``), ``weight_sum``, ``weight_sum_threshold``, the features, and after ICP ``transform_before_icp``.

    What is differentiable: the inlier logits w.r.t. the inlier network (and the encoder only through nothing:
    one-way NN matching returns indices, so the encoder receives no gradient from the registration path, exactly as
    in DGR where FCGF is frozen); the Procrustes transform w.r.t. the weights, hence the inlier network. The
    safeguard and ICP transforms are constants.

    Args:
        encoder: any module mapping ``(N, 3)`` points (metres) to ``(N, C)`` features (FCGF in DGR).
        inlier_net: correspondence classifier: a :class:`DGRSparseInlierNet` (DGR's own network; called with the
            points, see its ``takes_points``) or any module on ``(K, 6)`` centred coordinates from
            :func:`correspondence_coordinates` (default: a fresh :class:`KNNGraphInlierNet`, the fast option).
        voxel_size: metres (DGR: 0.05 indoor, 0.3 outdoor).
        config: :class:`DGRConfig`.
        feature_dim: encoder output channels (default: read from the encoder, see :func:`infer_feature_dim`).
    """

    match_mode = "nn"

    def __init__(
        self,
        encoder: nn.Module,
        inlier_net: nn.Module | None = None,
        voxel_size: float = 0.05,
        config: DGRConfig | None = None,
        *,
        feature_dim: int | None = None,
    ) -> None:
        super().__init__(encoder, voxel_size, feature_dim=feature_dim)
        self.inlier_net = inlier_net if inlier_net is not None else KNNGraphInlierNet()
        self.config = config if config is not None else DGRConfig()
        self.max_correspondences = self.config.max_correspondences
        self.weight_threshold = self.config.weight_threshold
        self.inlier_threshold = self.config.label_multiplier * self.voxel_size
        self.translation_loss_weight = self.config.trans_weight

    # ------------------------------------------------------------------------------------------- stages
    def reject(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        """Inlier logits ``(K,)`` from the inlier network on the 6-D correspondence coordinates."""
        if getattr(self.inlier_net, "takes_points", False):
            logits = self.inlier_net(src_pts, tgt_pts, corr, self.voxel_size)
        else:
            logits = self.inlier_net(correspondence_coordinates(src_pts, tgt_pts, corr, self.voxel_size))
        if not isinstance(logits, Tensor) or logits.reshape(-1).shape[0] != corr.shape[0]:
            raise ValueError(f"inlier_net must return {corr.shape[0]} logits, got {getattr(logits, 'shape', logits)}")
        return logits.reshape(-1)

    def prune_weights(self, logits: Tensor) -> Tensor:
        """DGR's weights: ``sigmoid(logits)`` with values below ``weight_threshold`` set to zero, ``(K,)``."""
        w = torch.sigmoid(logits)
        return torch.where(w >= self.config.weight_threshold, w, torch.zeros_like(w))

    def weight_sum_threshold(self, num_correspondences: int) -> float:
        """DGR's guard: Procrustes is trusted when ``sum(w) >= max(min_weight_sum, min_weight_ratio * K)``."""
        return max(self.config.min_weight_sum, self.config.min_weight_ratio * num_correspondences)

    def safeguard(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> tuple[Tensor, float]:
        """Open3D RANSAC on the correspondences (``2 * voxel``, n=4); ``(T (4, 4) constant, fitness)``."""
        c = self.config
        return ransac_on_correspondences(
            src_pts,
            tgt_pts,
            corr,
            c.ransac_distance * self.voxel_size,
            ransac_n=c.ransac_n,
            max_iteration=c.ransac_max_iteration,
            confidence=c.ransac_confidence,
            seed=c.ransac_seed,
        )

    def refine(self, result: RegistrationResult, source: Tensor | None = None, target: Tensor | None = None) -> RegistrationResult:
        """ICP-refine ``result`` (point-to-point, ``icp_distance * voxel``); outside any autograd graph.

        Args:
            result: a result of this model.
            source: ``(N, 3)`` source points (default: ``result.source_points``).
            target: ``(M, 3)`` target points (default: ``result.target_points``).

        Returns:
            A copy of ``result`` whose ``transform`` is the refined constant 4x4; the previous transform is kept in
            ``extras["transform_before_icp"]``. Logits and correspondences are unchanged.
        """
        src = result.source_points if source is None else source
        tgt = result.target_points if target is None else target
        if src is None or tgt is None:
            raise ValueError("refine needs source and target points (the result carries none)")
        check_points(src, "source")
        check_points(tgt, "target")
        T = icp_point_to_point(
            src, tgt, result.transform.detach(), self.config.icp_distance * self.voxel_size,
            max_iteration=self.config.icp_max_iteration,
        )
        extras = dict(result.extras, transform_before_icp=result.transform, icp_refined=True)
        return replace(result, transform=T, extras=extras)

    # ------------------------------------------------------------------------------------------ forward
    def forward(self, source: Tensor, target: Tensor) -> RegistrationResult:
        """Register ``source`` ``(N, 3)`` onto ``target`` ``(M, 3)`` (metres); returns ``T_target_source``."""
        src, tgt = self._voxelised_pair(source, target)
        f_src, f_tgt, corr = self._encode_and_match(src, tgt)
        logits = self.reject(src, tgt, corr)
        weights = self.prune_weights(logits)
        wsum = float(weights.detach().sum())
        threshold = self.weight_sum_threshold(corr.shape[0])
        extras: dict[str, Any] = {
            "source_features": f_src,
            "target_features": f_tgt,
            "weights": weights,
            "weight_sum": wsum,
            "weight_sum_threshold": threshold,
        }
        effective = int((weights.detach() > 0).sum())
        if wsum >= threshold and effective >= 3:
            try:
                T = weighted_procrustes(src[corr[:, 0]], tgt[corr[:, 1]], weights).transform
                extras["solver"] = "procrustes"
            except RuntimeError:  # an SVD failure; upstream keeps the identity (then ICP)
                T = torch.eye(4, dtype=src.dtype, device=src.device)
                extras["solver"] = "svd_failed_identity"
            if extras["solver"] == "procrustes" and self.config.global_refine and not self.training:
                c = self.config
                extras["transform_before_global_refine"] = T
                T, extras["global_refine"] = global_registration(
                    src[corr[:, 0]], tgt[corr[:, 1]], weights, T, scale=c.global_refine_scale * self.voxel_size,
                    max_iter=c.global_refine_max_iter, lr=c.global_refine_lr,
                    break_threshold_ratio=c.global_refine_break_ratio,
                )
                extras["solver"] = "procrustes+global_refine"
        elif self.config.safeguard and not self.training and corr.shape[0] >= self.config.ransac_n:
            # Eval only, as upstream (its register(), not its trainer): in training the RANSAC pose is a constant
            # no loss term reads, and 100k iterations cost up to ~75 s a pair on one thread.
            with torch.no_grad():
                T, fitness = self.safeguard(src, tgt, corr)
            extras["solver"] = "safeguard_ransac"
            extras["safeguard_fitness"] = fitness
        else:
            T = self.procrustes(src, tgt, corr, weights)
            extras["solver"] = "procrustes_fallback"
        result = RegistrationResult(
            transform=T, correspondences=corr, inlier_logits=logits, source_points=src, target_points=tgt,
            extras=extras,
        )
        if self.config.icp_refine and not self.training:
            result = self.refine(result)
        return result

    # ------------------------------------------------------------------------------------------- losses
    def head_loss(
        self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor
    ) -> Tensor:
        """DGR's loss: BCE on the inlier logits + rotation error (radians) + ``trans_weight`` x translation error (m).

        Labels: a correspondence is an inlier when its residual under ``T_target_source`` is below
        ``label_multiplier * voxel_size``. The BCE is unbalanced unless ``config.balanced_bce``. As in DGR (which
        skips items with ``sum(w) <= 10``), the rotation/translation terms are added only when the transform came
        from the differentiable Procrustes (``extras["solver"] == "procrustes"`` and no ICP); otherwise they would
        be constants.
        """
        check_transform(T_target_source, "T_target_source")
        src = result.source_points if result.source_points is not None else source
        tgt = result.target_points if result.target_points is not None else target
        logits = result.inlier_logits
        labels = inlier_labels(src, tgt, result.correspondences, T_target_source, self.inlier_threshold)
        labels = labels.to(logits.dtype)
        pos_weight = None
        if self.config.balanced_bce:
            pos = labels.sum()
            pos_weight = ((labels.numel() - pos) / pos.clamp_min(1.0)).clamp(max=100.0).detach()
        loss = F.binary_cross_entropy_with_logits(logits, labels, pos_weight=pos_weight)
        if result.extras.get("solver") == "procrustes" and not result.extras.get("icp_refined", False):
            T_gt = T_target_source.to(result.transform.dtype)
            loss = loss + rotation_error_rad(result.transform, T_gt)
            loss = loss + self.config.trans_weight * (result.transform[:3, 3] - T_gt[:3, 3]).norm()
        return loss


