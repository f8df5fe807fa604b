"""PointDSC (XuyangBai/PointDSC) on pcr-tta's registration protocol: native module or an official-interface one.

:class:`PointDSCAdapter` wraps either

* the native :class:`pcr_tta.backbones.pointdsc.PointDSC` (one network pass per registration), or
* any ``nn.Module`` with the official interface — ``forward({'corr_pos' [B,N,6], 'src_keypts' [B,N,3],
  'tgt_keypts' [B,N,3], optional 'testing'})`` returning ``final_trans`` ``[B,4,4]`` (source -> target) and
  ``final_labels`` ``[B,N]`` (logits without ``'testing'``, 0/1 with it) and, in training mode, ``M`` — e.g. the
  official ``models.PointDSC.PointDSC`` imported from a checkout. Such a module is called twice per
  registration: once without ``'testing'`` (differentiable confidence logits and ``M``) and once, without
  gradient, with ``'testing'`` (NMS seeds + refinement for the transform);

plus an optional feature encoder ((N, 3) points -> (N, C) features, e.g. FCGF) used for 1-NN matching. Without an
encoder, register given correspondences with :meth:`PointDSCAdapter.register_correspondences`.

Transforms are 4x4 homogeneous, ``y = R x + t``, ``T_target_source``; points are metres.
"""

from __future__ import annotations

import inspect
import json
import os
import re
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from pcr_tta._checks import check_state_dict
from pcr_tta.backbones.pointdsc import PointDSC, PointDSCModel, make_corr_pos, pointdsc_loss
from pcr_tta.matching import MatchMode
from pcr_tta.protocol import inlier_labels
from pcr_tta.types import RegistrationResult

from ._checkpoint import CheckpointError, load_checkpoint

__all__ = ["PointDSCAdapter"]

#: PointDSC constructor arguments that the official ``config.json`` may carry.
_CONFIG_KEYS = ("in_dim", "num_layers", "num_channels", "num_iterations", "ratio", "inlier_threshold", "sigma_d", "k",
                "nms_radius")


class _NoEncoder(nn.Module):
    def forward(self, points: Tensor) -> Tensor:
        raise RuntimeError(
            "this PointDSCAdapter has no feature encoder, so it cannot match raw clouds: pass encoder=... (e.g. "
            "pcr_tta.backbones.fcgf.FCGFEncoder) or call register_correspondences(src_pts, tgt_pts, corr)"
        )


class PointDSCAdapter(PointDSCModel):
    """PointDSC (native or official-interface module) + an optional encoder as a registration model.

    Stages as in :class:`~pcr_tta.backbones.pointdsc.PointDSCModel`: voxel downsampling, ``encoder``, one-way NN
    matching capped at ``max_correspondences`` by feature distance, PointDSC confidence (``reject``), PointDSC's
    seeded hypotheses + refinement (``procrustes``).

    Args:
        pointdsc: a native :class:`PointDSC` or an ``nn.Module`` with the official dict interface.
        encoder: ``(N, 3) -> (N, C)`` feature module, or ``None`` (correspondences must then be given).
        voxel_size: preprocessing voxel, metres.
        match_mode: ``"nn"`` (official), ``"mutual"`` or ``"bidirectional"``.
        max_correspondences: cap on correspondences (PointDSC is O(K²) in memory).
        inlier_threshold: metres, for training labels; default: ``pointdsc.inlier_threshold`` or 0.10.

    Raises:
        TypeError: ``pointdsc`` is not an ``nn.Module`` or ``encoder`` is neither a module nor ``None``.
    """

    def __init__(
        self,
        pointdsc: nn.Module,
        encoder: nn.Module | None = None,
        *,
        voxel_size: float = 0.05,
        match_mode: MatchMode = "nn",
        max_correspondences: int | None = 5000,
        inlier_threshold: float | None = None,
    ) -> None:
        if not isinstance(pointdsc, nn.Module):
            raise TypeError(
                f"pointdsc must be an nn.Module (native PointDSC or one with the official dict interface), got "
                f"{type(pointdsc).__name__}"
            )
        if encoder is not None and not isinstance(encoder, nn.Module):
            raise TypeError(f"encoder must be an nn.Module or None, got {type(encoder).__name__}")
        native = isinstance(pointdsc, PointDSC)
        # PointDSCModel builds a native PointDSC when given None; build nothing for a foreign module.
        super().__init__(
            encoder if encoder is not None else _NoEncoder(),
            pointdsc if native else PointDSC(num_layers=0, num_channels=2),
            voxel_size=voxel_size,
            match_mode=match_mode,
            max_correspondences=max_correspondences,
        )
        if not native:
            self.pointdsc = pointdsc
        threshold = inlier_threshold if inlier_threshold is not None else getattr(pointdsc, "inlier_threshold", 0.10)
        self.inlier_threshold = float(threshold)
        self.has_encoder = encoder is not None

    @property
    def is_native(self) -> bool:
        """Whether the wrapped module is the native :class:`PointDSC` (single-pass, features exposed)."""
        return isinstance(self.pointdsc, PointDSC)

    # ------------------------------------------------------------------------------------------- stages
    def reject(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        """Confidence logits ``(K,)`` (official module: ``final_labels`` of a forward without ``'testing'``)."""
        if self.is_native:
            return super().reject(src_pts, tgt_pts, corr)
        return self._official(src_pts, tgt_pts, corr, testing=False)["final_labels"][0]

    def procrustes(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, weights: Tensor) -> Tensor:
        """``T_target_source`` (4x4) from PointDSC's hypotheses + refinement.

        The native module seeds by ``weights``; an official module seeds by its own confidence (it has no way to
        take weights), so ``weights`` is ignored there.
        """
        if self.is_native:
            return super().procrustes(src_pts, tgt_pts, corr, weights)
        with torch.no_grad():
            return self._official(src_pts, tgt_pts, corr, testing=True)["final_trans"][0]

    def register_correspondences(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> RegistrationResult:
        """Register given correspondences ``corr`` ``(K, 2)`` between ``(N, 3)`` / ``(M, 3)`` points (metres)."""
        if self.is_native:
            return super().register_correspondences(src_pts, tgt_pts, corr)
        train_out = self._official(src_pts, tgt_pts, corr, testing=False)
        with torch.no_grad():
            test_out = self._official(src_pts, tgt_pts, corr, testing=True)
        extras: dict[str, Any] = {"final_labels": test_out["final_labels"][0].detach()}
        if train_out.get("M") is not None:
            extras["M"] = train_out["M"][0]
        return RegistrationResult(
            transform=test_out["final_trans"][0],
            correspondences=corr,
            inlier_logits=train_out["final_labels"][0],
            source_points=src_pts,
            target_points=tgt_pts,
            extras=extras,
        )

    def head_loss(
        self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor
    ) -> Tensor:
        """PointDSC's loss (confidence BCE + SpectralMatchingLoss), from ``extras['corr_features']`` or ``['M']``."""
        if "M" not in result.extras:
            return super().head_loss(source, target, result, T_target_source)
        src = result.source_points if result.source_points is not None else source
        tgt = result.target_points if result.target_points is not None else target
        labels = inlier_labels(src, tgt, result.correspondences, T_target_source, self.inlier_threshold)
        return pointdsc_loss(result.inlier_logits, result.extras["M"], labels.to(result.inlier_logits.dtype))

    # ------------------------------------------------------------------------------------ introspection
    def adaptable_modules(self) -> dict[str, nn.Module]:
        """Inner modules whose parameters test-time adaptation or fine-tuning may update, by dotted name.

        ``"encoder"`` (the ``"shared"`` group, adapted by auxiliary losses) when an encoder is present, then the
        PointDSC parts (the ``"primary"`` group): ``"pointdsc.encoder"`` (SCNonlocal) and
        ``"pointdsc.classification"`` for the native module, or every child module of an official one.
        ``sigma_spat`` is a fixed hyper-parameter and ``sigma`` a bare parameter, so neither is listed.
        """
        out: dict[str, nn.Module] = {}
        if self.has_encoder:
            out["encoder"] = self.encoder
        for name, module in self.pointdsc.named_children():
            if any(p.requires_grad for p in module.parameters()):
                out[f"pointdsc.{name}"] = module
        return out

    # -------------------------------------------------------------------------------------- checkpoints
    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike,
        encoder: nn.Module | None = None,
        sha256: str | None = None,
        *,
        config: str | os.PathLike | dict[str, Any] | None = None,
        voxel_size: float = 0.05,
        match_mode: MatchMode = "nn",
        max_correspondences: int | None = 5000,
        map_location: Any = "cpu",
        **pointdsc_kwargs: Any,
    ) -> "PointDSCAdapter":
        """Build a native PointDSC from an official ``model_best.pkl`` (bare state_dict) and wrap it.

        ``in_dim``, ``num_layers`` and ``num_channels`` are read from the weights' shapes unless given; the
        thresholds (``inlier_threshold``, ``sigma_d``, ``k``, …) come from ``pointdsc_kwargs``, else from
        ``config`` (the release's ``config.json`` path or a dict), else the 3DMatch defaults. The load is strict.

        Two testing settings are not in the release's ``config.json``; unless given they follow the official test
        scripts (``evaluation/test_3DMatch.py``, ``test_KITTI.py``), so upstream weights give upstream outputs:

        * ``nms_radius = inlier_threshold`` (0.10 m on 3DMatch, 0.6 m on KITTI);
        * ``refine_threshold`` (τ of the post-refinement) = 0.10 if ``inlier_threshold == 0.10``, else 1.2 (the
          official ``post_refinement`` hard-codes this; 1.2 m on KITTI).

        Args:
            path: checkpoint file (``snapshot/PointDSC_3DMatch_release/models/model_best.pkl``).
            encoder: feature encoder for matching raw clouds (optional).
            sha256: expected hex digest of the file (verified before loading).
            config: official ``config.json`` (path or dict); unknown keys are ignored.
            voxel_size, match_mode, max_correspondences: as in :class:`PointDSCAdapter`.
            map_location: forwarded to :func:`torch.load`.
            **pointdsc_kwargs: :class:`PointDSC` constructor arguments (override ``config`` and the rules above).

        Raises:
            CheckpointError: unreadable file, digest mismatch, or keys/shapes that do not match PointDSC (the
                message lists the missing and unexpected keys).
        """
        state = load_checkpoint(path, sha256=sha256, map_location=map_location)
        if "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
        try:
            check_state_dict(state, f"{path}: PointDSC state_dict")
        except (TypeError, ValueError) as exc:
            raise CheckpointError(str(exc)) from None
        kwargs = _read_config(config)
        kwargs.update(_architecture_from_state(state))
        kwargs.update(pointdsc_kwargs)
        kwargs = _official_test_settings(kwargs)
        module = PointDSC(**kwargs)
        own = module.state_dict()
        missing = [key for key in own if key not in state]
        unexpected = [key for key in state if key not in own]
        wrong_shape = [
            f"{key}: checkpoint {tuple(state[key].shape)} vs model {tuple(own[key].shape)}"
            for key in own
            if key in state and isinstance(state[key], Tensor) and state[key].shape != own[key].shape
        ]
        if missing or unexpected or wrong_shape:
            parts = []
            for label, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong_shape)):
                if keys:
                    shown = ", ".join(keys[:8]) + (f", … ({len(keys) - 8} more)" if len(keys) > 8 else "")
                    parts.append(f"{label} ({len(keys)}): {shown}")
            raise CheckpointError(
                f"checkpoint {path} does not match PointDSC({', '.join(f'{k}={v}' for k, v in sorted(kwargs.items()))})"
                f" — " + "; ".join(parts)
            )
        module.load_state_dict(state, strict=True)
        return cls(module, encoder, voxel_size=voxel_size, match_mode=match_mode,
                   max_correspondences=max_correspondences)

    # ---------------------------------------------------------------------------------------- internals
    def _official(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, *, testing: bool) -> dict[str, Any]:
        s, t = self._keypoints(src_pts, tgt_pts, corr)
        data: dict[str, Any] = {"corr_pos": make_corr_pos(s, t), "src_keypts": s, "tgt_keypts": t}
        if testing:
            data["testing"] = True
        out = self.pointdsc(data)
        if not isinstance(out, dict) or "final_trans" not in out or "final_labels" not in out:
            got = sorted(out) if isinstance(out, dict) else type(out).__name__
            raise TypeError(
                f"{type(self.pointdsc).__name__}.forward must return a dict with final_trans [B,4,4] and "
                f"final_labels [B,N] (the official PointDSC interface), got {got}"
            )
        T, labels = out["final_trans"], out["final_labels"]
        if tuple(T.shape) != (1, 4, 4) or tuple(labels.shape) != (1, s.shape[1]):
            raise ValueError(
                f"official PointDSC output has final_trans {tuple(T.shape)} and final_labels {tuple(labels.shape)}; "
                f"expected (1, 4, 4) and (1, {s.shape[1]})"
            )
        return out


def _official_test_settings(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Fill ``nms_radius`` and ``refine_threshold`` as the official test scripts do, unless already set."""
    out = dict(kwargs)
    threshold = out.get("inlier_threshold", inspect.signature(PointDSC).parameters["inlier_threshold"].default)
    out.setdefault("nms_radius", threshold)
    # models/PointDSC.py post_refinement: τ = 0.10 for 3DMatch (inlier_threshold 0.10), else 1.2 (KITTI).
    out.setdefault("refine_threshold", 0.10 if threshold == 0.10 else 1.2)
    return out


def _architecture_from_state(state: dict[str, Any]) -> dict[str, int]:
    arch: dict[str, int] = {}
    w = state.get("encoder.layer0.weight")
    if isinstance(w, Tensor) and w.dim() == 3:
        arch["num_channels"], arch["in_dim"] = int(w.shape[0]), int(w.shape[1])
    layers = [int(m.group(1)) for key in state if (m := re.match(r"encoder\.blocks\.PointCN_layer_(\d+)\.", key))]
    if layers:
        arch["num_layers"] = max(layers) + 1
    return arch


def _read_config(config: str | os.PathLike | dict[str, Any] | None) -> dict[str, Any]:
    if config is None:
        return {}
    if not isinstance(config, dict):
        path = Path(config)
        try:
            config = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise CheckpointError(f"cannot read PointDSC config {path}: {err}") from err
        if not isinstance(config, dict):
            raise CheckpointError(f"PointDSC config {path} is not a JSON object")
    return {key: config[key] for key in _CONFIG_KEYS if key in config}
