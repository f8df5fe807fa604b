"""Adapter mapping DGR (Deep Global Registration) onto pcr-tta's registration protocol.

Accepts either

* the native pure-PyTorch :class:`pcr_tta.backbones.dgr.DGRModel`, or
* an object with the official ``DeepGlobalRegistration`` interface (a plain class, not an ``nn.Module``):
  attributes ``fcgf_model``, ``inlier_model``, ``voxel_size`` and a method ``register(xyz0, xyz1) -> 4x4``.

For an official object the adapter runs pcr-tta's DGR pipeline (voxelise, FCGF, one-way NN, inlier logits, guarded
weighted Procrustes / RANSAC safeguard) on the object's *own* networks, so test-time adaptation updates those
modules in place. Networks built on MinkowskiEngine are fed SparseTensors through small shims; MinkowskiEngine is
imported only when such a network is actually called (never at import time), with an error saying what to install.
``official_register`` calls the object's own ``register`` unchanged.

:meth:`DGRAdapter.from_checkpoint` loads an official DGR file (``ResUNetBN2C-feat32-3dmatch-v0.05.pth`` etc.:
FCGF ``state_dict``, 6-D ``state_dict_inlier``, pickled EasyDict ``config``) strictly into the pure-PyTorch
networks -- no MinkowskiEngine, CPU or GPU -- and runs upstream's pipeline with upstream's settings
(:meth:`~pcr_tta.backbones.dgr.DGRConfig.upstream`).

Transforms are ``T_target_source`` (4x4, ``y = R x + t``, source -> target, metres).
"""

from __future__ import annotations

import importlib
import sys as _sys
from collections.abc import Mapping
from os import PathLike
from typing import Any

import torch
from torch import Tensor, nn

from pcr_tta.backbones.dgr import DGRConfig, DGRSparseInlierNet, DGRModel, KNNGraphInlierNet
from pcr_tta.backbones.dgr import voxel_correspondence_coordinates
from pcr_tta.types import RegistrationResult

from ._checkpoint import CheckpointError, load_checkpoint
from ._common import DelegatingAdapter, has_minkowski_kernels, load_graph_net, official_transform

__all__ = ["DGRAdapter", "is_minkowski_module", "import_minkowski"]

_ME_INSTALL = (
    "MinkowskiEngine is not installed. {what} is a MinkowskiEngine network and needs it: install it "
    "(pip install MinkowskiEngine; it needs a CUDA toolchain, or a CPU_ONLY build, see "
    "https://github.com/NVIDIA/MinkowskiEngine), or use the pure-PyTorch native backbone instead."
)


def is_minkowski_module(module: Any) -> bool:
    """True if ``module``'s class derives from a MinkowskiEngine class (checked by module name, without importing)."""
    return any(getattr(c, "__module__", "").startswith("MinkowskiEngine") for c in type(module).__mro__)


def import_minkowski(what: str = "this network") -> Any:
    """Import MinkowskiEngine lazily, raising an ``ImportError`` that says what needs it and what to install."""
    try:
        return importlib.import_module("MinkowskiEngine")
    except ImportError as exc:
        raise ImportError(_ME_INSTALL.format(what=what)) from exc


class _MinkowskiFCGF(nn.Module):
    """(N, 3) points -> (N, C) features through an official MinkowskiEngine FCGF network."""

    def __init__(self, net: nn.Module, voxel_size: float) -> None:
        super().__init__()
        self.net, self.voxel_size = net, voxel_size

    def forward(self, points: Tensor) -> Tensor:
        ME = import_minkowski(f"the FCGF model ({type(self.net).__name__})")
        coords = torch.floor(points.detach() / self.voxel_size).int()
        bcoords = ME.utils.batched_coordinates([coords], device=points.device)
        feats = torch.ones(points.shape[0], 1, dtype=torch.float32, device=points.device)
        out = self.net(ME.SparseTensor(feats, coordinates=bcoords))
        # Query by coordinates: MinkowskiEngine may reorder rows internally.
        return out.features_at_coordinates(bcoords.float()).to(points.dtype)


class _MinkowskiInlier(nn.Module):
    """Correspondences -> (K,) logits through DGR's official MinkowskiEngine 6-D ConvNet, fed upstream's input
    (``[batch | floor(src / v) | floor(tgt / v)]``, ones or ``cos(xyz)`` features)."""

    takes_points = True

    def __init__(self, net: nn.Module, feature_type: str = "ones") -> None:
        super().__init__()
        if feature_type not in ("ones", "coords"):
            raise ValueError(f"inlier_feature_type must be 'ones' or 'coords', got {feature_type!r}")
        self.net, self.feature_type = net, feature_type

    def forward(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, voxel_size: float) -> Tensor:
        ME = import_minkowski(f"DGR's 6-D inlier ConvNet ({type(self.net).__name__})")
        q = voxel_correspondence_coordinates(src_pts, tgt_pts, corr, voxel_size).int()
        bcoords = torch.cat([torch.zeros_like(q[:, :1]), q], dim=1)
        if self.feature_type == "ones":
            feats = torch.ones(q.shape[0], 1, device=q.device)
        else:
            feats = torch.cat([torch.cos(src_pts[corr[:, 0]]), torch.cos(tgt_pts[corr[:, 1]])], dim=1).float()
        out = self.net(ME.SparseTensor(feats, coordinates=bcoords))
        return out.features_at_coordinates(bcoords.float()).reshape(-1).to(src_pts.dtype)


def _looks_official_dgr(obj: Any) -> bool:
    return all(hasattr(obj, a) for a in ("fcgf_model", "inlier_model", "voxel_size")) and callable(
        getattr(obj, "register", None)
    )


def _unwrap(module: nn.Module) -> nn.Module:
    return module.net if isinstance(module, (_MinkowskiFCGF, _MinkowskiInlier)) else module


def _cfg_get(cfg: Any, key: str, default: Any = None) -> Any:
    if isinstance(cfg, Mapping):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


class DGRAdapter(DelegatingAdapter):
    """DGR on pcr-tta's protocol (native :class:`~pcr_tta.backbones.dgr.DGRModel` or an official-interface object).

    All stages delegate to an inner :class:`DGRModel` (``self.model``); its ``encoder`` is the ``"shared"``
    parameter group.

    Args:
        model: a ``DGRModel`` or an object with ``fcgf_model``, ``inlier_model``, ``voxel_size``, ``register``.
        voxel_size: overrides the official object's ``voxel_size`` (metres); ignored for a native model.
        config: :class:`~pcr_tta.backbones.dgr.DGRConfig` for an official object (default: DGR's values).
        inlier_feature_type: input features of an official MinkowskiEngine inlier net (``"ones"`` or
            ``"coords"``, DGR's ``inlier_feature_type``).

    Raises:
        TypeError: ``model`` is neither, or its networks are not ``nn.Module`` s.
    """

    match_mode = "nn"

    def __init__(
        self,
        model: Any,
        *,
        voxel_size: float | None = None,
        config: DGRConfig | None = None,
        inlier_feature_type: str = "ones",
    ) -> None:
        super().__init__()
        self.official: Any = None
        if isinstance(model, DGRAdapter):
            model = model.model
        if isinstance(model, DGRModel):
            inner = model
        elif _looks_official_dgr(model):
            for attr in ("fcgf_model", "inlier_model"):
                if not isinstance(getattr(model, attr), nn.Module):
                    raise TypeError(f"official DGR object: {attr} must be a torch.nn.Module, got "
                                    f"{type(getattr(model, attr)).__name__}")
            voxel = float(voxel_size if voxel_size is not None else model.voxel_size)
            enc = model.fcgf_model
            enc = _MinkowskiFCGF(enc, voxel) if is_minkowski_module(enc) else enc
            inl = model.inlier_model
            inl = _MinkowskiInlier(inl, inlier_feature_type) if is_minkowski_module(inl) else inl
            inner = DGRModel(enc, inl, voxel_size=voxel, config=config)
            self.official = model
        else:
            raise TypeError(
                "DGRAdapter needs a pcr_tta.backbones.dgr.DGRModel or an object with the official "
                "DeepGlobalRegistration interface (attributes fcgf_model, inlier_model, voxel_size and a "
                f"register(xyz0, xyz1) method); got {type(model).__name__}"
            )
        self.model = inner
        self.max_correspondences = inner.max_correspondences
        self.weight_threshold = inner.weight_threshold
        self.inlier_threshold = inner.inlier_threshold
        self.translation_loss_weight = inner.translation_loss_weight

    # ------------------------------------------------------------------------------------------- stages
    def forward(self, source: Tensor, target: Tensor) -> RegistrationResult:
        """Register ``source`` ``(N, 3)`` onto ``target`` ``(M, 3)`` with pcr-tta's DGR pipeline."""
        return self.model(source, target)

    def refine(self, result: RegistrationResult, source: Tensor | None = None, target: Tensor | None = None) -> RegistrationResult:
        """ICP refinement (non-differentiable), see :meth:`DGRModel.refine`."""
        return self.model.refine(result, source, target)

    def adaptable_modules(self) -> dict[str, nn.Module]:
        """The networks test-time adaptation may update: ``{"encoder": FCGF, "inlier": inlier net}``.

        For an official object these are its own ``fcgf_model`` / ``inlier_model`` (updated in place).
        """
        return {"encoder": _unwrap(self.model.encoder), "inlier": _unwrap(self.model.inlier_net)}

    def official_register(self, xyz0: Any, xyz1: Any) -> Tensor:
        """Run the official object's own ``register(xyz0, xyz1)``; returns a float64 ``(4, 4)`` tensor.

        For a native model this is ``forward(...).transform`` (detached, float64).
        """
        if self.official is None:
            return self._native_register(xyz0, xyz1)
        return official_transform(self.official.register(xyz0, xyz1))

    # ------------------------------------------------------------------------------------------ checkpoints
    def checkpoint_dict(self) -> dict[str, Any]:
        """This model in DGR's checkpoint layout: ``state_dict`` (encoder), ``state_dict_inlier``, ``config``.

        ``config`` is a plain dict (``voxel_size`` and upstream's model keys, or the k-NN head's ``inlier_k``), so
        the file loads with ``torch.load(weights_only=True)``. With a :class:`DGRSparseInlierNet` and the native FCGF
        the file has upstream's layout and key names. Save it with ``torch.save(adapter.checkpoint_dict(), path)``.
        """
        cfg: dict[str, Any] = {"voxel_size": self.voxel_size}
        inlier = _unwrap(self.model.inlier_net)
        if isinstance(inlier, KNNGraphInlierNet):
            cfg.update(inlier_k=inlier.k, inlier_offset_scale=inlier.offset_scale)
        inlier_sd = inlier.state_dict()
        if isinstance(inlier, DGRSparseInlierNet):
            cfg.update(inlier_model="ResUNetBN2C", inlier_feature_type=inlier.feature_type,
                       inlier_conv1_kernel_size=inlier.net.conv1_kernel_size, bn_momentum=inlier.net.norm1.bn.momentum)
            inlier_sd = inlier.official_state_dict()
        encoder = _unwrap(self.model.encoder)
        # The native FCGF wraps the official-layout ResUNetBN2C in `.net`; DGR's file stores the bare network.
        fcgf = importlib.import_module("pcr_tta.backbones.fcgf") if "pcr_tta.backbones.fcgf" in _sys.modules else None
        if fcgf is not None and isinstance(encoder, getattr(fcgf, "FCGFEncoder", ())):
            encoder = encoder.net
            cfg.update(feat_model="ResUNetBN2C", feat_model_n_out=encoder.out_channels,
                       feat_conv1_kernel_size=encoder.conv1_kernel_size, normalize_feature=encoder.normalize_feature)
        return {
            "state_dict": encoder.state_dict(),
            "state_dict_inlier": inlier_sd,
            "config": cfg,
        }

    @classmethod
    def from_checkpoint(
        cls,
        path: str | PathLike,
        sha256: str | None = None,
        trusted: bool = False,
        *,
        encoder: nn.Module | None = None,
        inlier_net: nn.Module | None = None,
        config: DGRConfig | None = None,
        map_location: Any = "cpu",
    ) -> "DGRAdapter":
        """Build a native DGR model from a checkpoint in DGR's layout (official files included).

        Layout: top-level ``state_dict`` (FCGF), ``state_dict_inlier`` (inlier net), ``config`` (``voxel_size``
        etc.; official files pickle an EasyDict, which needs ``trusted=True``).

        * Encoder: ``encoder`` if given (used as is; the checkpoint's ``state_dict`` is then ignored), otherwise the
          native FCGF ``ResUNetBN2C`` loaded strictly with ``state_dict``.
        * Inlier net: ``inlier_net`` if given (used as is). Otherwise official weights (``*.kernel`` tensors, the
          6-D ``ResUNetBN2C``) load strictly into a :class:`DGRSparseInlierNet` (``inlier_feature_type`` and
          ``bn_momentum`` from the config); weights of the k-NN head load into a :class:`KNNGraphInlierNet`.
        * Settings: ``config`` if given; for an official inlier net :meth:`DGRConfig.upstream` (upstream's
          ``register``: GlobalRegistration and ICP on), else :class:`DGRConfig` defaults.

        Args:
            path: checkpoint file.
            sha256: expected hex digest, verified before unpickling.
            trusted: allow the pickled EasyDict config (only for files you trust).
            encoder: optional encoder module ``(N, 3) -> (N, C)``.
            inlier_net: optional inlier network ``(K, 6) -> (K,)``.
            config: optional :class:`DGRConfig`.
            map_location: forwarded to ``torch.load``.

        Raises:
            CheckpointError: not a DGR-layout file, missing ``voxel_size``, an unsupported ``inlier_model`` /
                ``feat_model``, or weights whose keys or shapes do not match (strict loading).
            ImportError: no ``encoder`` given and ``pcr_tta.backbones.fcgf`` is unavailable.
        """
        ckpt = load_checkpoint(path, sha256=sha256, trusted=trusted, map_location=map_location)
        missing = [k for k in ("state_dict", "state_dict_inlier") if k not in ckpt]
        if missing:
            raise CheckpointError(
                f"{path} is not a DGR checkpoint: missing {missing} (DGR stores FCGF under 'state_dict' and the "
                f"inlier net under 'state_dict_inlier'); top-level keys: {sorted(map(str, ckpt))}"
            )
        cfg = ckpt.get("config") or {}
        voxel_size = _cfg_get(cfg, "voxel_size")
        if voxel_size is None:
            raise CheckpointError(f"{path}: the checkpoint config has no 'voxel_size'")
        if inlier_net is None:
            inlier_net = _load_inlier(ckpt["state_dict_inlier"], cfg, path)
        if encoder is None:
            encoder = _load_fcgf(ckpt["state_dict"], cfg, path)
        if config is None:
            config = DGRConfig.upstream() if isinstance(inlier_net, DGRSparseInlierNet) else DGRConfig()
        return cls(DGRModel(encoder, inlier_net, voxel_size=float(voxel_size), config=config))


def _load_inlier(state_dict: Mapping[str, Any], cfg: Any, path: Any) -> nn.Module:
    if has_minkowski_kernels(state_dict):
        name = _cfg_get(cfg, "inlier_model", "ResUNetBN2C")
        if name != "ResUNetBN2C":
            raise CheckpointError(
                f"{path}: inlier_model {name!r} is not supported; the official DGR checkpoints use 'ResUNetBN2C'"
            )
        feature_type = str(_cfg_get(cfg, "inlier_feature_type", "ones"))
        try:
            return DGRSparseInlierNet.from_official_state_dict(
                dict(_strip_module(state_dict)), feature_type=feature_type,
                bn_momentum=float(_cfg_get(cfg, "bn_momentum", 0.05)),
            )
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: 'state_dict_inlier' is not DGR's 6-D ResUNetBN2C: {exc}") from exc
    return load_graph_net(
        state_dict,
        KNNGraphInlierNet,
        path=path,
        what="'state_dict_inlier'",
        official="an official DGR state_dict",
        k=int(_cfg_get(cfg, "inlier_k", 16)),
        offset_scale=float(_cfg_get(cfg, "inlier_offset_scale", 4.0)),
    )


def _strip_module(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    # DataParallel checkpoints prefix every key with "module."
    return {(k[len("module."):] if str(k).startswith("module.") else k): v for k, v in state_dict.items()}


def _load_fcgf(state_dict: Mapping[str, Any], cfg: Any, path: Any) -> nn.Module:
    # Current configs name the FCGF model feat_model; legacy (pre-DGR FCGF) ones name it model.
    name = _cfg_get(cfg, "feat_model", _cfg_get(cfg, "model", "ResUNetBN2C"))
    if name != "ResUNetBN2C":
        raise CheckpointError(f"{path}: feat_model {name!r} is not supported (the official checkpoints use 'ResUNetBN2C')")
    try:
        fcgf = importlib.import_module("pcr_tta.backbones.fcgf")
    except ImportError as exc:
        raise ImportError(
            f"{path}: loading DGR's FCGF weights needs the native FCGF backbone pcr_tta.backbones.fcgf, which is not "
            "available in this installation; pass encoder=... to supply your own encoder"
        ) from exc
    normalize = _cfg_get(cfg, "normalize_feature", None)
    try:
        net = fcgf.from_official_state_dict(
            dict(state_dict), normalize_feature=None if normalize is None else bool(normalize)
        )
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: 'state_dict' is not an FCGF ResUNetBN2C: {exc}") from exc
    for keys, actual in ((("feat_conv1_kernel_size", "conv1_kernel_size"), net.conv1_kernel_size),
                         (("feat_model_n_out", "model_n_out"), net.out_channels)):
        declared = next((_cfg_get(cfg, k) for k in keys if _cfg_get(cfg, k) is not None), None)
        if declared is not None and int(declared) != actual:
            raise CheckpointError(f"{path}: the config says {keys[0]}={declared} but 'state_dict' has {actual}")
    config = fcgf.FCGFConfig(
        voxel_size=float(_cfg_get(cfg, "voxel_size")), out_channels=net.out_channels,
        conv1_kernel_size=net.conv1_kernel_size, normalize_feature=net.normalize_feature,
        channels=(net.conv1.out_channels, net.conv2.out_channels, net.conv3.out_channels, net.conv4.out_channels),
        tr_channels=(net.conv1_tr.out_channels, net.conv2_tr.out_channels, net.conv3_tr.out_channels,
                     net.conv4_tr.out_channels),
    )
    return fcgf.FCGFEncoder(config, net)
