"""The clouds a caller passes to :class:`~pcr_tta.TTAWrapper`, made into the model's tensors, and the result made
back into the caller's frame.

Policy (documented on :meth:`TTAWrapper.register <pcr_tta.TTAWrapper.register>`):

* numpy arrays and tensors of any floating dtype are accepted and cast to the model's dtype; integer and bool
  clouds are refused (integer coordinates are quantised units, millimetres most often: convert to metres);
* float64 clouds farther than :data:`RECENTRE_BEYOND_M` from the origin (UTM coordinates, map frames) are
  registered about a common offset, subtracted in float64 before the cast, so a float32 model keeps millimetre
  precision; the offset is a whole number of the model's voxels, so the voxel grid is the same;
* the transform comes back in the callers' dtype (the promoted dtype of the two clouds) and frame, and so do the
  returned ``source_points`` / ``target_points`` when an offset was used.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ._checks import as_points_tensor
from .auxiliary.base import point_spacing
from .types import RegistrationResult

__all__ = ["RECENTRE_BEYOND_M", "SPARSE_SPACING_VOXELS", "InputFrame", "model_inputs", "warn_if_sparse",
           "SparseCloudWarning"]

#: Float64 clouds with a coordinate beyond this many metres are registered about a common offset (float32 keeps
#: about 1 mm at 1e4 m and 3 cm at 5e5 m).
RECENTRE_BEYOND_M = 1.0e4
#: A cloud whose median spacing (after the model's voxel downsampling) exceeds this many voxels triggers
#: :class:`SparseCloudWarning`: the encoder's first kernel spans ±3 voxels, so its points have no neighbours.
SPARSE_SPACING_VOXELS = 5.0


class SparseCloudWarning(UserWarning):
    """A cloud's points are far apart in units of the model's voxel (wrong units, or far sparser than training)."""


@dataclass(frozen=True)
class InputFrame:
    """How :func:`model_inputs` changed the caller's clouds: their dtype and the common offset (``(3,)`` float64,
    metres, subtracted from both) or ``None``."""

    dtype: torch.dtype
    offset: Tensor | None = None

    def restore(self, result: RegistrationResult) -> RegistrationResult:
        """``result`` (in the model's frame and dtype) in the caller's: ``T' = Tr(o) T Tr(-o)``, so
        ``t' = t + o - R o``; the points the correspondences index get the offset back."""
        T = result.transform
        if self.offset is not None:
            o = self.offset.to(T.device)
            T64 = T.detach().to(torch.float64).clone()
            T64[:3, 3] += o - T64[:3, :3] @ o
            result.transform = T64.to(self.dtype)
            for name in ("source_points", "target_points"):
                points = getattr(result, name)
                if points is not None:
                    setattr(result, name, (points.detach().to(torch.float64) + o).to(self.dtype))
        elif T.dtype != self.dtype:
            result.transform = T.to(self.dtype)
        return result


def _as_floating_tensor(points: object, name: str) -> Tensor:
    """The caller's cloud as a tensor of its own floating dtype (numpy in native byte order, copied if read-only)."""
    if isinstance(points, np.ndarray):
        if points.dtype.kind != "f":
            _refuse(points.dtype, name)
        if not points.dtype.isnative:  # big-endian files: torch.from_numpy refuses them
            points = points.astype(points.dtype.newbyteorder("="))
        if not points.flags.writeable:  # read-only memmaps: torch would warn that it cannot own the memory
            points = np.array(points)
        return as_points_tensor(points, name, dtype=torch.from_numpy(points[:0]).dtype)
    if isinstance(points, Tensor) and not (points.is_floating_point() or points.is_complex()):
        _refuse(points.dtype, name)
    return as_points_tensor(points, name)  # type: ignore[arg-type]


def _refuse(dtype: object, name: str) -> None:
    raise TypeError(f"{name} must hold floating-point coordinates in metres (float32 or float64), got {dtype}; "
                    "integer clouds are usually quantised units (millimetres?): convert them to metres as floats")


def model_inputs(source: object, target: object, dtype: torch.dtype | None, device: torch.device | None,
                 voxel_size: float | None) -> tuple[Tensor, Tensor, InputFrame]:
    """The two clouds as contiguous ``(N, 3)`` / ``(M, 3)`` tensors of the model's ``dtype``, with the
    :class:`InputFrame` that maps the result back (see the module docstring).

    Args:
        source, target: ``(N, 3)`` / ``(M, 3)`` numpy arrays or tensors, metres.
        dtype, device: the model's parameters' (``None``: a model without parameters, clouds kept as given).
        voxel_size: the model's voxel (metres); a recentring offset is a multiple of it (1 m if ``None``).

    Raises:
        TypeError: a cloud is not a floating-point numpy array or tensor.
        ValueError: wrong shape, too few points, NaN/inf, or the clouds on another device than the model.
    """
    src, tgt = _as_floating_tensor(source, "source"), _as_floating_tensor(target, "target")
    if src.device != tgt.device:
        raise ValueError(f"source is on {src.device} but target is on {tgt.device}; move both to one device")
    if device is not None and src.device != device:
        raise ValueError(f"source/target are on {src.device} but the model is on {device}; move them with "
                         f".to({str(device)!r})")
    caller = torch.promote_types(src.dtype, tgt.dtype)
    if dtype is None:
        return src.to(caller).contiguous(), tgt.to(caller).contiguous(), InputFrame(caller)
    offset = None
    if torch.finfo(caller).eps < torch.finfo(dtype).eps:
        largest = max(float(src.detach().abs().max()), float(tgt.detach().abs().max()))
        if largest > RECENTRE_BEYOND_M:
            step = float(voxel_size) if voxel_size else 1.0
            centre = src.detach().to(torch.float64).mean(0)
            offset = torch.round(centre / step) * step
            src, tgt = src.to(torch.float64) - offset, tgt.to(torch.float64) - offset
    return src.to(dtype).contiguous(), tgt.to(dtype).contiguous(), InputFrame(caller, offset)


def warn_if_sparse(result: RegistrationResult, voxel_size: float | None) -> None:
    """Warn (:class:`SparseCloudWarning`) when the clouds the model registered have a median spacing above
    :data:`SPARSE_SPACING_VOXELS` voxels: the registration is then unreliable, and wrong units are the usual cause."""
    if not voxel_size:
        return
    for name in ("source_points", "target_points"):
        points = getattr(result, name)
        if points is None or points.shape[0] < 2:
            continue
        spacing = float(point_spacing(points))
        if spacing > SPARSE_SPACING_VOXELS * voxel_size:
            warnings.warn(
                f"the {name.split('_')[0]} cloud's median point spacing is {spacing:.3g} m, {spacing / voxel_size:.0f} "
                f"voxels of the model's {voxel_size:g} m: its convolutions see no neighbours, so the registration is "
                "unreliable. Are the coordinates in metres? (Millimetres look like this.) Or the cloud is far "
                "sparser than the model's training data.", SparseCloudWarning, stacklevel=4)
            return
