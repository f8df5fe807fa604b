"""Shared plumbing of the native backbones that voxelise, then encode points with a feature network.

:class:`VoxelEncoderModel` holds what DGR, DHVR and PointDSC models have in common: the ``encoder`` module
(``(N, 3)`` points in metres -> ``(N, C)`` features), the preprocessing ``voxel_size`` (metres), the encoder's
feature dimension and the checked ``preprocess`` / ``encode`` stages. Transforms are ``T_target_source`` (4x4,
``y = R x + t``, source -> target).
"""

from __future__ import annotations

from torch import Tensor, nn

from ..data.preprocessing import voxel_downsample
from ..geometry import InsufficientPointsError
from ..protocol import RegistrationModel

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
