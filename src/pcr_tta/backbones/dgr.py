"""DGR-style registration (Deep Global Registration, Choy et al., CVPR 2020), pure PyTorch.

Pipeline (``T_target_source`` is 4x4, ``y = R x + t``, mapping source points into the target frame, metres)::

    voxel_downsample -> encoder (N, C) -> one-way NN matching (K, 2) -> DGRInlierNet logits (K,)
      -> sigmoid, weights < 0.05 set to 0 -> weight-sum guard
           passed: weighted Procrustes (differentiable through the weights)
           failed: safeguard = Open3D RANSAC on the correspondences (not differentiable)
      -> optional point-to-point ICP (not differentiable, off by default)

Approximation. DGR classifies correspondences with a 6-D sparse ConvNet (MinkowskiEngine ResUNet over the
quantised ``[src xyz | tgt xyz]`` coordinates). :class:`DGRInlierNet` replaces it by a graph network over the same
6-D coordinates: each correspondence is connected to its ``k`` nearest correspondences in 6-D (the neighbourhood a
sparse convolution would see), EdgeConv layers aggregate the neighbours' offsets and features with a max, PointCN
context normalisation (per-channel normalisation over all correspondences) gives every layer global context, and
each block is residual. Inliers lie on a 3-D affine subspace of the 6-D space and therefore have dense, consistent
6-D neighbourhoods; outliers are scattered. The graph is fixed by the input coordinates (like a sparse conv's
kernel map), so it is cheap and its weights do not depend on a voxel grid. DGR's official inlier-network weights
do not load into this network (different architecture).

DGR's GlobalRegistration refinement (Adam over a 6-D rotation + t) is not reproduced; ICP refinement is available
through :meth:`DGRModel.refine` or ``DGRConfig.icp_refine``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check_points, check_shape, check_transform
from .._open3d import fpfh, open3d, point_cloud
from ..geometry import InsufficientPointsError, pairwise_distances, rotation_error_rad, weighted_procrustes
from ..protocol import inlier_labels
from ..types import RegistrationResult
from ._common import VoxelEncoderModel, infer_feature_dim

__all__ = [
    "DGRConfig",
    "DGRInlierNet",
    "DGRModel",
    "FPFHEncoder",
    "correspondence_coordinates",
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

    Runs in chunks of ``chunk`` query rows (memory ``O(chunk * K)``); not differentiable (indices only).
    """
    check_shape(x, ["K", "D"], "x")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    kk = min(k, x.shape[0])
    # Bound the distance block to ~4M entries so large K (e.g. 100k Hough bins) does not allocate gigabytes.
    chunk = max(1, min(chunk, (1 << 22) // max(x.shape[0], 1)))
    out = []
    for start in range(0, x.shape[0], chunk):
        d = pairwise_distances(x[start : start + chunk], x)
        out.append(d.topk(kk, dim=1, largest=False).indices)
    return torch.cat(out) if out else torch.zeros(0, kk, dtype=torch.long, device=x.device)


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


class DGRInlierNet(nn.Module):
    """Correspondence inlier classifier over DGR's 6-D coordinates (k-NN graph approximation of DGR's 6-D ConvNet).

    See the module docstring for the approximation. Input ``(K, 6)`` coordinates from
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
            raise ValueError(f"DGRInlierNet needs at least 2 correspondences, got {coords.shape[0]}")
        idx = knn_graph(coords.detach(), self.k)  # (K, k)
        off = (coords[idx] - coords.unsqueeze(1)) / self.offset_scale  # (K, k, 6)
        # sqrt(x + eps): the self-edge has zero offset, where a plain norm has a NaN gradient.
        dist = torch.sqrt((off * off).sum(dim=-1, keepdim=True) + 1e-12)
        geo = torch.cat([off, dist], dim=-1)
        h = F.relu(self.stem_bn(_context_norm(F.relu(self.stem(geo)).amax(dim=1))))
        for block in self.blocks:
            h = block(h, idx, geo)
        return self.head(h).squeeze(-1)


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
        safeguard: when the guard fails, run Open3D RANSAC on the correspondences; otherwise fit Procrustes
            anyway (on the top-weighted correspondences if needed).
        ransac_distance: RANSAC inlier distance in voxels (DGR: 2).
        ransac_n: RANSAC sample size (DGR: 4).
        ransac_max_iteration: RANSAC iterations.
        ransac_confidence: RANSAC early-stop confidence.
        ransac_seed: optional seed for Open3D's global RNG (see :func:`ransac_on_correspondences`); None: unseeded.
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
        for name in ("ransac_distance", "icp_distance", "label_multiplier"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.ransac_n < 3:
            raise ValueError(f"ransac_n must be >= 3, got {self.ransac_n}")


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
        inlier_net: correspondence classifier on ``(K, 6)`` coordinates (default: a fresh :class:`DGRInlierNet`).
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
        self.inlier_net = inlier_net if inlier_net is not None else DGRInlierNet()
        self.config = config if config is not None else DGRConfig()
        self.max_correspondences = self.config.max_correspondences
        self.weight_threshold = self.config.weight_threshold
        self.inlier_threshold = self.config.label_multiplier * self.voxel_size
        self.translation_loss_weight = self.config.trans_weight

    # ------------------------------------------------------------------------------------------- stages
    def reject(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        """Inlier logits ``(K,)`` from the inlier network on the 6-D correspondence coordinates."""
        coords = correspondence_coordinates(src_pts, tgt_pts, corr, self.voxel_size)
        logits = self.inlier_net(coords)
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
            T = weighted_procrustes(src[corr[:, 0]], tgt[corr[:, 1]], weights).transform
            extras["solver"] = "procrustes"
        elif self.config.safeguard and corr.shape[0] >= self.config.ransac_n:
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


