"""FCGF's ``ResUNetBN2C`` fully-convolutional geometric feature network on the pure-PyTorch sparse convolution.

The layer names, kernel layouts and BatchNorm placement follow the official MinkowskiEngine model
(chrischoy/FCGF ``model/resunet.py``), so a published checkpoint's ``state_dict`` loads with
``load_state_dict(strict=True)`` and no MinkowskiEngine install. :class:`FCGFEncoder` wraps it as a per-point
encoder ``(N, 3) metres -> (N, C)`` for registration models.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check_points, check_state_dict
from .sparse import (
    SparseBatchNorm,
    SparseConvolution,
    SparseConvolutionTranspose,
    SparseTensor,
    Voxelization,
    cached_voxelize,
    voxelize,
    sparse_cat,
    sparse_relu,
)

__all__ = [
    "FCGFConfig",
    "BasicBlockBN",
    "ResUNetBN2C",
    "FCGFEncoder",
    "from_official_state_dict",
    "load_official_checkpoint",
    "official_state_dict_shapes",
]


@dataclass(frozen=True)
class FCGFConfig:
    """Configuration of :class:`ResUNetBN2C` / :class:`FCGFEncoder`.

    Attributes:
        voxel_size: metres; points are quantised with ``floor(p / voxel_size)`` (5 cm for the 3DMatch checkpoint
            DGR/DHVR/PointDSC use, 2.5 cm for FCGF's best 3DMatch one, 30 cm for KITTI).
        out_channels: feature dimension (32 in every official checkpoint).
        conv1_kernel_size: first convolution's kernel (7 for 3DMatch, 5 for KITTI).
        bn_momentum: PyTorch-style BatchNorm momentum (FCGF uses 0.05).
        normalize_feature: L2-normalise the output features.
        channels: encoder widths at tensor strides 1, 2, 4, 8 (official ``CHANNELS[1:]``).
        tr_channels: decoder widths at strides 1, 2, 4, 8 (official ``TR_CHANNELS[1:]``).
        in_channels: input feature channels (1: constant ones).
    """

    voxel_size: float = 0.05
    out_channels: int = 32
    conv1_kernel_size: int = 7
    bn_momentum: float = 0.05
    normalize_feature: bool = True
    channels: tuple[int, int, int, int] = (32, 64, 128, 256)
    tr_channels: tuple[int, int, int, int] = (64, 64, 64, 128)
    in_channels: int = 1

    def __post_init__(self) -> None:
        if not (self.voxel_size > 0 and math.isfinite(self.voxel_size)):
            raise ValueError(f"voxel_size must be a positive finite number (metres), got {self.voxel_size!r}")
        for name in ("channels", "tr_channels"):
            value = getattr(self, name)
            if len(value) != 4 or any(int(c) < 1 for c in value):
                raise ValueError(f"{name} must be 4 positive widths (strides 1, 2, 4, 8), got {value!r}")
        if self.out_channels < 1 or self.in_channels < 1:
            raise ValueError("out_channels and in_channels must be positive")

    def scaled(self, factor: float) -> FCGFConfig:
        """The same architecture with every hidden width multiplied by ``factor`` (at least 1), for fast tests."""
        if not factor > 0:
            raise ValueError(f"factor must be positive, got {factor!r}")
        scale = lambda cs: tuple(max(1, round(c * factor)) for c in cs)  # noqa: E731
        return replace(self, channels=scale(self.channels), tr_channels=scale(self.tr_channels))

    @classmethod
    def tiny(cls, voxel_size: float = 0.05) -> FCGFConfig:
        """A few-hundred-parameter configuration (widths 4-8, kernel-3 first conv, 8-dim output) for tests."""
        return cls(voxel_size=voxel_size, out_channels=8, conv1_kernel_size=3, channels=(4, 8, 8, 8),
                   tr_channels=(8, 8, 8, 8))


class BasicBlockBN(nn.Module):
    """FCGF's residual block: conv3 → BN → ReLU → conv3 → BN → (+ input) → ReLU; no biases, like the original.

    ``dimension`` is the coordinate dimension (3 for FCGF, 6 for DGR's inlier network).
    """

    def __init__(self, channels: int, bn_momentum: float = 0.05, dimension: int = 3) -> None:
        super().__init__()
        self.conv1 = SparseConvolution(channels, channels, kernel_size=3, dimension=dimension)
        self.norm1 = SparseBatchNorm(channels, momentum=bn_momentum)
        self.conv2 = SparseConvolution(channels, channels, kernel_size=3, dimension=dimension)
        self.norm2 = SparseBatchNorm(channels, momentum=bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = sparse_relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return out.with_feats(F.relu(out.feats + x.feats))


class ResUNetBN2C(nn.Module):
    """FCGF ``ResUNetBN2C``: a 4-level sparse residual U-Net giving one descriptor per voxel.

    Args mirror the official constructor, including the coordinate dimension ``D`` (3 for FCGF; DGR builds its
    inlier network as ``ResUNetBN2C(1, 1, normalize_feature=False, conv1_kernel_size=3, D=6)``, every kernel then
    has ``k^6`` offsets). ``channels`` / ``tr_channels`` override the widths (defaults: the official
    ``[32, 64, 128, 256]`` / ``[64, 64, 64, 128]``), for tiny test configurations.

    Forward: :class:`SparseTensor` at tensor stride 1 with ``(M, in_channels)`` features → :class:`SparseTensor`
    on the same voxels with ``(M, out_channels)`` features (unit L2 norm if ``normalize_feature``).
    """

    def __init__(
        self,
        in_channels: int = 1,
        out_channels: int = 32,
        bn_momentum: float = 0.05,
        normalize_feature: bool = True,
        conv1_kernel_size: int = 7,
        D: int = 3,
        *,
        channels: tuple[int, int, int, int] = (32, 64, 128, 256),
        tr_channels: tuple[int, int, int, int] = (64, 64, 64, 128),
    ) -> None:
        super().__init__()
        if not isinstance(D, int) or D < 1:
            raise ValueError(f"D (coordinate dimension) must be a positive integer, got {D!r}")
        c1, c2, c3, c4 = channels
        t1, t2, t3, t4 = tr_channels
        m = bn_momentum
        self.normalize_feature = normalize_feature
        self.in_channels, self.out_channels, self.D = in_channels, out_channels, D

        def conv(cin: int, cout: int, k: int, stride: int = 1, bias: bool = False) -> SparseConvolution:
            return SparseConvolution(cin, cout, kernel_size=k, stride=stride, bias=bias, dimension=D)

        def up(cin: int, cout: int) -> SparseConvolutionTranspose:
            return SparseConvolutionTranspose(cin, cout, kernel_size=3, stride=2, dimension=D)

        self.conv1 = conv(in_channels, c1, conv1_kernel_size)
        self.norm1 = SparseBatchNorm(c1, momentum=m)
        self.block1 = BasicBlockBN(c1, m, D)
        self.conv2 = conv(c1, c2, 3, stride=2)
        self.norm2 = SparseBatchNorm(c2, momentum=m)
        self.block2 = BasicBlockBN(c2, m, D)
        self.conv3 = conv(c2, c3, 3, stride=2)
        self.norm3 = SparseBatchNorm(c3, momentum=m)
        self.block3 = BasicBlockBN(c3, m, D)
        self.conv4 = conv(c3, c4, 3, stride=2)
        self.norm4 = SparseBatchNorm(c4, momentum=m)
        self.block4 = BasicBlockBN(c4, m, D)

        self.conv4_tr = up(c4, t4)
        self.norm4_tr = SparseBatchNorm(t4, momentum=m)
        self.block4_tr = BasicBlockBN(t4, m, D)
        self.conv3_tr = up(c3 + t4, t3)
        self.norm3_tr = SparseBatchNorm(t3, momentum=m)
        self.block3_tr = BasicBlockBN(t3, m, D)
        self.conv2_tr = up(c2 + t3, t2)
        self.norm2_tr = SparseBatchNorm(t2, momentum=m)
        self.block2_tr = BasicBlockBN(t2, m, D)
        self.conv1_tr = conv(c1 + t2, t1, 1)
        self.final = conv(t1, out_channels, 1, bias=True)

    @property
    def conv1_kernel_size(self) -> int:
        return self.conv1.kernel_size

    #: Child modules after :meth:`forward_trunk` (the 1x1 output convolutions): the encoder's "tail".
    tail_modules: tuple[str, ...] = ("conv1_tr", "final")

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.forward_tail(self.forward_trunk(x))

    def forward_trunk(self, x: SparseTensor) -> SparseTensor:
        """Everything up to the last skip concatenation: stride-1 ``(M, c1 + t2)`` features."""
        if x.stride != 1:
            raise ValueError(f"ResUNetBN2C expects a stride-1 input, got tensor stride {x.stride}")
        # The skip tensors are taken before the trailing ReLU, as in the official code (the block already
        # ends in a ReLU, so this only matters for bit-exactness).
        out_s1 = self.block1(self.norm1(self.conv1(x)))
        out_s2 = self.block2(self.norm2(self.conv2(sparse_relu(out_s1))))
        out_s4 = self.block3(self.norm3(self.conv3(sparse_relu(out_s2))))
        out_s8 = self.block4(self.norm4(self.conv4(sparse_relu(out_s4))))

        out = sparse_relu(self.block4_tr(self.norm4_tr(self.conv4_tr(sparse_relu(out_s8)))))
        out = sparse_relu(self.block3_tr(self.norm3_tr(self.conv3_tr(sparse_cat(out, out_s4)))))
        out = sparse_relu(self.block2_tr(self.norm2_tr(self.conv2_tr(sparse_cat(out, out_s2)))))
        return sparse_cat(out, out_s1)

    def forward_tail(self, trunk: SparseTensor) -> SparseTensor:
        """The 1x1 output convolutions (and normalisation) on :meth:`forward_trunk`'s output."""
        out = sparse_relu(self.conv1_tr(trunk))
        out = self.final(out)
        if self.normalize_feature:
            out = out.with_feats(F.normalize(out.feats, p=2, dim=1))
        return out

    @classmethod
    def from_config(cls, config: FCGFConfig) -> ResUNetBN2C:
        """Build the network described by an :class:`FCGFConfig`."""
        return cls(
            config.in_channels, config.out_channels, config.bn_momentum, config.normalize_feature,
            config.conv1_kernel_size, channels=config.channels, tr_channels=config.tr_channels,
        )


# ------------------------------------------------------------------------------------------------ official weights
def official_state_dict_shapes(
    in_channels: int = 1,
    out_channels: int = 32,
    conv1_kernel_size: int = 7,
    channels: tuple[int, int, int, int] = (32, 64, 128, 256),
    tr_channels: tuple[int, int, int, int] = (64, 64, 64, 128),
    dimension: int = 3,
) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the official MinkowskiEngine ``ResUNetBN2C`` state dict (BatchNorm counters: ``()``).

    Useful to validate a checkpoint before loading it. ``dimension`` is the network's ``D`` (3 for FCGF, 6 for
    DGR's inlier network, whose kernel-3 tensors then have ``3^6 = 729`` rows).
    """
    c1, c2, c3, c4 = channels
    t1, t2, t3, t4 = tr_channels
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(name: str, c: int) -> None:
        for p in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{name}.bn.{p}"] = (c,)
        shapes[f"{name}.bn.num_batches_tracked"] = ()

    k3 = 3**dimension

    def block(name: str, c: int) -> None:
        shapes[f"{name}.conv1.kernel"] = (k3, c, c)
        bn(f"{name}.norm1", c)
        shapes[f"{name}.conv2.kernel"] = (k3, c, c)
        bn(f"{name}.norm2", c)

    k1 = conv1_kernel_size**dimension
    shapes["conv1.kernel"] = (k1, in_channels, c1) if k1 > 1 else (in_channels, c1)
    bn("norm1", c1)
    block("block1", c1)
    for i, (cin, cout) in enumerate([(c1, c2), (c2, c3), (c3, c4)], start=2):
        shapes[f"conv{i}.kernel"] = (k3, cin, cout)
        bn(f"norm{i}", cout)
        block(f"block{i}", cout)
    for i, (cin, cout) in [(4, (c4, t4)), (3, (c3 + t4, t3)), (2, (c2 + t3, t2))]:
        shapes[f"conv{i}_tr.kernel"] = (k3, cin, cout)
        bn(f"norm{i}_tr", cout)
        block(f"block{i}_tr", cout)
    shapes["conv1_tr.kernel"] = (c1 + t2, t1)
    shapes["final.kernel"] = (t1, out_channels)
    shapes["final.bias"] = (1, out_channels)
    return shapes


def _unwrap(sd_or_checkpoint: Mapping[str, Any]) -> tuple[dict[str, Tensor], Mapping[str, Any]]:
    """Split an official checkpoint (``state_dict`` + ``config``) or a bare state dict; strip ``module.``."""
    if not isinstance(sd_or_checkpoint, Mapping):
        raise TypeError(f"expected a state dict or checkpoint dict, got {type(sd_or_checkpoint).__name__}")
    config: Mapping[str, Any] = {}
    sd: Mapping[str, Any] = sd_or_checkpoint
    if "state_dict" in sd_or_checkpoint and isinstance(sd_or_checkpoint["state_dict"], Mapping):
        sd = sd_or_checkpoint["state_dict"]
        cfg = sd_or_checkpoint.get("config")
        config = cfg if isinstance(cfg, Mapping) else (vars(cfg) if hasattr(cfg, "__dict__") else {})
    out: dict[str, Tensor] = {}
    for key, value in sd.items():
        # DataParallel checkpoints prefix every key with "module."
        out[key[len("module.") :] if key.startswith("module.") else key] = value
    return out, config


def from_official_state_dict(
    sd_or_checkpoint: Mapping[str, Any],
    *,
    normalize_feature: bool | None = None,
    bn_momentum: float = 0.05,
    dimension: int = 3,
) -> ResUNetBN2C:
    """Build a :class:`ResUNetBN2C` from an official FCGF/DGR state dict (or the checkpoint dict holding it).

    The layout is identical to MinkowskiEngine's (kernels ``(k^3, in, out)`` with x-fastest offsets, ``(in, out)``
    for kernel size 1, ``final.bias`` ``(1, C)``, BatchNorm under ``.bn``), so no tensor is permuted; the widths
    and the first kernel size are read from the tensor shapes. Weights converted to a z-fastest layout (e.g. for
    WarpConvNet/spconv) must be converted back with :func:`~pcr_tta.backbones.sparse.swap_kernel_xz` first.

    Args:
        sd_or_checkpoint: ``state_dict`` mapping, or a checkpoint dict with ``"state_dict"`` (and optionally
            ``"config"``); a ``module.`` key prefix is removed.
        normalize_feature: override; default: the checkpoint config's ``normalize_feature``, else ``True``.
        bn_momentum: BatchNorm momentum for further training/adaptation (not stored in state dicts).
        dimension: the network's coordinate dimension ``D`` (3 for FCGF, 6 for DGR's ``state_dict_inlier``); it
            cannot be read from the shapes alone (``729 = 3^6 = 9^3``).

    Raises:
        ValueError: a key is missing or unexpected, or a shape disagrees with the official layout.
    """
    sd, config = _unwrap(sd_or_checkpoint)
    check_state_dict(sd, "official FCGF/ResUNetBN2C state_dict")
    try:
        w1 = sd["conv1.kernel"]
        if w1.dim() == 3:
            k3, in_channels, c1 = w1.shape
        elif w1.dim() == 2:
            (in_channels, c1), k3 = w1.shape, 1
        else:
            raise ValueError(f"not an FCGF ResUNetBN2C state dict: conv1.kernel must be 2-D or 3-D, got shape "
                             f"{tuple(w1.shape)}")
        channels = (int(c1), int(sd["conv2.kernel"].shape[2]), int(sd["conv3.kernel"].shape[2]),
                    int(sd["conv4.kernel"].shape[2]))
        tr_channels = (int(sd["conv1_tr.kernel"].shape[-1]), int(sd["conv2_tr.kernel"].shape[2]),
                       int(sd["conv3_tr.kernel"].shape[2]), int(sd["conv4_tr.kernel"].shape[2]))
        out_channels = int(sd["final.kernel"].shape[-1])
    except (KeyError, IndexError, AttributeError) as err:
        raise ValueError(
            f"not an FCGF ResUNetBN2C state dict: missing or malformed {err} (keys: {sorted(sd)[:6]}...)"
        ) from err
    k = round(int(k3) ** (1.0 / dimension))
    if k**dimension != int(k3):
        raise ValueError(f"not an FCGF ResUNetBN2C state dict: conv1.kernel has {k3} offsets, which is not "
                         f"k^{dimension} for a {dimension}-D network")
    expected = official_state_dict_shapes(int(in_channels), out_channels, k, channels, tr_channels, dimension)
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    wrong = [f"{n}: {tuple(sd[n].shape)} != {s}" for n, s in expected.items() if n in sd and tuple(sd[n].shape) != s]
    if missing or unexpected or wrong:
        raise ValueError(
            "state dict does not match the official ResUNetBN2C layout: "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}, wrong shapes {wrong[:5]}"
        )
    if normalize_feature is None:
        normalize_feature = bool(config.get("normalize_feature", True))
    net = ResUNetBN2C(int(in_channels), out_channels, bn_momentum, normalize_feature, k, D=dimension,
                      channels=channels, tr_channels=tr_channels)
    net.load_state_dict(sd, strict=True)
    return net


def load_official_checkpoint(
    path: str | os.PathLike,
    *,
    sha256: str | None = None,
    trusted: bool = False,
    map_location: Any = "cpu",
) -> ResUNetBN2C:
    """Load an official FCGF/DGR ``.pth`` file (e.g. ``2019-08-16_19-21-47.pth``, 5 cm) into :class:`ResUNetBN2C`.

    Those files pickle an EasyDict ``config``, which ``torch.load(weights_only=True)`` refuses: pass
    ``trusted=True`` only for files whose origin you trust (see ``pcr_tta.adapters._checkpoint.load_checkpoint``).
    The network is returned in eval mode.

    Raises:
        FileNotFoundError: no such file.
        ValueError: corrupt file, digest mismatch, untrusted pickled objects, or a non-FCGF state dict.
    """
    from pcr_tta.adapters._checkpoint import load_checkpoint  # lazy: keeps the core free of adapter imports

    net = from_official_state_dict(load_checkpoint(path, sha256=sha256, trusted=trusted, map_location=map_location))
    return net.eval()


# ------------------------------------------------------------------------------------------------ encoder
class FCGFEncoder(nn.Module):
    """Per-point FCGF descriptors: ``(N, 3)`` points in metres → ``(N, C)`` features, for registration models.

    Points are quantised to voxels ``floor(p / voxel_size)``; the network runs once on the unique voxels with
    constant-one input features and each point receives its voxel's descriptor (unit L2 norm when
    ``normalize_feature``). If the caller already voxel-downsampled at the same voxel size (a model's
    ``preprocess``), every point is its own voxel.

    Voxelisation and all kernel maps are cached: pass the :class:`Voxelization` from :meth:`voxelize`
    explicitly, or rely on :func:`~pcr_tta.backbones.sparse.cached_voxelize`, which reuses them when the very
    same, unmodified points tensor comes back (the TTA inner loop).

    Args:
        config: architecture and voxel size; default: the official 5 cm 3DMatch model.
        net: an existing :class:`ResUNetBN2C` (e.g. from :func:`load_official_checkpoint`); its widths win.
    """

    def __init__(self, config: FCGFConfig | None = None, net: ResUNetBN2C | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else FCGFConfig()
        self.net = net if net is not None else ResUNetBN2C.from_config(self.config)

    @property
    def voxel_size(self) -> float:
        return self.config.voxel_size

    @property
    def out_channels(self) -> int:
        return self.net.out_channels

    def voxelize(self, points: Tensor) -> Voxelization:
        """The (cached) voxelisation of ``points`` at this encoder's voxel size."""
        return cached_voxelize(points, self.voxel_size)

    def forward_voxels(self, points: Tensor, voxelization: Voxelization | None = None) -> tuple[Voxelization, Tensor]:
        """Run the network on the voxels: returns ``(voxelization, (M, C) per-voxel features)``."""
        check_points(points, "points", min_points=1)
        vox = voxelization if voxelization is not None else self.voxelize(points)
        if vox.point_to_voxel.shape[0] != points.shape[0]:
            raise ValueError(
                f"voxelization covers {vox.point_to_voxel.shape[0]} points but points has {points.shape[0]} rows"
            )
        if abs(vox.voxel_size - self.voxel_size) > 1e-12:
            raise ValueError(f"voxelization uses voxel_size {vox.voxel_size}, the encoder {self.voxel_size}")
        return vox, self._run_net(vox).feats

    def _run_net(self, vox: Voxelization, *, trunk_only: bool = False) -> SparseTensor:
        weight = self.net.conv1.kernel
        if vox.cache.device != weight.device:
            raise ValueError(f"points are on {vox.cache.device} but the encoder is on {weight.device}")
        ones = SparseTensor.from_cache(weight.new_ones(vox.num_voxels, self.net.in_channels), vox.cache, 1)
        return self.net.forward_trunk(ones) if trunk_only else self.net(ones)

    # The split used by test-time adaptation (see RegistrationModel.encode_prefix): "geometry" is the voxelisation
    # with its kernel maps, "tail" the trunk's stride-1 output; both are exact prefixes of forward().
    def tail_parameters(self) -> list[str]:
        """Parameter names (relative to this module) of the 1x1 output convolutions after the trunk."""
        return [n for n, _ in self.named_parameters() if n.split(".")[1] in self.net.tail_modules]

    def encode_prefix(self, points: Tensor, level: str) -> tuple[Voxelization, SparseTensor | None]:
        """``(voxelization, None)`` at ``"geometry"``; ``(voxelization, trunk features)`` at ``"tail"``."""
        check_points(points, "points", min_points=1)
        vox = voxelize(points, self.voxel_size)
        if level == "geometry":
            return vox, None
        if level != "tail":
            raise ValueError(f"level must be 'geometry' or 'tail', got {level!r}")
        return vox, self._run_net(vox, trunk_only=True)

    def encode_suffix(self, state: tuple[Voxelization, SparseTensor | None], level: str) -> Tensor:
        """Per-point ``(N, C)`` features from :meth:`encode_prefix`'s state."""
        vox, trunk = state
        if level == "geometry":
            feats = self._run_net(vox).feats
        elif level == "tail":
            feats = self.net.forward_tail(trunk).feats
        else:
            raise ValueError(f"level must be 'geometry' or 'tail', got {level!r}")
        return feats.index_select(0, vox.point_to_voxel)

    def forward(self, points: Tensor, voxelization: Voxelization | None = None) -> Tensor:
        """``(N, 3)`` float points (metres) → ``(N, C)`` features in the network's dtype; row ``i`` for ``points[i]``.

        Args:
            points: the cloud; only its voxel occupancy matters (no gradient flows to the coordinates).
            voxelization: optional precomputed :meth:`voxelize` result for these points.
        """
        vox, feats = self.forward_voxels(points, voxelization)
        return feats.index_select(0, vox.point_to_voxel)

    @classmethod
    def from_official_checkpoint(
        cls, path: str | os.PathLike, voxel_size: float, *, sha256: str | None = None, trusted: bool = False
    ) -> FCGFEncoder:
        """Encoder around an official checkpoint; ``voxel_size`` must be the one it was trained at (metres)."""
        net = load_official_checkpoint(path, sha256=sha256, trusted=trusted)
        config = FCGFConfig(
            voxel_size=voxel_size, out_channels=net.out_channels, conv1_kernel_size=net.conv1_kernel_size,
            normalize_feature=net.normalize_feature,
            channels=(net.conv1.out_channels, net.conv2.out_channels, net.conv3.out_channels, net.conv4.out_channels),
            tr_channels=(net.conv1_tr.out_channels, net.conv2_tr.out_channels, net.conv3_tr.out_channels,
                         net.conv4_tr.out_channels),
        )
        return cls(config, net)
