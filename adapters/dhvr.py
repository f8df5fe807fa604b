"""Adapter mapping DHVR (Deep Hough Voting) onto pcr-tta's registration protocol.

Accepts either

* the native pure-PyTorch :class:`pcr_tta.backbones.dhvr.DHVRModel`, or
* an object with the official ``DHVR`` interface (a plain class): attributes ``feature_extractor`` (DHVR's FCGF
  wrapper with ``extract_feature(xyz, coords, feats) -> (F, xyz_down)``, or any ``(N, 3) -> (N, C)`` module),
  ``refine_model`` (the 6-D refiner) and a method ``register(pcd0, pcd1)``.

For an official object the adapter runs pcr-tta's Hough pipeline on the object's own networks. A MinkowskiEngine
refiner is fed a 6-D SparseTensor of the vote counts through a shim; MinkowskiEngine is imported only when that
refiner is called. The official DHVR module is never imported (its ``knn`` module creates faiss GPU resources at
import time), and its ``register`` -- which drops into ``pdb.set_trace()`` on any exception -- runs only through
the explicit :meth:`DHVRAdapter.official_register`.

:meth:`DHVRAdapter.from_checkpoint` loads the official Lightning checkpoint (``model.``-prefixed ``SimpleNetBN``
weights) strictly into the pure-PyTorch :class:`~pcr_tta.backbones.dhvr.DHVRSparseRefiner` and the FCGF weights
DHVR uses (``fcgf_checkpoint=``, e.g. ``2019-08-16_19-21-47.pth``) into the native FCGF -- no MinkowskiEngine,
faiss or CUDA -- and runs upstream's pipeline with upstream's test settings
(:meth:`~pcr_tta.backbones.dhvr.DHVRConfig.upstream`).

Transforms are ``T_target_source`` (4x4, ``y = R x + t``, source -> target, metres).
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from pcr_tta._checks import check_state_dict
from pcr_tta.backbones.dhvr import DHVRConfig, DHVRModel, DHVRSparseRefiner, HoughRefiner, official_refiner_state_dict_shapes
from pcr_tta.matching import nearest_neighbors
from pcr_tta.types import RegistrationResult

from ._checkpoint import CheckpointError, load_checkpoint, strip_prefix
from ._common import DelegatingAdapter, has_minkowski_kernels, load_graph_net, official_transform
from .dgr import import_minkowski, is_minkowski_module

__all__ = ["DHVRAdapter"]


class _ExtractFeatureEncoder(nn.Module):
    """(N, 3) points -> (N, C) features via DHVR's ``feature_extractor.extract_feature`` (no gradient)."""

    def __init__(self, extractor: Any, voxel_size: float) -> None:
        super().__init__()
        self.extractor = extractor
        self.voxel_size = voxel_size
        inner = getattr(extractor, "model", None)
        if isinstance(inner, nn.Module):
            self.net = inner  # registered so its parameters are visible to adaptation and parameter groups

    def forward(self, points: Tensor) -> Tensor:
        xyz = points.detach().to(torch.float64).cpu().numpy()
        feats, xyz_down = self.extractor.extract_feature(xyz, None, None)
        feats = torch.as_tensor(feats.detach() if isinstance(feats, Tensor) else np.asarray(feats))
        xyz_down = torch.as_tensor(np.asarray(xyz_down.cpu() if isinstance(xyz_down, Tensor) else xyz_down))
        # The extractor voxelises again (possibly reordering rows); map its rows back onto ours.
        idx, dist = nearest_neighbors(points.detach().to(torch.float64).cpu(), xyz_down.to(torch.float64))
        if bool((dist > 1e-3 * self.voxel_size).any()):
            raise ValueError(
                f"feature_extractor.extract_feature dropped {int((dist > 1e-3 * self.voxel_size).sum())} of "
                f"{points.shape[0]} points; its voxel size must equal the adapter's ({self.voxel_size} m)"
            )
        return feats[idx].to(device=points.device, dtype=points.dtype)


class _MinkowskiRefiner(nn.Module):
    """(B, 6) bin coordinates + (B,) counts -> (B,) logits through DHVR's official 6-D sparse refiner."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, coords: Tensor, counts: Tensor) -> Tensor:
        ME = import_minkowski(f"DHVR's 6-D refiner ({type(self.net).__name__})")
        bcoords = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1).int()
        out = self.net(ME.SparseTensor(counts.float().unsqueeze(1), coordinates=bcoords))
        return out.features_at_coordinates(bcoords.float()).reshape(-1).to(counts.dtype)


def _looks_official_dhvr(obj: Any) -> bool:
    return hasattr(obj, "feature_extractor") and hasattr(obj, "refine_model") and callable(getattr(obj, "register", None))


def _unwrap(module: nn.Module) -> nn.Module:
    if isinstance(module, _MinkowskiRefiner):
        return module.net
    if isinstance(module, _ExtractFeatureEncoder):
        return getattr(module, "net", module)
    return module


class DHVRAdapter(DelegatingAdapter):
    """DHVR on pcr-tta's protocol (native :class:`~pcr_tta.backbones.dhvr.DHVRModel` or an official object).

    All stages delegate to an inner :class:`DHVRModel` (``self.model``); its ``encoder`` is the ``"shared"`` group.
    ``inlier_logits`` are DHVR pseudo logits (agreement with the Hough estimate, no gradient); see
    :mod:`pcr_tta.backbones.dhvr` for what is differentiable.

    Args:
        model: a ``DHVRModel`` or an object with ``feature_extractor``, ``refine_model`` and ``register``.
        voxel_size: metres, for an official object (default: its ``voxel_size``, else 0.05).
        config: :class:`~pcr_tta.backbones.dhvr.DHVRConfig` for an official object (default: DHVR's values, with
            ``num_trial``, ``r_binsize`` and ``t_binsize`` read from the object when present).
    """

    match_mode = "bidirectional"

    def __init__(self, model: Any, *, voxel_size: float | None = None, config: DHVRConfig | None = None) -> None:
        super().__init__()
        self.official: Any = None
        if isinstance(model, DHVRAdapter):
            model = model.model
        if isinstance(model, DHVRModel):
            inner = model
        elif _looks_official_dhvr(model):
            voxel = float(voxel_size if voxel_size is not None else getattr(model, "voxel_size", 0.05))
            fe = model.feature_extractor
            if isinstance(fe, nn.Module) and not is_minkowski_module(fe):
                encoder: nn.Module = fe
            elif callable(getattr(fe, "extract_feature", None)):
                encoder = _ExtractFeatureEncoder(fe, voxel)
            else:
                raise TypeError(
                    "official DHVR object: feature_extractor must have extract_feature(xyz, coords, feats) or be an "
                    f"(N, 3) -> (N, C) torch.nn.Module, got {type(fe).__name__}"
                )
            ref = model.refine_model
            if not isinstance(ref, nn.Module):
                raise TypeError(f"official DHVR object: refine_model must be a torch.nn.Module, got {type(ref).__name__}")
            refiner = _MinkowskiRefiner(ref) if is_minkowski_module(ref) else ref
            if config is None:
                config = DHVRConfig(
                    num_trial=int(getattr(model, "num_trial", DHVRConfig.num_trial)),
                    r_binsize=float(getattr(model, "r_binsize", DHVRConfig.r_binsize)),
                    t_binsize=float(getattr(model, "t_binsize", DHVRConfig.t_binsize)),
                )
            inner = DHVRModel(encoder, refiner, voxel_size=voxel, config=config)
            self.official = model
        else:
            raise TypeError(
                "DHVRAdapter needs a pcr_tta.backbones.dhvr.DHVRModel or an object with the official DHVR interface "
                f"(attributes feature_extractor, refine_model and a register(pcd0, pcd1) method); got {type(model).__name__}"
            )
        self.model = inner
        self.max_correspondences = inner.max_correspondences
        self.inlier_threshold = inner.inlier_threshold
        self.differentiable_rejection = inner.differentiable_rejection

    # ------------------------------------------------------------------------------------------- stages
    def forward(self, source: Tensor, target: Tensor, generator: torch.Generator | None = None) -> RegistrationResult:
        """Register ``source`` ``(N, 3)`` onto ``target`` ``(M, 3)`` with pcr-tta's Hough pipeline."""
        return self.model(source, target, generator)

    def adaptable_modules(self) -> dict[str, nn.Module]:
        """The networks adaptation may update: ``{"encoder": feature network, "refiner": vote refiner}``."""
        return {"encoder": _unwrap(self.model.encoder), "refiner": _unwrap(self.model.refiner)}

    def official_register(self, pcd0: Any, pcd1: Any) -> Tensor:
        """Run the official object's ``register(pcd0, pcd1)`` (float64 ``(4, 4)``); native: ``forward``'s transform.

        Beware: the official ``register`` enters ``pdb.set_trace()`` on any exception (blocking a batch job).
        """
        if self.official is None:
            return self._native_register(pcd0, pcd1)
        T = self.official.register(pcd0, pcd1)
        if isinstance(T, tuple):  # DHVR's training module expects (T, time); tolerate both
            T = T[0]
        return official_transform(T)

    # ------------------------------------------------------------------------------------------ checkpoints
    def checkpoint_dict(self) -> dict[str, Any]:
        """The refiner in DHVR's Lightning layout: ``{"state_dict": {"model.<key>": tensor}}``."""
        sd = _unwrap(self.model.refiner).state_dict()
        return {"state_dict": {f"model.{k}": v for k, v in sd.items()}}

    @classmethod
    def from_checkpoint(
        cls,
        path: str | PathLike,
        sha256: str | None = None,
        trusted: bool = False,
        *,
        encoder: nn.Module | None = None,
        fcgf_checkpoint: str | PathLike | None = None,
        fcgf_sha256: str | None = None,
        voxel_size: float = 0.05,
        config: DHVRConfig | None = None,
        map_location: Any = "cpu",
    ) -> "DHVRAdapter":
        """Build a native DHVR model from a Lightning checkpoint (refiner weights under ``state_dict`` with a
        ``model.`` prefix, stripped with :func:`~pcr_tta.adapters._checkpoint.strip_prefix`).

        * Refiner: official weights (``*.kernel`` tensors of DHVR's 6-D ``SimpleNetBN``) load strictly into a
          :class:`~pcr_tta.backbones.dhvr.DHVRSparseRefiner` (widths read from the shapes, every key and shape
          checked); weights of the k-NN :class:`~pcr_tta.backbones.dhvr.HoughRefiner` load into that.
        * Encoder: DHVR checkpoints hold only the refiner. Pass ``encoder=`` (any ``(N, 3) -> (N, C)`` module) or
          ``fcgf_checkpoint=`` (an official FCGF/DGR file, loaded strictly into the native FCGF at ``voxel_size``;
          its EasyDict config needs ``trusted=True``).
        * Settings: ``config`` if given; for an official refiner :meth:`DHVRConfig.upstream`, else defaults.

        Raises:
            ValueError: neither ``encoder`` nor ``fcgf_checkpoint`` given.
            CheckpointError: not a Lightning/refiner checkpoint, or refiner weights whose keys or shapes do not
                match (strict loading).
        """
        if encoder is None and fcgf_checkpoint is None:
            raise ValueError(
                "DHVR checkpoints contain only the Hough refiner; pass encoder=... (an (N, 3) -> (N, C) module) or "
                "fcgf_checkpoint=... (the FCGF weights DHVR uses, e.g. 2019-08-16_19-21-47.pth)"
            )
        ckpt = load_checkpoint(path, sha256=sha256, trusted=trusted, map_location=map_location)
        sd = ckpt.get("state_dict", ckpt)
        if not isinstance(sd, Mapping):
            raise CheckpointError(f"{path}: 'state_dict' is a {type(sd).__name__}, expected a mapping")
        sd = strip_prefix(sd, "model.", drop_others=True)
        if not sd:
            raise CheckpointError(f"{path}: no 'model.'-prefixed keys; not a DHVR Lightning checkpoint")
        if has_minkowski_kernels(sd):
            refiner: nn.Module = _load_sparse_refiner(sd, path)
        else:
            refiner = load_graph_net(
                sd, HoughRefiner, path=path, what="the refiner state_dict", official="an official DHVR one"
            )
        if encoder is None:
            from pcr_tta.backbones.fcgf import FCGFEncoder

            try:
                encoder = FCGFEncoder.from_official_checkpoint(fcgf_checkpoint, voxel_size, sha256=fcgf_sha256,
                                                               trusted=trusted)
            except CheckpointError:
                raise
            except ValueError as exc:
                raise CheckpointError(f"{fcgf_checkpoint}: not an FCGF ResUNetBN2C checkpoint: {exc}") from exc
        if config is None:
            config = DHVRConfig.upstream() if isinstance(refiner, DHVRSparseRefiner) else DHVRConfig()
        return cls(DHVRModel(encoder, refiner, voxel_size=voxel_size, config=config))


def _load_sparse_refiner(sd: Mapping[str, Any], path: Any) -> DHVRSparseRefiner:
    """DHVR's ``SimpleNetBN`` weights, sized from their shapes and loaded strictly."""
    try:
        check_state_dict(sd, f"{path}: DHVR refiner state_dict")
    except (TypeError, ValueError) as exc:
        raise CheckpointError(str(exc)) from None
    try:
        k1, in_channels, c1 = sd["conv1.kernel"].shape
        c2, c3 = int(sd["conv2.kernel"].shape[2]), int(sd["conv3.kernel"].shape[2])
        t3, t2, t1 = (int(sd[f"conv{i}_tr.kernel"].shape[2]) for i in (3, 2, 1))
        out_channels = int(sd["final.kernel"].shape[-1])
    except (KeyError, ValueError, IndexError, AttributeError) as exc:
        raise CheckpointError(
            f"{path}: the refiner state_dict is not DHVR's SimpleNetBN: missing or malformed {exc} "
            f"(keys: {sorted(sd)[:6]}...)"
        ) from exc
    k = round(int(k1) ** (1 / 6))
    expected = official_refiner_state_dict_shapes(int(in_channels), out_channels, k, (int(c1), c2, c3), (t1, t2, t3))
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    wrong = [f"{n}: {tuple(sd[n].shape)} != {s}" for n, s in expected.items() if n in sd and tuple(sd[n].shape) != s]
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: the refiner state_dict does not match DHVR's 6-D SimpleNetBN layout: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}, wrong shapes {wrong[:5]}"
        )
    refiner = DHVRSparseRefiner(int(in_channels), out_channels, conv1_kernel_size=k, channels=(int(c1), c2, c3),
                                tr_channels=(t1, t2, t3))
    refiner.load_state_dict(dict(sd), strict=True)
    return refiner
