"""Input validation shared by the public API.

Every public entry point validates its tensors here so that bad input fails early with a message that names the
argument, the expected shape by dimension name, and what was received, instead of crashing deep inside torch.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "check_shape",
    "check_points",
    "check_transform",
    "check_finite",
    "check_same_device_dtype",
    "as_points_tensor",
]


def check_shape(x: Tensor, dims: Sequence[str | int], name: str) -> None:
    """Check ``x`` against named dimensions, e.g. ``["N", 3]``; string names match any size.

    Raises:
        TypeError: ``x`` is not a tensor.
        ValueError: the rank or a fixed dimension differs.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape ({', '.join(map(str, dims))}), got {type(x).__name__}")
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


def check_points(points: Tensor, name: str = "points", min_points: int = 3) -> None:
    """Validate a point cloud: ``(N, 3)`` floating tensor, finite, at least ``min_points`` rows."""
    check_shape(points, ["N", 3], name)
    if not points.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor (float32 or float64), got {points.dtype}")
    if points.shape[0] == 0:
        raise ValueError(f"{name} is empty (0 points)")
    if points.shape[0] < min_points:
        raise ValueError(f"{name} has {points.shape[0]} points; at least {min_points} are needed")
    check_finite(points, name)


def check_transform(T: Tensor, name: str = "transform") -> None:
    """Validate a 4x4 homogeneous rigid transform (finite, last row ``[0, 0, 0, 1]``)."""
    check_shape(T, [4, 4], name)
    if not T.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {T.dtype}")
    check_finite(T, name)
    last = T[3].detach().to(torch.float64).cpu()
    if not torch.allclose(last, torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-6):
        raise ValueError(f"{name} is not homogeneous: its last row is {last.tolist()}, expected [0, 0, 0, 1]")


def check_same_device_dtype(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    """Raise ``ValueError`` if ``a`` and ``b`` live on different devices or have different dtypes."""
    if a.device != b.device:
        raise ValueError(f"{name_a} is on {a.device} but {name_b} is on {b.device}; move both to one device")
    if a.dtype != b.dtype:
        raise ValueError(f"{name_a} is {a.dtype} but {name_b} is {b.dtype}; cast both to one dtype")


def as_points_tensor(points: Tensor | np.ndarray, name: str = "points", dtype: torch.dtype | None = None) -> Tensor:
    """Accept a numpy array or tensor of points at the API edge and return a validated ``(N, 3)`` tensor.

    Numpy arrays are converted to float32 unless ``dtype`` is given; tensors keep their dtype and device.
    """
    if isinstance(points, np.ndarray):
        if points.dtype.kind not in "fiu":
            raise TypeError(f"{name} must be a numeric array, got dtype {points.dtype}")
        points = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32 if dtype is None else None))
    if dtype is not None and isinstance(points, Tensor):
        points = points.to(dtype)
    check_points(points, name)
    return points
