"""3DMatch / 3DLoMatch geometric-registration benchmark reader.

Layout (the official benchmark download, or Predator/GeoTransformer's test split)::

    root/<scene>/cloud_bin_<k>.ply        # or .npz / .npy / .pth (trusted=True) fragments
    root/<scene>/gt.log                   # or root/<scene>-evaluation/gt.log (official), or gt_root/<scene>/gt.log
    root/<scene>/gt.info                  # optional, same search order

``gt.log`` direction: a record ``i j n`` is followed by a 4x4 matrix that maps ``cloud_bin_j`` into
``cloud_bin_i``'s frame. This reader therefore yields **source = fragment j, target = fragment i** and
``T_target_source`` = the matrix as stored (no inversion). Readers that take source = i (DGR, DHVR, FCGF's test
script) must invert it, which is where the often-quoted "gt.log stores the inverse" comes from. The direction is
checked on the real redkitchen fragments in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple, Sequence

import numpy as np

from ..io import PathLike, PointCloudFormatError, read_points, validate_transform
from ..types import RegistrationPair
from .folder import _PairReader
from .preprocessing import DEFAULT_VOXEL_SIZE

__all__ = [
    "THREEDMATCH_TEST_SCENES",
    "GtLogEntry",
    "GtInfoEntry",
    "read_gt_log",
    "read_gt_info",
    "read_overlap_file",
    "ThreeDMatchPairs",
]

#: The 8 scenes of the 3DMatch geometric registration test benchmark (also used by 3DLoMatch).
THREEDMATCH_TEST_SCENES = (
    "7-scenes-redkitchen",
    "sun3d-home_at-home_at_scan1_2013_jan_1",
    "sun3d-home_md-home_md_scan9_2012_sep_30",
    "sun3d-hotel_uc-scan3",
    "sun3d-hotel_umd-maryland_hotel1",
    "sun3d-hotel_umd-maryland_hotel3",
    "sun3d-mit_76_studyroom-76-1studyroom2",
    "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika",
)

#: Overlap ranges of the two splits when an overlap file is given: [low, high).
SPLIT_OVERLAP = {"3DMatch": (0.3, float("inf")), "3DLoMatch": (0.1, 0.3)}

_FRAGMENT_EXTENSIONS = (".ply", ".npz", ".npy", ".pth")


class GtLogEntry(NamedTuple):
    """One ``gt.log`` record: ``transform`` ``(4, 4)`` float64 maps fragment ``j`` into fragment ``i``'s frame."""

    i: int
    j: int
    n_fragments: int
    transform: np.ndarray


class GtInfoEntry(NamedTuple):
    """One ``gt.info`` record: the ``(6, 6)`` float64 information matrix of pair ``(i, j)``."""

    i: int
    j: int
    n_fragments: int
    information: np.ndarray


def _read_records(path: PathLike, rows: int, cols: int) -> list[tuple[int, int, int, np.ndarray]]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    lines = [(k + 1, ln.split()) for k, ln in enumerate(p.read_text(errors="replace").splitlines()) if ln.strip()]
    if len(lines) % (rows + 1):
        raise PointCloudFormatError(
            f"{p}: {len(lines)} non-empty lines is not a multiple of {rows + 1} "
            f"(each record is an 'i j n' line and {rows} rows of {cols} numbers; truncated?)"
        )
    if not lines:
        raise PointCloudFormatError(f"{p}: empty file (no records)")
    out = []
    for r in range(0, len(lines), rows + 1):
        lineno, head = lines[r]
        try:
            i, j, n = (int(v) for v in head)
        except ValueError:
            raise PointCloudFormatError(f"{p}:{lineno}: expected 'i j n_fragments', got {' '.join(head)!r}") from None
        if min(i, j) < 0 or n < 1:
            raise PointCloudFormatError(f"{p}:{lineno}: fragment indices must be >= 0 and n_fragments >= 1, "
                                        f"got '{i} {j} {n}'")
        block = lines[r + 1 : r + 1 + rows]
        if any(len(tokens) != cols for _, tokens in block):
            bad = next(ln for ln, tokens in block if len(tokens) != cols)
            raise PointCloudFormatError(f"{p}:{bad}: expected {cols} numbers per matrix row")
        try:
            M = np.array([[float(v) for v in tokens] for _, tokens in block], dtype=np.float64)
        except ValueError:
            raise PointCloudFormatError(f"{p}:{block[0][0]}: non-numeric matrix entry") from None
        if not np.isfinite(M).all():
            raise PointCloudFormatError(f"{p}:{block[0][0]}: matrix of record '{i} {j}' has NaN/inf entries")
        out.append((i, j, n, M))
    return out


def read_gt_log(path: PathLike, *, rotation_tol: float = 1e-3) -> list[GtLogEntry]:
    """Parse a 3DMatch-format ``gt.log``.

    Each record is a line ``i j n_fragments`` followed by 4 rows of a 4x4 matrix that maps fragment ``j`` into
    fragment ``i``'s frame, i.e. ``T_target_source`` with source ``j`` and target ``i``.

    Args:
        path: the ``gt.log`` file.
        rotation_tol: tolerance for the orthonormality check (published logs deviate by ~1e-5 to 1e-4).

    Returns:
        Records in file order; ``transform`` is ``(4, 4)`` float64 as stored (not re-orthonormalised).

    Raises:
        FileNotFoundError: missing file.
        PointCloudFormatError: malformed record (message gives file and line) or a non-rigid matrix.
    """
    return [
        GtLogEntry(i, j, n, validate_transform(M, f"{path} (record '{i} {j}')", rotation_tol=rotation_tol))
        for i, j, n, M in _read_records(path, 4, 4)
    ]


def read_gt_info(path: PathLike) -> list[GtInfoEntry]:
    """Parse a 3DMatch ``gt.info``: ``i j n_fragments`` lines each followed by a 6x6 information matrix.

    The information matrix is the one the 3DMatch evaluation uses for its RMSE-style error
    ``e = ξᵀ Λ ξ / Λ[5, 5]`` (``ξ`` the 6-vector of the residual transform); see the 3DMatch toolbox.

    Returns:
        Records in file order, ``information`` ``(6, 6)`` float64.

    Raises:
        FileNotFoundError: missing file.
        PointCloudFormatError: malformed or non-symmetric record.
    """
    out = []
    for i, j, n, M in _read_records(path, 6, 6):
        if not np.allclose(M, M.T, rtol=1e-4, atol=1e-3):
            raise PointCloudFormatError(f"{path} (record '{i} {j}'): information matrix is not symmetric")
        out.append(GtInfoEntry(i, j, n, M))
    return out


def read_overlap_file(path: PathLike) -> dict[tuple[str, int, int], float]:
    """Read an overlap table: whitespace lines ``scene i j overlap`` (``#`` comments allowed).

    ``i j`` are the fragment indices as in ``gt.log`` (target, source); lookups by the readers try both orders,
    since overlap ratios are published for unordered pairs.

    Returns:
        ``{(scene, i, j): overlap}`` with overlap in ``[0, 1]``.

    Raises:
        FileNotFoundError: missing file.
        PointCloudFormatError: a malformed line or an overlap outside ``[0, 1]``.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    table: dict[tuple[str, int, int], float] = {}
    for k, line in enumerate(p.read_text(errors="replace").splitlines(), start=1):
        tokens = line.split("#", 1)[0].replace(",", " ").split()
        if not tokens:
            continue
        try:
            scene, i, j, ov = tokens[0], int(tokens[1]), int(tokens[2]), float(tokens[3])
        except (IndexError, ValueError):
            raise PointCloudFormatError(f"{p}:{k}: expected 'scene i j overlap', got {line.strip()!r}") from None
        if len(tokens) != 4 or not 0.0 <= ov <= 1.0:
            raise PointCloudFormatError(f"{p}:{k}: expected 'scene i j overlap' with overlap in [0, 1]")
        table[(scene, i, j)] = ov
    return table


@dataclass(frozen=True)
class _LogPair:
    scene: str
    source_index: int
    target_index: int
    n_fragments: int
    transform: np.ndarray
    source_file: Path
    target_file: Path
    gt_file: Path
    information: np.ndarray | None
    overlap: float | None


class _GtLogPairs(_PairReader):
    """Pairs listed by per-scene 3DMatch-format ``gt.log`` files (shared by 3DMatch and ETH)."""

    fragment_patterns: Sequence[str] = ("cloud_bin_{k}",)

    def __init__(
        self,
        root: PathLike,
        scenes: Sequence[str] | None,
        voxel_size: float | None,
        max_points: int | None,
        seed: int,
        gt_root: PathLike | None,
        trusted: bool,
        drop_nonfinite: bool,
        invert_gt: bool = False,
        overlap: dict[tuple[str, int, int], float] | None = None,
        overlap_range: tuple[float, float] | None = None,
    ) -> None:
        super().__init__(voxel_size, max_points, seed)
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: no such directory ({type(self).__name__} root)")
        self.gt_root = None if gt_root is None else Path(gt_root)
        self.trusted = trusted
        self.drop_nonfinite = drop_nonfinite
        self.invert_gt = invert_gt
        self.scenes = list(self._discover_scenes() if scenes is None else scenes)
        if not self.scenes:
            raise FileNotFoundError(
                f"{self.root}: no scene folder with fragments ({', '.join(self.fragment_patterns)}) and a gt.log"
            )
        self.pairs: list[_LogPair] = []
        for scene in self.scenes:
            self.pairs.extend(self._scene_pairs(scene, overlap, overlap_range))

    def _gt_candidates(self, scene: str, name: str) -> list[Path]:
        if self.gt_root is not None:
            return [self.gt_root / scene / name]
        return [self.root / scene / name, self.root / f"{scene}-evaluation" / name]

    def _fragment(self, scene: str, k: int) -> Path | None:
        folder = self.root / scene
        for pattern in self.fragment_patterns:
            for ext in _FRAGMENT_EXTENSIONS:
                candidate = folder / (pattern.format(k=k) + ext)
                if candidate.is_file():
                    return candidate
        return None

    def _discover_scenes(self) -> list[str]:
        scenes = []
        for folder in sorted(p for p in self.root.iterdir() if p.is_dir()):
            has_fragments = any(
                next(folder.glob(pattern.format(k="*") + ext), None) is not None
                for pattern in self.fragment_patterns
                for ext in _FRAGMENT_EXTENSIONS
            )
            if has_fragments and any(c.is_file() for c in self._gt_candidates(folder.name, "gt.log")):
                scenes.append(folder.name)
        return scenes

    def _scene_pairs(
        self,
        scene: str,
        overlap: dict[tuple[str, int, int], float] | None,
        overlap_range: tuple[float, float] | None,
    ) -> list[_LogPair]:
        if not (self.root / scene).is_dir():
            raise FileNotFoundError(f"{self.root / scene}: scene folder not found")
        candidates = self._gt_candidates(scene, "gt.log")
        gt_file = next((c for c in candidates if c.is_file()), None)
        if gt_file is None:
            raise FileNotFoundError(f"no gt.log for scene {scene!r}; looked for {', '.join(map(str, candidates))}")
        info_file = next((c for c in self._gt_candidates(scene, "gt.info") if c.is_file()), None)
        info = {} if info_file is None else {(e.i, e.j): e.information for e in read_gt_info(info_file)}
        pairs = []
        for e in read_gt_log(gt_file):
            ov = None
            if overlap is not None:
                ov = overlap.get((scene, e.i, e.j), overlap.get((scene, e.j, e.i)))
                if ov is None or not (overlap_range[0] <= ov < overlap_range[1]):  # type: ignore[index]
                    continue
            src, tgt = self._fragment(scene, e.j), self._fragment(scene, e.i)
            for k, f in ((e.j, src), (e.i, tgt)):
                if f is None:
                    raise FileNotFoundError(
                        f"{gt_file} lists fragment {k} but {self.root / scene} has no "
                        f"{' / '.join(p.format(k=k) for p in self.fragment_patterns)} with an extension in "
                        f"{', '.join(_FRAGMENT_EXTENSIONS)}"
                    )
            T = np.linalg.inv(e.transform) if self.invert_gt else e.transform
            pairs.append(_LogPair(scene, e.j, e.i, e.n_fragments, T, src, tgt, gt_file, info.get((e.i, e.j)), ov))  # type: ignore[arg-type]
        return pairs

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_name(self, index: int) -> str:
        """``meta["name"]`` of item ``index`` (``"<scene>/<j>_to_<i>"``), known without reading any scan."""
        p = self.pairs[self._check_index(index)]
        return f"{p.scene}/{p.source_index}_to_{p.target_index}"

    def __getitem__(self, index: int) -> RegistrationPair:
        p = self.pairs[self._check_index(index)]
        source = read_points(p.source_file, drop_nonfinite=self.drop_nonfinite, trusted=self.trusted)
        target = read_points(p.target_file, drop_nonfinite=self.drop_nonfinite, trusted=self.trusted)
        meta: dict[str, Any] = {
            "name": self.pair_name(index),
            "scene": p.scene,
            "dataset": self.dataset_name,
            "source_file": str(p.source_file),
            "target_file": str(p.target_file),
            "gt_file": str(p.gt_file),
            "source_index": p.source_index,
            "target_index": p.target_index,
            "n_fragments": p.n_fragments,
            "overlap": p.overlap,
        }
        if p.information is not None:
            meta["information"] = p.information
        return self._make_pair(index, source, target, p.transform, meta)


class ThreeDMatchPairs(_GtLogPairs):
    """3DMatch / 3DLoMatch test pairs as :class:`~pcr_tta.types.RegistrationPair` (indoor RGB-D fragments).

    For a ``gt.log`` record ``i j n`` the pair is **source = cloud_bin_j, target = cloud_bin_i** and
    ``T_target_source`` (``(4, 4)`` float64, ``target ≈ R · source + t``) is the stored matrix. ``meta`` has
    ``name`` (``"<scene>/<j>_to_<i>"``), ``scene``, ``dataset`` (the split), ``source_file``, ``target_file``,
    ``gt_file``, ``source_index``, ``target_index``, ``n_fragments``, ``overlap`` (when an overlap file is given,
    else ``None``), ``information`` (the ``gt.info`` 6x6 when present), ``voxel_size`` and raw point counts.

    Splits: the official 3DMatch ``gt.log`` lists only pairs with > 30 % overlap; 3DLoMatch (Predator) pairs have
    10-30 % overlap and come with their own ``gt.log`` files (Predator/GeoTransformer ``benchmarks/3DLoMatch``).
    For ``split="3DLoMatch"`` pass ``gt_root`` pointing at those, and/or an ``overlap_file`` (see
    :func:`read_overlap_file`). With an overlap file, pairs are kept only if their overlap lies in
    ``SPLIT_OVERLAP[split]`` (``[0.3, inf)`` for 3DMatch, ``[0.1, 0.3)`` for 3DLoMatch); pairs missing from the
    file are dropped.

    Args:
        root: folder of scene folders holding ``cloud_bin_<k>.{ply,npz,npy,pth}``.
        scenes: scene folder names; ``None`` = every folder under ``root`` with fragments and a ``gt.log`` (for the
            full benchmark these are :data:`THREEDMATCH_TEST_SCENES`).
        voxel_size: voxel edge (metres) for both clouds; default 5 cm (``DEFAULT_VOXEL_SIZE["indoor"]``), ``None``
            keeps the raw fragments.
        split: ``"3DMatch"`` or ``"3DLoMatch"``.
        overlap_file: optional overlap table used to filter pairs by split.
        gt_root: folder with ``<scene>/gt.log`` (+ ``gt.info``) when the logs live apart from the fragments;
            default: ``root/<scene>/`` then ``root/<scene>-evaluation/``.
        max_points: cap on points per cloud after voxelisation (random subset, reproducible from ``seed``).
        trusted: allow ``.pth`` fragments (pickles; see :func:`pcr_tta.io.read_points`).
        drop_nonfinite: drop NaN/inf points instead of raising.
        seed: seed for the ``max_points`` subsets.

    Raises:
        ValueError: unknown ``split``, or ``3DLoMatch`` without ``gt_root`` or ``overlap_file``.
        FileNotFoundError: missing root, scene, ``gt.log`` or a fragment a ``gt.log`` refers to.
        PointCloudFormatError: malformed ``gt.log``/``gt.info``/overlap file (on construction) or fragment (on access).
    """

    def __init__(
        self,
        root: PathLike,
        scenes: Sequence[str] | None = None,
        voxel_size: float | None = DEFAULT_VOXEL_SIZE["indoor"],
        split: Literal["3DMatch", "3DLoMatch"] = "3DMatch",
        overlap_file: PathLike | None = None,
        *,
        gt_root: PathLike | None = None,
        max_points: int | None = None,
        trusted: bool = False,
        drop_nonfinite: bool = False,
        seed: int = 0,
    ) -> None:
        if split not in SPLIT_OVERLAP:
            raise ValueError(f"split must be one of {list(SPLIT_OVERLAP)}, got {split!r}")
        if split == "3DLoMatch" and gt_root is None and overlap_file is None:
            raise ValueError(
                "split='3DLoMatch' needs gt_root (Predator's benchmarks/3DLoMatch gt.log files) or an overlap_file: "
                "the official 3DMatch gt.log only lists pairs with > 30% overlap"
            )
        self.split = split
        self.dataset_name = split
        overlap = None if overlap_file is None else read_overlap_file(overlap_file)
        super().__init__(
            root,
            scenes,
            voxel_size,
            max_points,
            seed,
            gt_root,
            trusted,
            drop_nonfinite,
            overlap=overlap,
            overlap_range=SPLIT_OVERLAP[split],
        )
