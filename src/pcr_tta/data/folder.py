"""Registration pairs stored one per folder, the format for bringing your own data.

A pair folder holds ``source.<ext>`` and ``target.<ext>`` (``.npy``, ``.ply``, ``.pcd``, ``.npz`` or KITTI
``.bin``), optionally the ground truth ``T_gt.npy`` or ``T_gt.txt`` (4x4, or 3x4 rows in text, mapping source into
target: ``target ≈ R · source + t``) and optionally ``meta.json``. This module also hosts the small base class the
benchmark readers share (voxel downsampling, point capping, metadata).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from ..io import PathLike, PointCloudFormatError, read_points, read_transform
from ..types import RegistrationPair
from .preprocessing import voxel_downsample

__all__ = ["FolderPairs", "PAIR_CLOUD_EXTENSIONS", "find_pair_folders"]

#: Extensions tried for ``source.*`` / ``target.*``, in order of preference.
PAIR_CLOUD_EXTENSIONS = (".npy", ".ply", ".pcd", ".npz", ".bin")
_GT_NAMES = ("T_gt.npy", "T_gt.txt")


class _PairReader(Dataset):
    """Shared machinery of the readers: optional voxel grid and point cap applied to both clouds."""

    dataset_name = "pairs"

    def __init__(self, voxel_size: float | None, max_points: int | None, seed: int) -> None:
        if voxel_size is not None and not voxel_size > 0:
            raise ValueError(f"voxel_size must be positive (metres) or None for raw clouds, got {voxel_size}")
        if max_points is not None and (not isinstance(max_points, int) or max_points < 1):
            raise ValueError(f"max_points must be a positive int or None, got {max_points!r}")
        self.voxel_size = voxel_size
        self.max_points = max_points
        self.seed = int(seed)

    def _prepare(self, points: Tensor, index: int, salt: int) -> Tensor:
        if self.voxel_size is not None:
            points = voxel_downsample(points, self.voxel_size)
        if self.max_points is not None and points.shape[0] > self.max_points:
            # A generator seeded from (seed, index, cloud) keeps subsets reproducible without global seeding.
            g = torch.Generator().manual_seed((self.seed * 1_000_003 + index * 2 + salt) % (2**63))
            keep = torch.randperm(points.shape[0], generator=g)[: self.max_points].sort().values
            points = points[keep]
        return points

    def _make_pair(
        self,
        index: int,
        source: Tensor,
        target: Tensor,
        T: np.ndarray | None,
        meta: dict[str, Any],
    ) -> RegistrationPair:
        meta = dict(meta)
        meta.setdefault("dataset", self.dataset_name)
        meta["voxel_size"] = self.voxel_size
        meta["num_source_raw"] = int(source.shape[0])
        meta["num_target_raw"] = int(target.shape[0])
        gt = None if T is None else torch.as_tensor(np.asarray(T, dtype=np.float64))
        return RegistrationPair(
            source=self._prepare(source, index, 0),
            target=self._prepare(target, index, 1),
            T_target_source=gt,
            meta=meta,
        )

    def _check_index(self, index: int) -> int:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"{type(self).__name__} index {index} out of range for {n} pairs")
        return index % n


def _find_cloud(folder: Path, stem: str) -> Path | None:
    for ext in PAIR_CLOUD_EXTENSIONS:
        candidate = folder / f"{stem}{ext}"
        if candidate.is_file():
            return candidate
    return None


def _is_pair_folder(folder: Path) -> bool:
    return _find_cloud(folder, "source") is not None and _find_cloud(folder, "target") is not None


def find_pair_folders(root: PathLike) -> list[Path]:
    """Pair folders at ``root``: ``root`` itself, or its sub-folders one or two levels down, sorted by path.

    Raises:
        FileNotFoundError: ``root`` does not exist or holds no pair folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such directory")
    if _is_pair_folder(root):
        return [root]
    found = []
    for child in sorted(p for p in root.iterdir() if p.is_dir()):
        if _is_pair_folder(child):
            found.append(child)
            continue
        found.extend(g for g in sorted(p for p in child.iterdir() if p.is_dir()) if _is_pair_folder(g))
    if not found:
        raise FileNotFoundError(
            f"{root}: no pair folder found (a pair folder contains source.<ext> and target.<ext> with <ext> in "
            f"{', '.join(PAIR_CLOUD_EXTENSIONS)}; searched the folder and two levels below)"
        )
    return found


class FolderPairs(_PairReader):
    """Pairs stored as one folder each: ``source.*``, ``target.*``, optional ``T_gt.npy|txt`` and ``meta.json``.

    This is the layout of ``shared/data/pairs/<dataset>/<pair>/`` and the recommended way to register your own
    scans. Each item is a :class:`~pcr_tta.types.RegistrationPair` with ``source`` ``(N, 3)`` and ``target``
    ``(M, 3)`` float32 (metres) and ``T_target_source`` ``(4, 4)`` float64 (``target ≈ R · source + t``), or
    ``None`` when the folder has no ground truth.

    ``meta`` holds ``name`` (``"<parent>/<folder>"``), ``scene`` and ``dataset`` (the parent folder's name unless
    ``meta.json`` sets ``scene``/``dataset``), ``source_file`` / ``target_file`` / ``gt_file`` (local paths),
    ``voxel_size``, the raw point counts, and every other key of ``meta.json``; the full ``meta.json`` is also
    kept under ``meta["meta_json"]`` (its own ``source_file`` there may name the file's origin).

    Args:
        root: a pair folder, or a folder whose sub-folders (one or two levels down) are pair folders.
        voxel_size: voxel grid edge in metres applied to both clouds, or ``None`` (default) for raw clouds. There
            is no dataset-wide default because pair folders hold anything from a 15 cm bunny to a LiDAR sweep.
        max_points: cap on points per cloud after voxelisation (random subset, reproducible from ``seed``).
        drop_nonfinite: drop NaN/inf rows instead of raising (see :func:`pcr_tta.io.read_points`).
        seed: seed of the per-pair generator used by ``max_points``.

    Raises:
        FileNotFoundError: ``root`` is missing or contains no pair folder.
        PointCloudFormatError: on access, when a cloud, ``T_gt`` or ``meta.json`` is malformed.
    """

    dataset_name = "folder"

    def __init__(
        self,
        root: PathLike,
        *,
        voxel_size: float | None = None,
        max_points: int | None = None,
        drop_nonfinite: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__(voxel_size, max_points, seed)
        self.root = Path(root)
        self.folders: Sequence[Path] = find_pair_folders(self.root)
        self.drop_nonfinite = drop_nonfinite

    def __len__(self) -> int:
        return len(self.folders)

    def pair_name(self, index: int) -> str:
        """``meta["name"]`` of item ``index`` (``"<parent>/<folder>"``), known without reading any file."""
        folder = self.folders[self._check_index(index)]
        return f"{folder.parent.name}/{folder.name}"

    def __getitem__(self, index: int) -> RegistrationPair:
        folder = self.folders[self._check_index(index)]
        src_file = _find_cloud(folder, "source")
        tgt_file = _find_cloud(folder, "target")
        assert src_file is not None and tgt_file is not None  # guaranteed by find_pair_folders
        gt_file = next((folder / n for n in _GT_NAMES if (folder / n).is_file()), None)
        T = None if gt_file is None else read_transform(gt_file)
        extra: dict[str, Any] = {}
        meta_file = folder / "meta.json"
        if meta_file.is_file():
            try:
                extra = json.loads(meta_file.read_bytes().decode("utf-8"))
            except UnicodeDecodeError as exc:
                raise PointCloudFormatError(
                    f"{meta_file}: not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r}); "
                    "JSON files must be UTF-8"
                ) from None
            except json.JSONDecodeError as exc:
                raise PointCloudFormatError(f"{meta_file}: not valid JSON ({exc})") from exc
            except RecursionError:
                raise PointCloudFormatError(f"{meta_file}: JSON nested too deeply to be a metadata record") from None
            if not isinstance(extra, dict):
                raise PointCloudFormatError(f"{meta_file}: expected a JSON object, got {type(extra).__name__}")
        parent = folder.parent.name
        meta: dict[str, Any] = {k: v for k, v in extra.items() if k not in ("source_file", "target_file", "gt_file")}
        meta.update(
            name=self.pair_name(index),
            scene=str(extra.get("scene", parent)),
            dataset=str(extra.get("dataset", parent)),
            source_file=str(src_file),
            target_file=str(tgt_file),
            gt_file=None if gt_file is None else str(gt_file),
            folder=str(folder),
        )
        if extra:
            meta["meta_json"] = extra
        source = read_points(src_file, drop_nonfinite=self.drop_nonfinite)
        target = read_points(tgt_file, drop_nonfinite=self.drop_nonfinite)
        return self._make_pair(index, source, target, T, meta)
