"""Dataset plumbing shared by readers and generators: ragged collation and an NPZ format for pairs.

NPZ layout (one file per pair): ``source`` ``(N, 3)`` float32 and ``target`` ``(M, 3)`` float32 in metres, each
in its own sensor frame; ``T_target_source`` ``(4, 4)`` float64 mapping source into the target frame
(``y = R x + t``), or absent when the ground truth is unknown; ``meta`` a JSON string.
"""

from __future__ import annotations

import json
import os
import tokenize
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .._atomic import atomic_write
from ..io import PointCloudFormatError, validate_transform
from ..types import RegistrationPair

__all__ = ["collate_pairs", "save_pair_npz", "load_pair_npz", "PairFileError"]


class PairFileError(ValueError):
    """A pair file is missing, unreadable, or holds arrays of the wrong shape/dtype or non-finite values."""


def collate_pairs(batch: list[RegistrationPair]) -> list[RegistrationPair]:
    """Collate function for ``torch.utils.data.DataLoader``: keeps the pairs as a list (clouds are ragged).

    Args:
        batch: pairs whose clouds may have different sizes.

    Returns:
        The same pairs, as a new list (no padding, no stacking).

    Raises:
        TypeError: an element is not a :class:`RegistrationPair`.
    """
    out = list(batch)
    for i, pair in enumerate(out):
        if not isinstance(pair, RegistrationPair):
            raise TypeError(f"collate_pairs expects RegistrationPair items, got {type(pair).__name__} at index {i}")
    return out


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (np.ndarray, torch.Tensor)):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"meta value of type {type(obj).__name__} is not JSON serialisable")


def save_pair_npz(pair: RegistrationPair, path: str | os.PathLike[str]) -> Path:
    """Write ``pair`` to an uncompressed ``.npz`` file atomically (a temporary file, then a rename).

    The atomic rename means a reader (another DataLoader worker) never sees a half-written file.

    Args:
        pair: the pair; its clouds are stored as float32, the ground truth as float64, ``meta`` as JSON.
        path: destination; parent folders are created.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "source": pair.source.detach().cpu().to(torch.float32).numpy(),
        "target": pair.target.detach().cpu().to(torch.float32).numpy(),
        "meta": np.array(json.dumps(pair.meta, default=_json_default)),
    }
    if pair.T_target_source is not None:
        arrays["T_target_source"] = pair.T_target_source.detach().cpu().to(torch.float64).numpy()
    with atomic_write(path) as fh:
        np.savez(fh, **arrays)
    return path


def _cloud(data: Any, key: str, path: Path) -> torch.Tensor:
    if key not in data.files:
        raise PairFileError(f"{path}: missing array {key!r} (found {sorted(data.files)})")
    a = data[key]
    if a.ndim != 2 or a.shape[1] != 3:
        raise PairFileError(f"{path}: {key!r} must have shape (N, 3), got {a.shape}")
    if a.dtype.kind != "f":
        raise PairFileError(f"{path}: {key!r} must be floating point, got dtype {a.dtype}")
    if a.shape[0] == 0:
        raise PairFileError(f"{path}: {key!r} is empty (0 points)")
    if not np.isfinite(a).all():
        raise PairFileError(f"{path}: {key!r} contains NaN or infinite values")
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def load_pair_npz(path: str | os.PathLike[str]) -> RegistrationPair:
    """Read a pair written by :func:`save_pair_npz`.

    Args:
        path: the ``.npz`` file.

    Returns:
        The pair: clouds ``(N, 3)`` / ``(M, 3)`` float32 (metres), ``T_target_source`` ``(4, 4)`` float64 or
        ``None`` when the file has none, ``meta`` decoded from JSON (``{}`` when absent).

    Raises:
        PairFileError: (a ``ValueError``) the file is missing, not a readable NPZ, lacks ``source``/``target``,
            or holds arrays of the wrong shape, non-finite values or undecodable meta. The message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise PairFileError(f"{path}: no such pair file")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise PairFileError(f"{path}: not a readable .npz pair file ({exc})") from exc
    try:
        with data:
            source = _cloud(data, "source", path)
            target = _cloud(data, "target", path)
            T = None
            if "T_target_source" in data.files:
                a = data["T_target_source"]
                if a.shape != (4, 4):
                    raise PairFileError(f"{path}: 'T_target_source' must have shape (4, 4), got {a.shape}")
                if a.dtype.kind not in "fiu":
                    raise PairFileError(f"{path}: 'T_target_source' must be numeric, got dtype {a.dtype}")
                if not np.isfinite(a).all():
                    raise PairFileError(f"{path}: 'T_target_source' contains NaN or infinite values")
                if not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
                    raise PairFileError(f"{path}: 'T_target_source' last row is {a[3].tolist()}, expected [0, 0, 0, 1]")
                try:
                    # Rigid only: a scaled or reflected "ground truth" would make every RE/TE meaningless.
                    T = torch.from_numpy(validate_transform(a, f"{path}: 'T_target_source'").copy())
                except PointCloudFormatError as exc:
                    raise PairFileError(str(exc)) from None
            meta: dict[str, Any] = {}
            if "meta" in data.files:
                if data["meta"].dtype.kind != "U" or data["meta"].shape != ():
                    raise PairFileError(f"{path}: 'meta' must be a JSON string, got a {data['meta'].dtype} array "
                                        f"of shape {data['meta'].shape}")
                try:
                    meta = json.loads(str(data["meta"]))
                except json.JSONDecodeError as exc:
                    raise PairFileError(f"{path}: 'meta' is not valid JSON ({exc})") from exc
                if not isinstance(meta, dict):
                    raise PairFileError(f"{path}: 'meta' must decode to a JSON object, got {type(meta).__name__}")
    except PairFileError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, SyntaxError, tokenize.TokenError) as exc:
        # truncated members surface on access; numpy parses member headers with tokenize
        raise PairFileError(f"{path}: corrupt .npz pair file ({exc})") from exc
    try:
        return RegistrationPair(source=source, target=target, T_target_source=T, meta=meta)
    except (TypeError, ValueError) as exc:  # the pair's own checks (clouds, rigid ground truth): name the file
        raise PairFileError(f"{path}: {exc}") from None
