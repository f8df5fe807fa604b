"""A compact native registration model that trains on CPU in minutes (the reference for pcr-tta's loops).

* encoder: a two-layer EdgeConv-style network over each point's k nearest neighbours, BatchNorm1d, and an
  L2-normalised output. Its edge inputs are point-pair features (PPF-FoldNet style): the neighbour distance in units
  of ``radius`` and the absolute cosines between the two PCA normals and the edge, plus the neighbour's local
  curvature — invariant to rotation, translation and normal sign. Unlike FCGF it therefore needs no rotation
  augmentation, which is what lets it train in minutes on a CPU; noise, density and outliers still change its
  inputs, which is the shift test-time adaptation has to absorb;
* match: mutual nearest neighbours in feature space;
* reject: a spatial-consistency network — pairwise length compatibility between correspondences (the cue PointDSC
  builds on), its spectral (leading-eigenvector) score and sorted top-k compatibilities, refined by
  context-normalised residual MLP blocks (PointCN-style) into one logit per correspondence;
* procrustes: weighted Kabsch with sigmoid weights.

Its primary loss adds a descriptor term to the protocol's default (inlier BCE + pose error): matching indices are
not differentiable, so without it the encoder would receive no supervised gradient at all — FCGF is likewise
trained with its own metric-learning loss. The term is an InfoNCE loss over ground-truth positives (each sampled
source point must pick its true target neighbour among all target descriptors).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..data.preprocessing import voxel_downsample
from ..geometry import apply_transform, pairwise_distances, weighted_procrustes
from ..matching import nearest_neighbors
from ..protocol import RegistrationModel
from ..types import RegistrationResult

__all__ = ["ReferenceConfig", "ReferenceModel", "EdgeEncoder", "ConsistencyRejector", "knn_indices", "local_geometry"]


@dataclass(frozen=True)
class ReferenceConfig:
    """Configuration that builds a :class:`ReferenceModel`.

    Attributes:
        feature_dim: descriptor channels ``C``.
        hidden: hidden width of encoder and rejector.
        k: neighbours per point in the encoder graph.
        radius: metres; neighbour offsets are divided by it (sets the encoder's receptive scale).
        voxel_size: metres; voxel downsampling in ``preprocess`` (``None``: off).
        max_points: cap on points after downsampling (deterministic strided subset; ``None``: no cap).
        inlier_threshold: metres; inlier labels and the initial compatibility scale of the rejector.
        max_correspondences: cap on correspondences kept by matching (best feature distance first).
        consistency_k: sorted top-k compatibilities fed to the rejector.
        descriptor_weight: weight of the InfoNCE descriptor term in the primary loss.
        descriptor_samples: positives sampled per pair for that term.
        temperature: InfoNCE temperature.
    """

    feature_dim: int = 32
    hidden: int = 64
    k: int = 16
    radius: float = 0.05
    voxel_size: float | None = None
    max_points: int | None = 2048
    inlier_threshold: float = 0.02
    max_correspondences: int = 512
    consistency_k: int = 32
    descriptor_weight: float = 1.0
    descriptor_samples: int = 128
    temperature: float = 0.1

    def __post_init__(self) -> None:
        for name in ("feature_dim", "hidden", "k", "max_correspondences", "consistency_k"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("radius", "inlier_threshold"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive (metres), got {getattr(self, name)}")


def knn_indices(points: Tensor, k: int, chunk: int = 2048) -> Tensor:
    """``(N, k)`` int64 indices of each point's ``k`` nearest neighbours (itself excluded), chunked cdist."""
    k = min(k, points.shape[0] - 1)
    with torch.no_grad():
        out = []
        for start in range(0, points.shape[0], chunk):
            d = pairwise_distances(points[start : start + chunk], points)
            out.append(d.topk(k + 1, dim=1, largest=False).indices[:, 1:])
        return torch.cat(out)


def local_geometry(points: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
    """PCA normals ``(N, 3)`` (unit, arbitrary sign) and curvature ``(N, 2)`` (``λ0/Σλ``, ``λ1/Σλ``, ascending
    eigenvalues) of each point's neighbourhood ``idx`` ``(N, k)``. Not differentiated (pure geometry)."""
    with torch.no_grad():
        nbr = points[idx]  # (N, k, 3)
        centred = nbr - nbr.mean(dim=1, keepdim=True)
        cov = centred.transpose(1, 2) @ centred / idx.shape[1]  # (N, 3, 3)
        evals, evecs = torch.linalg.eigh(cov.double())
        evals = evals.clamp_min(0.0)
        curvature = (evals[:, :2] / evals.sum(dim=1, keepdim=True).clamp_min(1e-18)).to(points.dtype)
        return evecs[:, :, 0].to(points.dtype), curvature


class EdgeEncoder(nn.Module):
    """Per-point descriptors from two EdgeConv layers over rotation-invariant point-pair features:
    ``(N, 3)`` metres -> ``(N, C)`` unit vectors."""

    def __init__(self, feature_dim: int = 32, hidden: int = 64, k: int = 16, radius: float = 0.05) -> None:
        super().__init__()
        self.k, self.radius = k, radius
        self.edge1 = nn.Sequential(nn.Linear(6, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.norm1 = nn.BatchNorm1d(hidden)
        self.edge2 = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.norm2 = nn.BatchNorm1d(hidden)
        self.head = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Linear(hidden, feature_dim))

    def forward(self, points: Tensor) -> Tensor:
        return self.encode_suffix(self.encode_prefix(points, "geometry"), "geometry")

    # The split used by test-time adaptation (RegistrationModel.encode_prefix): "geometry" is the parameter-free
    # edge inputs and graph, "tail" the concatenated EdgeConv features before the output MLP ``head``.
    def tail_parameters(self) -> list[str]:
        """Parameter names (relative to this module) of the output MLP."""
        return ["head." + n for n, _ in self.head.named_parameters()]

    def encode_prefix(self, points: Tensor, level: str) -> tuple[Tensor, Tensor] | Tensor:
        """``(edge_inputs (N, k, 6), dilated (N, k))`` at ``"geometry"``; ``(N, 2H)`` features at ``"tail"``."""
        geometry = self._geometry(points)
        if level == "geometry":
            return geometry
        if level != "tail":
            raise ValueError(f"level must be 'geometry' or 'tail', got {level!r}")
        return self._trunk(geometry)

    def encode_suffix(self, state, level: str) -> Tensor:
        """``(N, C)`` unit descriptors from :meth:`encode_prefix`'s state."""
        if level == "geometry":
            state = self._trunk(state)
        elif level != "tail":
            raise ValueError(f"level must be 'geometry' or 'tail', got {level!r}")
        return F.normalize(self.head(state), dim=-1)  # (N, C)

    def _geometry(self, points: Tensor) -> tuple[Tensor, Tensor]:
        wide = knn_indices(points, 2 * self.k)  # (N, 2k)
        idx = wide[:, : self.k]  # (N, k) nearest: local point-pair features
        dilated = wide[:, ::2]  # (N, k) every other of the 2k nearest: doubles the second layer's reach
        normals, curvature = local_geometry(points, idx)  # (N, 3), (N, 2)
        offsets = points[idx] - points.unsqueeze(1)  # (N, k, 3)
        dist = offsets.norm(dim=-1, keepdim=True)  # (N, k, 1)
        direction = offsets / dist.clamp_min(1e-12)
        n_i, n_j = normals.unsqueeze(1), normals[idx]  # (N, 1, 3), (N, k, 3)
        edge_inputs = torch.cat(
            [
                dist / self.radius,
                (n_i * direction).sum(-1, keepdim=True).abs(),
                (n_j * direction).sum(-1, keepdim=True).abs(),
                (n_i * n_j).sum(-1, keepdim=True).abs(),
                curvature[idx],
            ],
            dim=-1,
        )  # (N, k, 6)
        return edge_inputs, dilated

    def _trunk(self, geometry: tuple[Tensor, Tensor]) -> Tensor:
        edge_inputs, dilated = geometry
        h1 = F.relu(self.norm1(self.edge1(edge_inputs).amax(dim=1)))  # (N, H)
        nbr = h1[dilated]  # (N, k, H)
        edge = torch.cat([nbr - h1.unsqueeze(1), h1.unsqueeze(1).expand_as(nbr)], dim=-1)  # (N, k, 2H)
        h2 = F.relu(self.norm2(self.edge2(edge).amax(dim=1)))  # (N, H)
        return torch.cat([h1, h2], dim=-1)  # (N, 2H)


def _context_norm(x: Tensor, eps: float = 1e-5) -> Tensor:
    # PointCN's context normalisation: normalise each channel over the correspondences of this pair. The epsilon
    # sits inside the square root: a constant channel has zero variance, where sqrt's gradient is infinite.
    mean = x.mean(dim=0, keepdim=True)
    var = ((x - mean) ** 2).mean(dim=0, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps)


class ConsistencyRejector(nn.Module):
    """Inlier logits ``(K,)`` from the spatial consistency of correspondences (rigid motions preserve lengths)."""

    def __init__(self, hidden: int = 64, consistency_k: int = 32, sigma: float = 0.02, blocks: int = 3) -> None:
        super().__init__()
        self.consistency_k = consistency_k
        self.log_sigma = nn.Parameter(torch.tensor(math.log(sigma)))
        self.inp = nn.Linear(consistency_k + 2, hidden)
        self.blocks = nn.ModuleList([nn.Linear(hidden, hidden) for _ in range(blocks)])
        self.out = nn.Linear(hidden, 1)

    def forward(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        s, t = src_pts[corr[:, 0]], tgt_pts[corr[:, 1]]  # (K, 3)
        K = s.shape[0]
        length_gap = pairwise_distances(s, s) - pairwise_distances(t, t)  # (K, K)
        compat = F.relu(1.0 - (length_gap / self.log_sigma.exp()) ** 2)
        compat = compat * (1.0 - torch.eye(K, dtype=compat.dtype, device=compat.device))
        v = torch.ones(K, 1, dtype=compat.dtype, device=compat.device)
        for _ in range(10):  # power iteration: the leading eigenvector concentrates on the consistent set
            v = compat @ v
            v = v / (v.norm() + 1e-12)
        kk = min(self.consistency_k, K)
        top = compat.topk(kk, dim=1).values  # (K, kk)
        if kk < self.consistency_k:
            top = F.pad(top, (0, self.consistency_k - kk))
        feats = torch.cat([top, compat.mean(dim=1, keepdim=True), v * math.sqrt(K)], dim=1)
        h = F.relu(self.inp(feats))
        for block in self.blocks:
            h = h + F.relu(block(_context_norm(h)))
        return self.out(h).squeeze(-1)


class ReferenceModel(RegistrationModel):
    """The reference :class:`~pcr_tta.RegistrationModel` (see the module docstring). Build it from a config::

        model = ReferenceModel(ReferenceConfig(radius=0.05, inlier_threshold=0.02))
    """

    shared_modules = ("encoder",)
    encoder_split_module = "encoder"

    def __init__(self, config: ReferenceConfig | None = None) -> None:
        super().__init__()
        self.config = config or ReferenceConfig()
        c = self.config
        self.feature_dim = c.feature_dim
        self.inlier_threshold = c.inlier_threshold
        self.max_correspondences = c.max_correspondences
        self.encoder = EdgeEncoder(c.feature_dim, c.hidden, c.k, c.radius)
        self.rejector = ConsistencyRejector(c.hidden, c.consistency_k, sigma=c.inlier_threshold)

    def preprocess(self, points: Tensor) -> Tensor:
        """Voxel downsampling (if configured) then a deterministic strided cap to ``max_points``."""
        if self.config.voxel_size is not None:
            points = voxel_downsample(points, self.config.voxel_size)
        cap = self.config.max_points
        if cap is not None and points.shape[0] > cap:
            idx = torch.linspace(0, points.shape[0] - 1, cap, device=points.device).round().long()
            points = points[idx]
        return points

    def encode(self, points: Tensor) -> Tensor:
        return self.encoder(points)

    def reject(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        return self.rejector(src_pts, tgt_pts, corr)

    def procrustes(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, weights: Tensor) -> Tensor:
        """Seeded hypotheses, then a weighted fit on the winner's inliers (PointDSC's recipe, simplified).

        A plain weighted fit fails when the rejector is unsure: many small outlier weights outweigh the few
        inliers. Instead the ``num_seeds`` highest-weighted correspondences each propose a rigid fit from the
        correspondences length-consistent with them, refined ``refine_iterations`` times on its own residual inliers;
        the hypothesis with the most inliers (residual below ``inlier_threshold``) wins, and the returned ``T_target_source`` is the weighted Kabsch on that inlier set.
        Selection is discrete (no gradient); the final fit is differentiable in ``weights``.
        """
        s, t = src_pts[corr[:, 0]], tgt_pts[corr[:, 1]]  # (K, 3)
        K, thr = s.shape[0], self.config.inlier_threshold
        with torch.no_grad():
            gap = pairwise_distances(s, s) - pairwise_distances(t, t)  # (K, K)
            consistent = gap.abs() < thr
            seeds = weights.detach().topk(min(self.num_seeds, K)).indices  # (S,)
            member = consistent[seeds] & (weights.detach() > 0).unsqueeze(0)  # (S, K)
            member = member[member.sum(dim=1) >= 3]
            if member.shape[0] > 0:
                S = member.shape[0]
                src_b, tgt_b = s.expand(S, K, 3), t.expand(S, K, 3)
                inliers = member
                for _ in range(self.refine_iterations + 1):
                    # A length-consistent set still holds a few outliers; refitting on the residual inliers of
                    # the previous fit removes them (the first fit uses the consistent set itself).
                    usable = inliers.sum(dim=1, keepdim=True) >= 3
                    w_b = torch.where(usable, inliers, member).to(s.dtype)
                    hyp = weighted_procrustes(src_b, tgt_b, w_b, min_effective_points=3).transform  # (S, 4, 4)
                    inliers = (apply_transform(hyp, src_b) - tgt_b).norm(dim=-1) < thr  # (S, K)
                best = inliers.sum(dim=1).argmax()
                mask = inliers[best]
            else:
                mask = torch.ones(K, dtype=torch.bool, device=s.device)
        if int(mask.sum()) < 3:
            return super().procrustes(src_pts, tgt_pts, corr, weights)
        # Small floor: a confident geometric inlier the rejector scored near zero still counts a little.
        w = torch.where(mask, weights + 1e-3, torch.zeros_like(weights))
        return weighted_procrustes(s, t, w).transform

    num_seeds = 32
    refine_iterations = 2

    def primary_loss(
        self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor
    ) -> Tensor:
        """Protocol loss (inlier BCE + pose error) + ``descriptor_weight`` x :meth:`descriptor_loss`."""
        loss = super().primary_loss(source, target, result, T_target_source)
        if self.config.descriptor_weight > 0:
            loss = loss + self.config.descriptor_weight * self.descriptor_loss(result, T_target_source)
        return loss

    def descriptor_loss(self, result: RegistrationResult, T_target_source: Tensor) -> Tensor:
        """InfoNCE over ground-truth positives: source point ``i`` whose transformed position lies within
        ``inlier_threshold`` of target point ``j`` must rank ``j`` above every target point farther than the
        threshold. Other targets inside the threshold are masked out rather than pushed away: they are equally
        valid matches (FCGF's hardest-contrastive loss drops such false negatives the same way)."""
        src, tgt = result.source_points, result.target_points
        f_src, f_tgt = result.extras["source_features"], result.extras["target_features"]
        thr = self.config.inlier_threshold
        with torch.no_grad():
            moved = apply_transform(T_target_source.to(src.dtype), src)
            j, dist = nearest_neighbors(moved, tgt)
            positives = (dist < thr).nonzero().squeeze(1)
            if positives.numel() == 0:
                return f_src.sum() * 0.0
            # Evenly spaced positives: deterministic, and spread over the cloud.
            n = min(self.config.descriptor_samples, positives.numel())
            pick = positives[torch.linspace(0, positives.numel() - 1, n, device=src.device).round().long()]
            near = pairwise_distances(moved[pick], tgt) < thr  # (n, M)
            near[torch.arange(n, device=src.device), j[pick]] = False
        logits = f_src[pick] @ f_tgt.T / self.config.temperature  # (n, M)
        logits = logits.masked_fill(near, float("-inf"))
        return F.cross_entropy(logits, j[pick])

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in asdict(self.config).items())
