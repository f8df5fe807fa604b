"""Shared plumbing of the native backbones that voxelise, then encode points with a feature network.

:class:`VoxelEncoderModel` holds what DGR, DHVR and PointDSC models have in common: the ``encoder`` module
(``(N, 3)`` points in metres -> ``(N, C)`` features), the preprocessing ``voxel_size`` (metres), the encoder's
feature dimension and the checked ``preprocess`` / ``encode`` stages. Transforms are ``T_target_source`` (4x4,
``y = R x + t``, source -> target).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..data.preprocessing import voxel_downsample
from ..geometry import InsufficientPointsError
from ..protocol import RegistrationModel
from ..types import RegistrationResult
from .losses import hardest_contrastive_loss, positive_pairs

__all__ = ["VoxelEncoderModel", "infer_feature_dim"]


def infer_feature_dim(encoder: nn.Module) -> int:
    """The encoder's output channels ``C`` from ``feature_dim`` / ``out_channels`` / ``out_dim``.

    Raises:
        AttributeError: the encoder exposes none of them (pass ``feature_dim=`` to the model instead).
    """
    for name in ("feature_dim", "out_channels", "out_dim"):
        value = getattr(encoder, name, None)
        if isinstance(value, int):
            return value
    raise AttributeError(
        f"cannot tell the feature dimension of {type(encoder).__name__}; pass feature_dim=... to the model"
    )


class VoxelEncoderModel(RegistrationModel):
    """A :class:`~pcr_tta.protocol.RegistrationModel` whose stages start with voxelising and encoding points.

    Args:
        encoder: module mapping ``(N, 3)`` points (metres) to ``(N, C)`` features.
        voxel_size: preprocessing voxel edge, metres (must be positive).
        feature_dim: encoder output channels (default: read from the encoder, see :func:`infer_feature_dim`).

    Raises:
        TypeError: ``encoder`` is not an ``nn.Module``.
        ValueError: ``voxel_size`` is not positive.
    """

    shared_modules = ("encoder",)
    encoder_split_module = "encoder"
    #: Weight of FCGF's hardest-contrastive loss on the encoder features inside :meth:`primary_loss`. ``0`` (the
    #: default) is the upstream recipe, where FCGF is trained separately and frozen while the head trains. Matching
    #: indices carry no gradient, so with ``0`` joint and meta-auxiliary training never update the encoder; set it
    #: ``> 0`` to train the encoder through the primary loss as Point-TTA's meta-training does.
    descriptor_weight: float = 0.0
    #: Positive radius of the descriptor loss in voxels (FCGF: 1.5).
    descriptor_radius_voxels: float = 1.5

    def __init__(self, encoder: nn.Module, voxel_size: float, *, feature_dim: int | None = None) -> None:
        super().__init__()
        if not isinstance(encoder, nn.Module):
            raise TypeError(
                f"encoder must be an nn.Module mapping (N, 3) points to (N, C) features, got {type(encoder).__name__}"
            )
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be positive (metres), got {voxel_size}")
        self.encoder = encoder
        self.voxel_size = float(voxel_size)
        self._feature_dim = feature_dim

    @property
    def feature_dim(self) -> int:
        """Encoder output channels ``C`` (needed by auxiliary tasks built by name); AttributeError if unknown.

        An encoder exposing no ``feature_dim`` / ``out_channels`` / ``out_dim`` attribute (and no ``feature_dim=``
        given to the model) raises ``AttributeError``, so ``hasattr(model, "feature_dim")`` is ``False``.
        """
        return self._feature_dim if self._feature_dim is not None else infer_feature_dim(self.encoder)

    def preprocess(self, points: Tensor) -> Tensor:
        """Voxel downsampling at :attr:`voxel_size` (first point per voxel): ``(N, 3) -> (N', 3)``."""
        return voxel_downsample(points, self.voxel_size)

    def encode(self, points: Tensor) -> Tensor:
        """``encoder(points)``: ``(N, 3)`` metres -> ``(N, C)`` features, shape-checked."""
        feats = self.encoder(points)
        if not isinstance(feats, Tensor) or feats.dim() != 2 or feats.shape[0] != points.shape[0]:
            got = tuple(feats.shape) if isinstance(feats, Tensor) else type(feats).__name__
            raise ValueError(f"encoder must return ({points.shape[0]}, C) features for {points.shape[0]} points, got {got}")
        return feats

    def _voxelised_pair(self, source: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
        """Checked and voxelised ``source`` / ``target``, each required to keep at least three points."""
        src, tgt = self._checked_preprocess_pair(source, target)
        if src.shape[0] < 3 or tgt.shape[0] < 3:
            raise InsufficientPointsError(
                f"after voxel downsampling at {self.voxel_size} m the clouds have {src.shape[0]} and {tgt.shape[0]} "
                "points; need >= 3 each (use a smaller voxel_size for small objects)"
            )
        return src, tgt

    def head_loss(
        self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor
    ) -> Tensor:
        """The backbone's own supervised loss (subclasses: DGR's, DHVR's, PointDSC's)."""
        raise NotImplementedError(f"{type(self).__name__} must implement head_loss")

    def descriptor_loss(self, result: RegistrationResult, T_target_source: Tensor) -> Tensor:
        """FCGF's hardest-contrastive loss on ``extras['source_features']`` / ``['target_features']`` with
        positives within ``descriptor_radius_voxels * voxel_size`` under ``T_target_source`` (zero if none)."""
        src, tgt = result.source_points, result.target_points
        f_src, f_tgt = result.extras["source_features"], result.extras["target_features"]
        pairs = positive_pairs(src, tgt, T_target_source, self.descriptor_radius_voxels * self.voxel_size)
        if pairs.shape[0] == 0:
            return f_src.sum() * 0.0
        # Fixed seed: the sampled positives/negatives are part of the loss definition, not hidden global state.
        return hardest_contrastive_loss(f_src, f_tgt, pairs, generator=torch.Generator().manual_seed(0))

    def primary_loss(
        self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor
    ) -> Tensor:
        """:meth:`head_loss` + ``descriptor_weight`` x :meth:`descriptor_loss` (the latter skipped at weight 0)."""
        loss = self.head_loss(source, target, result, T_target_source)
        if self.descriptor_weight > 0:
            loss = loss + self.descriptor_weight * self.descriptor_loss(result, T_target_source)
        return loss
