"""KITTI odometry registration pairs (outdoor LiDAR, Velodyne HDL-64E).

Layout (the KITTI odometry download: ``data_odometry_velodyne``, ``data_odometry_calib``, ``data_odometry_poses``)::

    root/sequences/<NN>/velodyne/<XXXXXX>.bin   # float32 x y z reflectance
    root/sequences/<NN>/calib.txt               # the 'Tr:' line (velodyne -> camera 0, 3x4 row-major) is used
    root/poses/<NN>.txt                         # one 3x4 row-major camera-0 pose per frame (camera -> world)

The relative pose source -> target in the velodyne frame is ``inv(Tr) · inv(P_target) · P_source · Tr``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Literal, Sequence

import numpy as np

from ..io import PathLike, PointCloudFormatError, read_points, validate_transform
from ..types import RegistrationPair
from .folder import _PairReader
from .preprocessing import DEFAULT_VOXEL_SIZE, voxel_downsample

__all__ = ["KITTIPairs", "read_kitti_poses", "read_kitti_calib", "kitti_relative_pose", "KITTI_TEST_SEQUENCES"]

#: Test sequences of the FCGF / DGR / PointDSC KITTI protocol (train 0-5, validation 6-7).
KITTI_TEST_SEQUENCES = (8, 9, 10)

#: FCGF searches for the partner frame within this many frames.
_SEARCH_WINDOW = 100


def _homogeneous(rows: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = rows.reshape(3, 4)
    return T


def read_kitti_poses(path: PathLike, *, rotation_tol: float = 1e-3) -> np.ndarray:
    """Read a KITTI ``poses/NN.txt``: one 3x4 row-major camera pose (camera -> world) per line.

    Returns:
        ``(F, 4, 4)`` float64 poses, frame ``f`` at index ``f``.

    Raises:
        FileNotFoundError: missing file.
        PointCloudFormatError: a line without 12 numbers or a non-rigid pose (message gives file and line).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file (KITTI poses)")
    poses = []
    for k, line in enumerate(p.read_text(errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = np.array([float(v) for v in line.split()], dtype=np.float64)
        except ValueError:
            raise PointCloudFormatError(f"{p}:{k}: non-numeric pose entry") from None
        if vals.size != 12:
            raise PointCloudFormatError(f"{p}:{k}: expected 12 numbers (3x4 pose), got {vals.size}")
        poses.append(validate_transform(_homogeneous(vals), f"{p}:{k}", rotation_tol=rotation_tol))
    if not poses:
        raise PointCloudFormatError(f"{p}: no poses")
    return np.stack(poses)


def read_kitti_calib(path: PathLike) -> np.ndarray:
    """Read ``Tr`` (velodyne -> camera 0) from a KITTI odometry ``calib.txt``.

    Returns:
        ``(4, 4)`` float64 ``T_cam0_velo``.

    Raises:
        FileNotFoundError: missing file.
        PointCloudFormatError: no ``Tr:`` line or a malformed one.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file (KITTI calib)")
    for line in p.read_text(errors="replace").splitlines():
        if line.startswith("Tr:"):
            try:
                vals = np.array([float(v) for v in line[3:].split()], dtype=np.float64)
            except ValueError:
                raise PointCloudFormatError(f"{p}: non-numeric 'Tr:' line") from None
            if vals.size != 12:
                raise PointCloudFormatError(f"{p}: 'Tr:' line has {vals.size} numbers, expected 12")
            return validate_transform(_homogeneous(vals), f"{p} (Tr)")
    raise PointCloudFormatError(f"{p}: no 'Tr:' line (velodyne -> camera calibration)")


def kitti_relative_pose(P_source: np.ndarray, P_target: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """``T_target_source`` in the velodyne frame: ``inv(Tr) · inv(P_target) · P_source · Tr``.

    Args:
        P_source, P_target: ``(4, 4)`` camera-0 poses (camera -> world) of the two frames.
        Tr: ``(4, 4)`` velodyne -> camera-0 calibration.

    Returns:
        ``(4, 4)`` float64 transform mapping source velodyne points into the target velodyne frame.
    """
    return np.linalg.inv(Tr) @ np.linalg.inv(P_target) @ P_source @ Tr


def _fcgf_pairs(frames: Sequence[int], centres: np.ndarray, min_distance: float) -> list[tuple[int, int]]:
    available = set(frames)
    pairs = []
    cur = frames[0]
    while cur <= frames[-1]:
        if cur not in available:
            cur += 1
            continue
        window = centres[cur : cur + _SEARCH_WINDOW]
        hits = np.nonzero(np.linalg.norm(window - centres[cur], axis=1) > min_distance)[0]
        if hits.size == 0:
            cur += 1
            continue
        nxt = cur + int(hits[0]) - 1  # FCGF/DGR take the frame *before* the first one beyond min_distance
        if nxt > cur and nxt in available:
            pairs.append((cur, nxt))
            cur = nxt + 1
        else:
            cur += 1
    return pairs


def _every_frame_pairs(frames: Sequence[int], centres: np.ndarray, min_distance: float) -> list[tuple[int, int]]:
    pairs = []
    for a, i in enumerate(frames):
        for j in frames[a + 1 :]:
            if j - i >= _SEARCH_WINDOW:
                break
            if np.linalg.norm(centres[j] - centres[i]) >= min_distance:
                pairs.append((i, j))
                break
    return pairs


class KITTIPairs(_PairReader):
    """KITTI odometry LiDAR pairs as :class:`~pcr_tta.types.RegistrationPair` (velodyne frame, metres).

    ``T_target_source`` (``(4, 4)`` float64) maps the source scan into the target scan's velodyne frame,
    ``inv(Tr) · inv(P_target) · P_source · Tr``, optionally refined by ICP. Reflectance is dropped.

    Pair selection (distances between camera centres, i.e. the translations of the poses):

    - ``protocol="fcgf"`` (default) reproduces FCGF's / DGR's ``KITTIPairDataset`` loop: start at the first
      frame ``c``; among frames ``c .. c+99`` find the first ``k`` farther than ``min_distance`` from ``c``; pair
      ``c`` with ``k - 1`` (sic: the frame just before, so the distance is at most ``min_distance``), then continue
      at ``k``. If no frame in the window is far enough, or ``k - 1`` has no scan or equals ``c``, move to
      ``c + 1``. Pairs do not overlap in time. Source = earlier frame, target = later frame.
    - ``protocol="every_frame"``: every frame ``i`` is paired with the first later frame ``j`` (with a scan,
      ``j - i < 100``) whose distance is at least ``min_distance``.
    - ``pairs=[(seq, source_frame, target_frame), ...]`` overrides both.

    ``meta`` holds ``name`` (``"<NN>/<source>_to_<target>"``), ``scene`` and ``sequence`` (``"NN"``),
    ``dataset`` (``"KITTI"``), ``source_file``, ``target_file``, ``source_frame``, ``target_frame``,
    ``distance`` (camera-centre distance, metres), ``icp_refined``, ``voxel_size`` and raw point counts.

    Args:
        root: KITTI odometry root (holding ``sequences/`` and ``poses/``).
        sequences: sequence numbers to use (default the test sequences 8, 9, 10); ignored when ``pairs`` is set.
        min_distance: pair distance threshold, metres (10 m in FCGF/DGR).
        voxel_size: voxel edge for both clouds; default 30 cm (``DEFAULT_VOXEL_SIZE["outdoor"]``), ``None`` raw.
        icp_refine: refine the pose ground truth with Open3D point-to-point ICP started at it, on clouds
            downsampled to ``icp_voxel_size`` with correspondence distance ``icp_max_distance`` and at most
            ``icp_max_iterations`` iterations (FCGF: 5 cm, 0.2 m, 200). Results are cached per pair in memory.
        pairs: explicit ``(sequence, source_frame, target_frame)`` triples.
        protocol: ``"fcgf"`` or ``"every_frame"`` (see above).
        max_points: cap on points per cloud after voxelisation (random subset, reproducible from ``seed``).
        seed: seed for the ``max_points`` subsets.

    Raises:
        ValueError: bad arguments.
        FileNotFoundError: missing root, sequence, poses, calib, or a scan an explicit pair needs.
        PointCloudFormatError: malformed poses/calib (on construction) or scans (on access).
    """

    dataset_name = "KITTI"

    def __init__(
        self,
        root: PathLike,
        sequences: Iterable[int] = KITTI_TEST_SEQUENCES,
        min_distance: float = 10.0,
        voxel_size: float | None = DEFAULT_VOXEL_SIZE["outdoor"],
        icp_refine: bool = False,
        *,
        pairs: Sequence[tuple[int, int, int]] | None = None,
        protocol: Literal["fcgf", "every_frame"] = "fcgf",
        icp_voxel_size: float = 0.05,
        icp_max_distance: float = 0.2,
        icp_max_iterations: int = 200,
        max_points: int | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(voxel_size, max_points, seed)
        if protocol not in ("fcgf", "every_frame"):
            raise ValueError(f"protocol must be 'fcgf' or 'every_frame', got {protocol!r}")
        if not min_distance >= 0:
            raise ValueError(f"min_distance must be >= 0 metres, got {min_distance}")
        if not (icp_voxel_size > 0 and icp_max_distance > 0 and icp_max_iterations >= 1):
            raise ValueError("icp_voxel_size and icp_max_distance must be positive and icp_max_iterations >= 1")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: no such directory (KITTI root)")
        self.min_distance = float(min_distance)
        self.protocol = protocol
        self.icp_refine = icp_refine
        self.icp_voxel_size = icp_voxel_size
        self.icp_max_distance = icp_max_distance
        self.icp_max_iterations = icp_max_iterations
        self._poses: dict[int, np.ndarray] = {}
        self._calib: dict[int, np.ndarray] = {}
        self._icp_cache: dict[tuple[int, int, int], np.ndarray] = {}
        if pairs is not None:
            self.pairs = [(int(s), int(a), int(b)) for s, a, b in pairs]
            for s, a, b in self.pairs:
                for frame in (a, b):
                    self._pose(s, frame)
                    if not self._scan_file(s, frame).is_file():
                        raise FileNotFoundError(f"{self._scan_file(s, frame)}: scan of pair {(s, a, b)} not found")
        else:
            self.pairs = []
            for s in sequences:
                self.pairs.extend((int(s), a, b) for a, b in self._select_pairs(int(s)))

    def _scan_file(self, seq: int, frame: int) -> Path:
        return self.root / "sequences" / f"{seq:02d}" / "velodyne" / f"{frame:06d}.bin"

    def _load_poses(self, seq: int) -> np.ndarray:
        if seq not in self._poses:
            self._poses[seq] = read_kitti_poses(self.root / "poses" / f"{seq:02d}.txt")
            self._calib[seq] = read_kitti_calib(self.root / "sequences" / f"{seq:02d}" / "calib.txt")
        return self._poses[seq]

    def _pose(self, seq: int, frame: int) -> np.ndarray:
        poses = self._load_poses(seq)
        if not 0 <= frame < len(poses):
            raise PointCloudFormatError(
                f"{self.root / 'poses' / f'{seq:02d}.txt'}: no pose for frame {frame} (file has {len(poses)})"
            )
        return poses[frame]

    def _select_pairs(self, seq: int) -> list[tuple[int, int]]:
        velodyne = self.root / "sequences" / f"{seq:02d}" / "velodyne"
        if not velodyne.is_dir():
            raise FileNotFoundError(f"{velodyne}: sequence {seq:02d} has no velodyne folder")
        poses = self._load_poses(seq)
        frames = sorted(int(f.stem) for f in velodyne.glob("*.bin") if f.stem.isdigit() and int(f.stem) < len(poses))
        if not frames:
            return []
        centres = poses[:, :3, 3]
        select = _fcgf_pairs if self.protocol == "fcgf" else _every_frame_pairs
        return select(frames, centres, self.min_distance)

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_name(self, index: int) -> str:
        """``meta["name"]`` of item ``index`` (``"<NN>/<source>_to_<target>"``), known without reading a scan."""
        seq, a, b = self.pairs[self._check_index(index)]
        return f"{seq:02d}/{a:06d}_to_{b:06d}"

    def ground_truth(self, index: int) -> np.ndarray:
        """``(4, 4)`` float64 ``T_target_source`` of pair ``index`` from the poses (not ICP-refined)."""
        seq, a, b = self.pairs[self._check_index(index)]
        return kitti_relative_pose(self._pose(seq, a), self._pose(seq, b), self._calib[seq])

    def _refine(self, key: tuple[int, int, int], source, target, T: np.ndarray) -> np.ndarray:
        if key not in self._icp_cache:
            import open3d as o3d

            reg = o3d.pipelines.registration
            src = o3d.geometry.PointCloud()
            src.points = o3d.utility.Vector3dVector(voxel_downsample(source, self.icp_voxel_size).double().numpy())
            tgt = o3d.geometry.PointCloud()
            tgt.points = o3d.utility.Vector3dVector(voxel_downsample(target, self.icp_voxel_size).double().numpy())
            result = reg.registration_icp(
                src,
                tgt,
                self.icp_max_distance,
                T,
                reg.TransformationEstimationPointToPoint(False),
                reg.ICPConvergenceCriteria(max_iteration=self.icp_max_iterations),
            )
            self._icp_cache[key] = np.array(result.transformation, dtype=np.float64)
        return self._icp_cache[key]

    def __getitem__(self, index: int) -> RegistrationPair:
        index = self._check_index(index)
        seq, a, b = self.pairs[index]
        src_file, tgt_file = self._scan_file(seq, a), self._scan_file(seq, b)
        source, target = read_points(src_file), read_points(tgt_file)
        T = self.ground_truth(index)
        if self.icp_refine:
            T = self._refine((seq, a, b), source, target, T)
        distance = float(np.linalg.norm(self._pose(seq, a)[:3, 3] - self._pose(seq, b)[:3, 3]))
        meta: dict[str, Any] = {
            "name": self.pair_name(index),
            "scene": f"{seq:02d}",
            "sequence": f"{seq:02d}",
            "dataset": self.dataset_name,
            "source_file": str(src_file),
            "target_file": str(tgt_file),
            "source_frame": a,
            "target_frame": b,
            "distance": distance,
            "icp_refined": self.icp_refine,
        }
        return self._make_pair(index, source, target, T, meta)
