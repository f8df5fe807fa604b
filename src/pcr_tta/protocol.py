"""The registration-model contract that every backbone and adapter fulfils.

A registration model estimates ``T_target_source`` (4x4, ``y = R x + t``, mapping the source cloud onto the target
cloud) in four stages::

    preprocess -> encode -> match -> reject -> procrustes
    (no grad)    (N, C)    (K, 2)   (K,)       (4, 4)

Subclasses implement at least :meth:`RegistrationModel.encode` and :meth:`RegistrationModel.reject`; the defaults
for matching (mutual nearest neighbours in feature space), Procrustes (weighted Kabsch with sigmoid weights) and the
primary loss (inlier BCE + rotation/translation error) follow DGR.

Parameters are partitioned into named groups so test-time adaptation and training can select them by name:

* ``"shared"`` — the encoder, shared with the auxiliary tasks (modules named in :attr:`shared_modules`);
* ``"primary"`` — everything else in the model (rejection head, solver parameters).

Auxiliary heads live in the auxiliary tasks, not in the model (group ``"auxiliary"`` of :class:`~pcr_tta.TTAWrapper`).
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._checks import check_points, check_preprocessed_points, check_same_device_dtype, check_transform
from .geometry import InsufficientPointsError, apply_transform, rotation_error_rad, weighted_procrustes
from .matching import MatchMode, match_features
from .types import RegistrationResult

__all__ = ["RegistrationModel", "inlier_labels", "EncodeLevel"]

#: Where an encoder pass can be split (see :meth:`RegistrationModel.encode_prefix`).
EncodeLevel = Literal["geometry", "tail"]


def inlier_labels(src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, T_target_source: Tensor, threshold: float) -> Tensor:
    """Ground-truth inlier labels ``(K,)`` float: 1 where ``||T s_i - t_j|| < threshold`` (metres)."""
    T = T_target_source.to(src_pts.dtype)
    residual = (apply_transform(T, src_pts[corr[:, 0]]) - tgt_pts[corr[:, 1]]).norm(dim=1)
    return (residual < threshold).to(src_pts.dtype)


class RegistrationModel(nn.Module):
    """Base class for models that register a source cloud onto a target cloud.

    Class attributes configure the defaults:

    Attributes:
        shared_modules: names of child modules forming the ``"shared"`` (encoder) parameter group.
        match_mode: default feature matching (``"mutual"``, ``"nn"`` or ``"bidirectional"``).
        max_correspondences: cap on correspondences kept by :meth:`match` (``None``: all).
        inlier_threshold: metres; a correspondence is an inlier when its residual under the ground truth is below
            it (labels for :meth:`primary_loss` and the correspondence auxiliary task).
        weight_threshold: weights at or below this are dropped in :meth:`procrustes` (DGR uses 0.05).
        translation_loss_weight: weight of the translation error (metres) against rotation error (radians).
        differentiable_rejection: whether :meth:`reject`'s logits carry a gradient to the model's parameters.
            ``False`` for models whose logits are read off a hard estimate (DHVR's pseudo logits, from residuals
            under the Hough peak): auxiliary tasks that read only :meth:`reject` are then constants of the
            parameters, and test-time adaptation leaves them out (see
            :meth:`~pcr_tta.auxiliary.AuxiliaryTask.differentiable_for`).
    """

    shared_modules: ClassVar[tuple[str, ...]] = ("encoder",)
    match_mode: MatchMode = "mutual"
    max_correspondences: int | None = None
    inlier_threshold: float = 0.10
    weight_threshold: float = 0.0
    translation_loss_weight: float = 1.0
    differentiable_rejection: bool = True

    # ----------------------------------------------------------------------------------------------- stages
    def preprocess(self, points: Tensor) -> Tensor:
        """Non-differentiable preprocessing (e.g. voxel downsampling): ``(N, 3) -> (N', 3)``. Default: identity.

        The features returned by :meth:`encode` belong to the points returned here, row for row.
        """
        return points

    def encode(self, points: Tensor) -> Tensor:
        """Per-point features: ``(N, 3)`` float, metres -> ``(N, C)``; row ``i`` describes ``points[i]``."""
        raise NotImplementedError(f"{type(self).__name__} must implement encode(points) -> (N, C) features")

    # ------------------------------------------------------------------------------- encoder split (optional)
    # Test-time adaptation runs the encoder on the same clouds at every step. These hooks let it compute the part
    # of a pass that cannot change across steps once per call. The contract is exact:
    # ``encode_suffix(encode_prefix(p, level), level)`` equals ``encode(p)`` bit for bit.

    #: Name of the child module (dotted) whose ``encode_prefix`` / ``encode_suffix`` / ``tail_parameters``
    #: implement :meth:`encode` split in two, or ``None``. Set it only where ``encode(p)`` is exactly
    #: ``<module>(p)`` (e.g. :class:`~pcr_tta.backbones.FCGFEncoder`); the split is used when the module has them.
    encoder_split_module: ClassVar[str | None] = None

    def _split_encoder(self) -> tuple[str, nn.Module] | None:
        name = self.encoder_split_module
        if name is None:
            return None
        module = self.get_submodule(name)
        if all(callable(getattr(module, a, None)) for a in ("encode_prefix", "encode_suffix", "tail_parameters")):
            return name, module
        return None

    def encoder_tail(self) -> list[str]:
        """Names (as in :meth:`named_parameters`) of the parameters used after the ``"tail"`` split point.

        The prefix before it depends only on the other parameters, so when only these (and non-encoder
        parameters) adapt, the prefix is computed once per cloud. ``[]``: the encoder has no tail split.
        """
        split = self._split_encoder()
        if split is None:
            return []
        name, module = split
        return [f"{name}.{n}" for n in module.tail_parameters()]

    def encode_prefix(self, points: Tensor, level: EncodeLevel) -> Any:
        """The part of :meth:`encode` before the split point ``level``:

        * ``"geometry"``: parameter-free work on the coordinates (voxelisation and kernel maps, k-NN graphs).
          Without a split encoder: the points themselves.
        * ``"tail"``: everything before the :meth:`encoder_tail` parameters (``NotImplementedError`` when
          :meth:`encoder_tail` is empty).
        """
        split = self._split_encoder()
        if split is not None:
            return split[1].encode_prefix(points, level)
        if level == "geometry":
            return points
        raise NotImplementedError(f"{type(self).__name__} has no encoder tail split")

    def encode_suffix(self, state: Any, level: EncodeLevel) -> Tensor:
        """Finish an encoder pass from :meth:`encode_prefix`'s ``state``: ``(N, C)`` features of its points."""
        split = self._split_encoder()
        if split is not None:
            return split[1].encode_suffix(state, level)
        if level == "geometry":
            return self.encode(state)
        raise NotImplementedError(f"{type(self).__name__} has no encoder tail split")

    def match(self, src_feats: Tensor, tgt_feats: Tensor) -> Tensor:
        """Correspondences ``(K, 2)`` int64 ``(source_index, target_index)`` from ``(N, C)`` / ``(M, C)`` features."""
        return match_features(src_feats, tgt_feats, mode=self.match_mode, max_correspondences=self.max_correspondences)

    def reject(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        """Inlier logits ``(K,)`` for correspondences ``corr`` ``(K, 2)`` between ``(N, 3)`` and ``(M, 3)`` points."""
        raise NotImplementedError(f"{type(self).__name__} must implement reject(src_pts, tgt_pts, corr) -> (K,)")

    def procrustes(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, weights: Tensor) -> Tensor:
        """``T_target_source`` (4x4, ``y = R x + t``) from weighted correspondences.

        If fewer than three correspondences carry weight the top-weighted ones are used instead (a fit is always
        produced; :meth:`forward` records the fallback in ``extras["procrustes_fallback"]``).
        """
        s, t = src_pts[corr[:, 0]], tgt_pts[corr[:, 1]]
        try:
            return weighted_procrustes(s, t, weights, weight_threshold=self.weight_threshold).transform
        except InsufficientPointsError:
            if corr.shape[0] < 3:
                raise
            top = weights.detach().topk(min(corr.shape[0], 16)).indices
            return weighted_procrustes(s[top], t[top], weights[top].clamp_min(1e-6)).transform

    # ---------------------------------------------------------------------------------------------- forward
    def forward(self, source: Tensor, target: Tensor) -> RegistrationResult:
        """Register ``source`` ``(N, 3)`` onto ``target`` ``(M, 3)`` (metres); returns ``T_target_source``."""
        src, tgt = self._checked_preprocess_pair(source, target)
        f_src, f_tgt, corr = self._encode_and_match(src, tgt)
        logits = self.reject(src, tgt, corr)
        T = self.procrustes(src, tgt, corr, torch.sigmoid(logits))
        return RegistrationResult(
            transform=T,
            correspondences=corr,
            inlier_logits=logits,
            source_points=src,
            target_points=tgt,
            extras={"source_features": f_src, "target_features": f_tgt},
        )

    def _checked_preprocess_pair(self, source: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
        """Validate ``(N, 3)`` / ``(M, 3)`` inputs and preprocess both outside autograd (the start of every forward)."""
        check_points(source, "source")
        check_points(target, "target")
        check_same_device_dtype(source, target, "source", "target")
        # Preprocessing selects points; no parameter should receive gradient through it.
        with torch.no_grad():
            src, tgt = self.preprocess(source), self.preprocess(target)
        check_preprocessed_points(src, "source")
        check_preprocessed_points(tgt, "target")
        return src, tgt

    def _encode_and_match(self, src: Tensor, tgt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Features of both clouds and their correspondences ``(K, 2)``, requiring ``K >= 3`` (enough to fit)."""
        f_src, f_tgt = self.encode(src), self.encode(tgt)
        corr = self.match(f_src, f_tgt)
        if corr.shape[0] < 3:
            raise InsufficientPointsError(f"feature matching produced {corr.shape[0]} correspondences; need >= 3")
        return f_src, f_tgt, corr

    # ----------------------------------------------------------------------------------------------- losses
    def primary_loss(
        self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor
    ) -> Tensor:
        """Supervised loss: inlier BCE (labels from ``T_target_source`` at :attr:`inlier_threshold`) plus
        rotation error (radians) + ``translation_loss_weight`` x translation error (metres) of the estimate.

        The BCE is class-balanced so the rare inliers of a hard pair are not drowned by outliers.
        """
        check_transform(T_target_source, "T_target_source")
        src = result.source_points if result.source_points is not None else source
        tgt = result.target_points if result.target_points is not None else target
        corr, logits = result.correspondences, result.inlier_logits
        labels = inlier_labels(src, tgt, corr, T_target_source, self.inlier_threshold)
        pos = labels.sum()
        neg = labels.numel() - pos
        pos_weight = (neg / pos.clamp_min(1.0)).clamp(max=100.0).detach()
        bce = F.binary_cross_entropy_with_logits(logits, labels, pos_weight=pos_weight)
        T_gt = T_target_source.to(result.transform.dtype)
        rot = rotation_error_rad(result.transform, T_gt)
        trans = (result.transform[:3, 3] - T_gt[:3, 3]).norm()
        return bce + rot + self.translation_loss_weight * trans

    # ------------------------------------------------------------------------------------- parameter groups
    def parameter_groups(self) -> dict[str, list[str]]:
        """Names (as in :meth:`named_parameters`) of the ``"shared"`` and ``"primary"`` parameters."""
        shared, primary = [], []
        prefixes = tuple(m + "." for m in self.shared_modules)
        for name, _ in self.named_parameters():
            (shared if name.startswith(prefixes) else primary).append(name)
        return {"shared": shared, "primary": primary}
