"""Small result and sample types shared across pcr-tta.

Transforms are 4x4 homogeneous matrices, column convention ``y = R x + t``, mapping the *source* frame into the
*target* frame (``T_target_source``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

__all__ = ["RegistrationPair", "RegistrationResult", "GroundTruthAccessError"]


class GroundTruthAccessError(RuntimeError):
    """Raised when code that must be self-supervised (an auxiliary task, test-time adaptation) reads ground truth."""


@dataclass
class RegistrationPair:
    """One registration sample.

    Attributes:
        source: ``(N, 3)`` float32 source cloud, metres.
        target: ``(M, 3)`` float32 target cloud, metres.
        T_target_source: ``(4, 4)`` float64 ground truth mapping source into target (``target ≈ R source + t``),
            or ``None`` when unknown. It must be rigid: ``R^T R = I``, ``det R = +1``, last row ``[0, 0, 0, 1]``.
        meta: free-form description (``name``, ``scene``, ``domain``, ``overlap``, origin files, …).

    Raises:
        TypeError / ValueError: at construction, for clouds that are not finite dense ``(N, 3)`` floating tensors,
            or a ground truth that is not a rigid transform (scaled, sheared, reflected, NaN, bad last row).
    """

    source: Tensor
    target: Tensor
    T_target_source: Tensor | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Imported here: _checks imports geometry, which must stay importable without this module.
        from ._checks import check_points, check_rigid_transform

        check_points(self.source, "RegistrationPair.source", min_points=1)
        check_points(self.target, "RegistrationPair.target", min_points=1)
        # object.__getattribute__: the guarded subclass refuses reads of the ground truth by design.
        T = object.__getattribute__(self, "T_target_source")
        if T is not None:
            check_rigid_transform(T, "RegistrationPair.T_target_source")
        if not isinstance(self.meta, dict):
            raise TypeError(f"RegistrationPair.meta must be a dict, got {type(self.meta).__name__}")

    @property
    def name(self) -> str:
        return str(self.meta.get("name", "pair"))

    def without_ground_truth(self) -> "RegistrationPair":
        """A copy whose ground-truth field raises :class:`GroundTruthAccessError` on access.

        Test-time adaptation and auxiliary tasks receive pairs like this, so a leak of the ground truth into a
        self-supervised path fails loudly instead of silently inflating results.
        """
        return _GuardedPair(self.source, self.target, None, dict(self.meta))

    def to(self, device: torch.device | str) -> "RegistrationPair":
        gt = self.T_target_source
        return replace(
            self,
            source=self.source.to(device),
            target=self.target.to(device),
            T_target_source=None if gt is None else gt.to(device),
        )


class _GuardedPair(RegistrationPair):
    def __getattribute__(self, item: str) -> Any:
        if item == "T_target_source":
            raise GroundTruthAccessError(
                "ground truth was read on a self-supervised path (auxiliary task or test-time adaptation)"
            )
        return super().__getattribute__(item)

    def to(self, device: torch.device | str) -> "RegistrationPair":
        return _GuardedPair(self.source.to(device), self.target.to(device), None, dict(self.meta))


@dataclass
class RegistrationResult:
    """Output of a registration model's forward pass.

    Attributes:
        transform: ``(4, 4)`` estimated ``T_target_source`` (``y = R x + t``, source → target), input dtype.
        correspondences: ``(K, 2)`` int64 indices ``(source_index, target_index)`` into the clouds the model
            registered (after its own preprocessing; see ``source_points`` / ``target_points``).
        inlier_logits: ``(K,)`` inlier logits of the correspondences.
        source_points: ``(N', 3)`` the source points the correspondence indices refer to.
        target_points: ``(M', 3)`` the target points the correspondence indices refer to.
        extras: anything a backbone wants to add (features, hypotheses, timings, …).
    """

    transform: Tensor
    correspondences: Tensor
    inlier_logits: Tensor
    source_points: Tensor | None = None
    target_points: Tensor | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def rotation(self) -> Tensor:
        """``(3, 3)`` rotation of :attr:`transform`."""
        return self.transform[:3, :3]

    @property
    def translation(self) -> Tensor:
        """``(3,)`` translation of :attr:`transform`, metres."""
        return self.transform[:3, 3]

    @property
    def inlier_ratio(self) -> float:
        """Fraction of correspondences the rejector calls inliers (logit > 0)."""
        if self.inlier_logits.numel() == 0:
            return 0.0
        return float((self.inlier_logits.detach() > 0).float().mean())

    def numpy(self):
        """The transform as a float64 numpy 4x4 (for Open3D and other classical tools)."""
        return self.transform.detach().to(torch.float64).cpu().numpy()
