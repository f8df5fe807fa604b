"""Plumbing shared by the adapters that wrap an inner native model (DGR, DHVR).

:class:`DelegatingAdapter` forwards every protocol stage to ``self.model`` (a native
:class:`~pcr_tta.protocol.RegistrationModel` built around the wrapped networks) and exposes its ``voxel_size`` /
``feature_dim``; :func:`official_transform` checks what an official ``register`` returned. Transforms are
``T_target_source`` (4x4, ``y = R x + t``, source -> target, metres).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from pcr_tta._checks import check_state_dict
from pcr_tta.protocol import RegistrationModel
from pcr_tta.types import RegistrationResult

from ._checkpoint import CheckpointError

__all__ = ["DelegatingAdapter", "has_minkowski_kernels", "load_graph_net", "official_method", "official_transform"]


def _as_points(points: Any) -> Tensor:
    return points if isinstance(points, Tensor) else torch.as_tensor(np.asarray(points, dtype=np.float32))


def official_transform(T: Any) -> Tensor:
    """An official ``register``'s 4x4 result (tensor or array) as a float64 CPU ``(4, 4)`` tensor.

    Raises:
        ValueError: the result is not ``(4, 4)``.
    """
    T = torch.as_tensor(np.asarray(T.detach().cpu() if isinstance(T, Tensor) else T, dtype=np.float64))
    if T.shape != (4, 4):
        raise ValueError(f"official register returned shape {tuple(T.shape)}, expected (4, 4)")
    return T


def has_minkowski_kernels(state_dict: Mapping[str, Any]) -> bool:
    """Whether ``state_dict`` holds MinkowskiEngine convolution weights (``*.kernel``), which the k-NN graph
    approximations cannot load."""
    return any(str(k).endswith(".kernel") for k in state_dict)


def load_graph_net(
    state_dict: Mapping[str, Any], net_cls: type[nn.Module], *, path: Any, what: str, official: str, **kwargs: Any
) -> nn.Module:
    """Build ``net_cls`` (a stem + ``blocks.<i>`` graph network) sized from ``state_dict`` and load it strictly.

    Args:
        state_dict: the network's weights (keys without any checkpoint prefix).
        net_cls: called as ``net_cls(channels=..., num_layers=..., **kwargs)``.
        path: the checkpoint file, named in errors.
        what: how errors name the state dict (e.g. ``"'state_dict_inlier'"``).
        official: how errors name the official layout it is not (e.g. ``"an official DGR state_dict"``).

    Raises:
        CheckpointError: no ``stem.weight`` (not this architecture), or the weights do not fit, are not tensors,
            are integer or are not finite.
    """
    try:
        check_state_dict(state_dict, f"{path}: {what}")
    except (TypeError, ValueError) as exc:
        raise CheckpointError(str(exc)) from None
    if "stem.weight" not in state_dict:
        raise CheckpointError(f"{path}: {what} is neither a {net_cls.__name__} nor {official}")
    channels = int(state_dict["stem.weight"].shape[0])
    num_layers = len({str(k).split(".")[1] for k in state_dict if str(k).startswith("blocks.")})
    net = net_cls(channels=channels, num_layers=num_layers, **kwargs)
    try:
        net.load_state_dict(dict(state_dict))
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: {what} does not fit {net_cls.__name__}: {exc}") from exc
    return net


class DelegatingAdapter(RegistrationModel):
    """Base of adapters whose stages all run on an inner native model ``self.model`` (its encoder is shared)."""

    shared_modules = ("model.encoder",)
    model: RegistrationModel

    @property
    def encoder_split_module(self) -> str | None:  # type: ignore[override]
        inner = self.model.encoder_split_module
        return None if inner is None else "model." + inner

    @property
    def voxel_size(self) -> float:
        """Voxel size of the pipeline, metres."""
        return self.model.voxel_size

    @property
    def feature_dim(self) -> int:
        """Encoder output channels (AttributeError when the encoder does not say)."""
        return self.model.feature_dim

    # ------------------------------------------------------------------------------------------- stages
    def preprocess(self, points: Tensor) -> Tensor:
        return self.model.preprocess(points)

    def encode(self, points: Tensor) -> Tensor:
        return self.model.encode(points)

    def match(self, src_feats: Tensor, tgt_feats: Tensor) -> Tensor:
        return self.model.match(src_feats, tgt_feats)

    def reject(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor) -> Tensor:
        return self.model.reject(src_pts, tgt_pts, corr)

    def procrustes(self, src_pts: Tensor, tgt_pts: Tensor, corr: Tensor, weights: Tensor) -> Tensor:
        return self.model.procrustes(src_pts, tgt_pts, corr, weights)

    def primary_loss(self, source: Tensor, target: Tensor, result: RegistrationResult, T_target_source: Tensor) -> Tensor:
        return self.model.primary_loss(source, target, result, T_target_source)

    def _native_register(self, source: Any, target: Any) -> Tensor:
        """``official_register`` for a native model: ``forward``'s transform (no gradient, float64 ``(4, 4)``).

        Arrays become float32 tensors; tensors are used as given.
        """
        with torch.no_grad():
            return self.model(_as_points(source), _as_points(target)).transform.detach().to(torch.float64)


def official_method(
    kind: str,
    *,
    preset: str,
    checkpoint: str | os.PathLike[str] | None,
    tta: bool,
    voxel_size: float | None = None,
    seed: int | None = 0,
    fcgf_checkpoint: str | os.PathLike[str] | None = None,
    trusted: bool | str = "configs",
    config: Any = None,
    **wrapper_options: Any,
) -> Callable[[Any], RegistrationResult]:
    """A ``pair -> RegistrationResult`` callable around an official DGR or DHVR checkpoint (the CLI's ``dgr`` /
    ``dhvr`` methods), inside a :class:`~pcr_tta.TTAWrapper`.

    Args:
        kind: ``"dgr"`` or ``"dhvr"``.
        preset: the CLI preset (unused: the voxel size belongs to the weights).
        checkpoint: the official file (DGR: ``ResUNetBN2C-feat32-*.pth``; DHVR: the Lightning refiner checkpoint).
        tta: adapt per pair (the auxiliary heads are freshly initialised: official files carry none).
        voxel_size: metres. DGR: must equal the checkpoint's (it is read from there); DHVR: default 0.05, the
            voxel size of its released 3DMatch weights.
        seed: the wrapper's seed.
        fcgf_checkpoint: DHVR only: the FCGF file DHVR is used with (its checkpoint holds only the refiner).
        trusted: forwarded to :func:`~pcr_tta.adapters._checkpoint.load_checkpoint`; the default ``"configs"``
            accepts the EasyDict configs the official files pickle without running any pickled code.
        config: a :class:`~pcr_tta.backbones.dgr.DGRConfig` / :class:`~pcr_tta.backbones.dhvr.DHVRConfig`
            (default: upstream's settings).
        **wrapper_options: :class:`~pcr_tta.TTAWrapper` keywords (``steps=``, ``lr=``, ``aux_tasks=`` ...).

    Raises:
        ValueError: no checkpoint, an unknown ``kind``, a voxel size contradicting the weights, or (DHVR) no
            ``fcgf_checkpoint``.
    """
    from pcr_tta.wrapper import TTAWrapper

    if checkpoint is None:
        raise ValueError(f"method {kind!r} needs a checkpoint: the official {kind.upper()} weights file")
    if kind == "dgr":
        from .dgr import DGRAdapter

        adapter: RegistrationModel = DGRAdapter.from_checkpoint(checkpoint, trusted=trusted, config=config)
        if voxel_size is not None and abs(float(voxel_size) - adapter.voxel_size) > 1e-9:
            raise ValueError(
                f"voxel_size {voxel_size} contradicts the checkpoint's {adapter.voxel_size} m (DGR's weights are "
                "trained at one voxel size); leave it unset"
            )
    elif kind == "dhvr":
        from .dhvr import DHVRAdapter

        if fcgf_checkpoint is None:
            raise ValueError(
                "method 'dhvr' needs fcgf_checkpoint=...: DHVR's checkpoint holds only the refiner, FCGF comes from "
                "its own file (e.g. 2019-08-16_19-21-47.pth)"
            )
        adapter = DHVRAdapter.from_checkpoint(
            checkpoint, fcgf_checkpoint=fcgf_checkpoint, trusted=trusted,
            voxel_size=0.05 if voxel_size is None else float(voxel_size), config=config,
        )
    else:
        raise ValueError(f"kind must be 'dgr' or 'dhvr', got {kind!r}")
    wrapper = TTAWrapper(adapter, seed=0 if seed is None else int(seed), **wrapper_options)
    if tta:
        warnings.warn(
            f"method {kind!r} with TTA: official checkpoints carry no auxiliary heads, so the auxiliary tasks start "
            "from random initialisation (meta-train them with MetaAuxTrainer for the paper's setting)",
            RuntimeWarning,
            stacklevel=3,
        )
    wrapper.eval()

    def run(pair: Any) -> RegistrationResult:
        return wrapper(pair) if tta else wrapper.register(pair)

    run.wrapper = wrapper  # type: ignore[attr-defined]
    return run
