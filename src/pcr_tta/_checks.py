"""Input validation shared by the public API.

Every public entry point validates its tensors here so that bad input fails early with a message that names the
argument, the expected shape by dimension name, and what was received, instead of crashing deep inside torch.
"""

from __future__ import annotations

from collections.abc import Mapping

import math
import numbers
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from .geometry import InsufficientPointsError

__all__ = [
    "check_shape",
    "check_dense",
    "check_points",
    "check_preprocessed_points",
    "check_voxel_range",
    "check_transform",
    "check_rigid_transform",
    "check_finite",
    "check_same_device_dtype",
    "check_state_dict",
    "as_points_tensor",
    "MAX_VOXEL_INDEX",
    "max_voxel_index",
]

#: Upper bound on ``|p / voxel_size|`` whatever the dtype: every voxel index, and the difference of two of them,
#: then fits in int64 with room to spare (a cast beyond int64 saturates or wraps and distinct voxels merge).
MAX_VOXEL_INDEX = 2**52


def max_voxel_index(dtype: torch.dtype) -> int:
    """Largest ``|p / voxel_size|`` at which a quotient computed in ``dtype`` still resolves single voxels.

    ``2**24`` for float32 (838 km at 5 cm voxels), ``2**11`` for float16, :data:`MAX_VOXEL_INDEX` for float64:
    beyond it consecutive integers are not representable and neighbouring voxels merge.
    """
    return min(MAX_VOXEL_INDEX, int(round(2.0 / torch.finfo(dtype).eps)))


def check_dense(x: Tensor, name: str) -> None:
    """Raise ``TypeError`` unless ``x`` is an ordinary dense (strided) tensor holding real data.

    Sparse (COO/CSR/...), nested and quantized tensors, and tensors on the ``meta`` device (shape only, no values)
    cannot be validated or processed by the geometry code, so they are refused here with their kind named instead
    of failing deep inside torch.
    """
    if getattr(x, "is_nested", False):
        raise TypeError(f"{name} must be a dense tensor, got a nested tensor")
    if x.layout != torch.strided:
        raise TypeError(f"{name} must be a dense (strided) tensor, got layout {x.layout}; call .to_dense() first")
    if x.device.type == "meta":
        raise TypeError(f"{name} is on the 'meta' device (a shape without values); pass a tensor with data")
    if x.is_quantized:
        raise TypeError(f"{name} must not be a quantized tensor, got {x.dtype}; call .dequantize() first")


def check_shape(x: Tensor, dims: Sequence[str | int], name: str) -> None:
    """Check ``x`` against named dimensions, e.g. ``["N", 3]``; string names match any size.

    Raises:
        TypeError: ``x`` is not a tensor.
        ValueError: the rank or a fixed dimension differs.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape ({', '.join(map(str, dims))}), got {type(x).__name__}")
    check_dense(x, name)
    if x.dim() != len(dims):
        raise ValueError(
            f"{name} must have shape ({', '.join(map(str, dims))}) ({len(dims)}-D), got {tuple(x.shape)} ({x.dim()}-D)"
        )
    for axis, (size, want) in enumerate(zip(x.shape, dims)):
        if isinstance(want, int) and size != want:
            hint = ""
            if len(dims) == 2 and dims[-1] == 3 and x.shape[0] == 3 and x.shape[1] != 3:
                hint = " (looks like a 3xN array: pass points as N rows of xyz, e.g. points.T)"
            raise ValueError(
                f"{name} must have shape ({', '.join(map(str, dims))}), got {tuple(x.shape)}: "
                f"dimension {axis} is {size}, expected {want}{hint}"
            )


def check_finite(x: Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or infinity, reporting how many rows are affected."""
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        bad = ~torch.isfinite(x)
        rows = int(bad.reshape(bad.shape[0], -1).any(dim=1).sum()) if x.dim() > 0 else 1
        raise ValueError(f"{name} contains NaN or infinite values ({rows} of {x.shape[0] if x.dim() else 1} rows)")


def _max_coordinate(dtype: torch.dtype) -> float:
    # Squared distances between two points must stay finite: (2|x|)^2 summed over 3 axes < finfo.max.
    return math.sqrt(torch.finfo(dtype).max / 12.0)


def check_points(points: Tensor, name: str = "points", min_points: int = 3) -> None:
    """Validate a point cloud: dense ``(N, 3)`` real floating tensor, finite, at least ``min_points`` rows.

    Coordinates must also be small enough that squared distances between points stay finite in their dtype
    (about ``5e18`` m in float32): beyond that every distance is infinite and every feature the same.

    Raises:
        TypeError: not a dense tensor with data (sparse, meta, nested, quantized), or not real floating point
            (integer, bool, complex).
        ValueError: wrong shape, empty, fewer than ``min_points`` rows, NaN/inf, or out-of-range coordinates.
    """
    check_shape(points, ["N", 3], name)
    if not points.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor (float32 or float64), got {points.dtype}")
    if points.shape[0] == 0:
        raise ValueError(f"{name} is empty (0 points)")
    if points.shape[0] < min_points:
        n = points.shape[0]
        raise ValueError(f"{name} has {n} point{'s' if n != 1 else ''}; at least {min_points} are needed")
    # One reduction (one device sync) serves both checks: max propagates NaN and inf.
    largest = float(points.detach().abs().max())
    if not math.isfinite(largest):
        check_finite(points, name)  # raises, counting the affected rows
    limit = _max_coordinate(points.dtype)
    if largest > limit:
        raise ValueError(
            f"{name} has a coordinate of magnitude {largest:.3g} m, beyond the {limit:.3g} m at which distances "
            f"overflow {points.dtype}; recentre the cloud (subtract its centroid) or check its units"
        )


def check_preprocessed_points(points: Tensor, name: str, min_points: int = 3) -> None:
    """Check a cloud *after* a model's preprocessing (voxel downsampling, cropping) still has ``min_points`` rows.

    Raises:
        InsufficientPointsError: too few points are left; the message says it happened in preprocessing, so an
            input that passed :func:`check_points` but collapsed (e.g. all points in two voxels) is reported the
            same way from every entry point.
    """
    n = int(points.shape[0]) if isinstance(points, Tensor) and points.dim() >= 1 else 0
    if n < min_points:
        raise InsufficientPointsError(
            f"{name} has {n} point{'s' if n != 1 else ''} left after the model's preprocessing (e.g. voxel "
            f"downsampling); at least {min_points} are needed: use a smaller voxel size or a denser cloud"
        )


def check_voxel_range(points: Tensor, voxel_size: float, name: str = "points") -> None:
    """Check that ``points / voxel_size`` can be quantised to exact int64 voxel indices.

    The quotient is assumed to be computed in the points' dtype (as upstream FCGF/DGR do), so the bound is
    :func:`max_voxel_index` of that dtype.

    Raises:
        TypeError: ``voxel_size`` is not a number.
        ValueError: ``voxel_size`` is not a positive finite number, or a coordinate lies too many voxels from the
            origin (voxel indices would lose precision or overflow int64, and distinct voxels would merge).
    """
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, numbers.Real):
        raise TypeError(f"voxel_size must be a number (metres), got {type(voxel_size).__name__}")
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be a positive finite number (metres), got {voxel_size!r}")
    if points.numel() == 0:
        return
    largest = float(points.detach().abs().max().to(torch.float64))
    limit = max_voxel_index(points.dtype) if points.is_floating_point() else MAX_VOXEL_INDEX
    if not largest / voxel_size < limit:
        far = int((points.detach().abs().amax(dim=-1).to(torch.float64) / voxel_size >= limit).sum())
        n = points.shape[0] if points.dim() > 1 else 1
        hint = (f"only {far} of {n} points lie that far: outliers? drop them" if far * 100 < n else
                "recentre the cloud (subtract its centroid; float64 clouds given to TTAWrapper are recentred for "
                "you), check its units or use a larger voxel size")
        raise ValueError(
            f"{name} has a coordinate of magnitude {largest:.3g} m, {largest / voxel_size:.3g} voxels of "
            f"{voxel_size:g} m from the origin; in {points.dtype} voxel indices are exact only below {limit:.3g} "
            f"(beyond it neighbouring voxels merge or int64 overflows): {hint}"
        )


def check_transform(T: Tensor, name: str = "transform", *, rigid: bool = True, atol: float = 1e-3) -> None:
    """Validate a 4x4 homogeneous transform: floating, finite, last row ``[0, 0, 0, 1]`` and, unless
    ``rigid=False``, a rotation block (``R^T R = I``, ``det R = +1``).

    Every use in pcr-tta is a ground truth or an initial pose of a *rigid* registration, so rigidity is checked by
    default. ``atol`` bounds the entries of ``R^T R - I`` and ``det R - 1``; the default ``1e-3`` accepts
    rotations stored in float32 or printed with ~6 digits (as in 3DMatch/KITTI ground-truth files) and refuses any
    scale or shear above 0.05 %, and every reflection.

    Raises:
        TypeError: not a dense floating-point tensor.
        ValueError: wrong shape, NaN/inf, last row not ``[0, 0, 0, 1]``, or (rigid) not a rotation + translation
            (the message gives the singular values / determinant).
    """
    check_shape(T, [4, 4], name)
    if not T.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {T.dtype}")
    check_finite(T, name)
    T64 = T.detach().to(device="cpu", dtype=torch.float64)
    last = T64[3]
    if not torch.allclose(last, torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-6):
        raise ValueError(f"{name} is not homogeneous: its last row is {last.tolist()}, expected [0, 0, 0, 1]")
    if not rigid:
        return
    R = T64[:3, :3]
    det = float(torch.linalg.det(R))
    if det < 0:
        raise ValueError(
            f"{name} is a reflection (det R = {det:.6g}); a rigid transform T_target_source needs det R = +1"
        )
    gram_err = float((R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max())
    if gram_err > atol or abs(det - 1.0) > atol:
        scales = torch.linalg.svdvals(R).tolist()
        raise ValueError(
            f"{name} is not a rigid transform: its 3x3 block is not a rotation (singular values "
            f"{[round(v, 6) for v in scales]}, det {det:.6g}; max |R^T R - I| = {gram_err:.3g} > {atol:g}); "
            f"scale, shear or a projection cannot be ground truth for registration"
        )


def check_rigid_transform(T: Tensor, name: str = "transform", atol: float = 1e-3) -> None:
    """:func:`check_transform` with ``rigid=True`` (kept as an explicit name for call sites that document it)."""
    check_transform(T, name, rigid=True, atol=atol)


def check_same_device_dtype(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    """Raise ``ValueError`` if ``a`` and ``b`` live on different devices or have different dtypes."""
    if a.device != b.device:
        raise ValueError(f"{name_a} is on {a.device} but {name_b} is on {b.device}; move both to one device")
    if a.dtype != b.dtype:
        raise ValueError(f"{name_a} is {a.dtype} but {name_b} is {b.dtype}; cast both to one dtype")


def as_points_tensor(points: Tensor | np.ndarray, name: str = "points", dtype: torch.dtype | None = None) -> Tensor:
    """Accept a numpy array or tensor of points at the API edge and return a validated, contiguous ``(N, 3)`` tensor.

    Numpy arrays are converted to float32 unless ``dtype`` is given; tensors keep their dtype and device.
    Non-contiguous or expanded tensors (``points.T``, ``x.expand(...)``) are copied into contiguous storage.
    """
    if isinstance(points, np.ndarray):
        if points.dtype.kind not in "fiu":
            kind = {"b": "bool", "c": "complex", "O": "object", "U": "string", "S": "bytes"}.get(points.dtype.kind, "")
            raise TypeError(f"{name} must be a numeric array, got dtype {points.dtype}{f' ({kind})' if kind else ''}")
        if dtype is None and points.dtype.kind == "f" and points.dtype.itemsize > 4:
            finite = np.isfinite(points)
            if finite.any() and float(np.abs(points[finite]).max()) > float(np.finfo(np.float32).max):
                raise ValueError(
                    f"{name} has values beyond the float32 range ({float(np.abs(points[finite]).max()):.3g}); "
                    "numpy points are converted to float32: pass a float64 tensor or rescale the cloud"
                )
        points = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32 if dtype is None else None))
    elif not isinstance(points, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array of shape (N, 3), got {type(points).__name__}")
    check_dense(points, name)
    if dtype is not None:
        if points.is_complex():
            raise TypeError(f"{name} must be real, got {points.dtype}")
        points = points.to(dtype)
    check_points(points, name)
    return points.contiguous()


def check_state_dict(state: Any, where: str, *, integer_keys: tuple[str, ...] = ("num_batches_tracked",)) -> None:
    """Check a loaded ``state_dict`` before it reaches ``load_state_dict`` (which casts and copies silently).

    Every value must be a tensor; every value except the ``integer_keys`` counters must be floating point and
    finite (integer or NaN "weights" mean a corrupt or foreign file).

    Raises:
        TypeError: ``state`` is not a mapping, or an entry is not a tensor.
        ValueError: an entry has an integer dtype or NaN/infinite values.
    """
    if not isinstance(state, Mapping):
        raise TypeError(f"{where}: expected a state_dict (a mapping of names to tensors), got {type(state).__name__}")
    for key, value in state.items():
        if not isinstance(value, Tensor):
            raise TypeError(f"{where}: entry {key!r} is a {type(value).__name__}, not a tensor")
        if str(key).endswith(integer_keys):
            continue
        if not value.is_floating_point():
            raise ValueError(f"{where}: entry {key!r} has dtype {value.dtype}; weights must be floating point")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{where}: entry {key!r} contains NaN or infinite values")
