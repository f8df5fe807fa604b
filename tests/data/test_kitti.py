"""Specification of the KITTI reader: velodyne-frame ground truth inv(Tr)·inv(P_t)·P_s·Tr and FCGF pair selection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pcr_tta.data.kitti import (
    KITTI_TEST_SEQUENCES,
    KITTIPairs,
    kitti_relative_pose,
    read_kitti_calib,
    read_kitti_poses,
)
from pcr_tta.io import PointCloudFormatError

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
SAMPLE = SHARED / "formats" / "kitti"
UNIFORM = SHARED / "pairs" / "kitti_seq00"


def median_nn(source: np.ndarray, target: np.ndarray, T: np.ndarray) -> float:
    """Median distance (m) from each transformed source point to its nearest target point."""
    moved = source @ T[:3, :3].T + T[:3, 3]
    return float(np.median(cKDTree(target).query(moved)[0]))


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# A velodyne -> camera calibration with KITTI's axis swap (x forward -> z forward) and a small offset.
TR = np.eye(4)
TR[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
TR[:3, 3] = [0.01, -0.05, -0.3]


def make_sequence(root: Path, seq: int = 3, n_frames: int = 30, spacing: float = 1.0, scans=None) -> np.ndarray:
    """A car driving along camera z at ``spacing`` m/frame while turning; scans observe fixed world points."""
    poses = []
    for f in range(n_frames):
        P = np.eye(4)
        P[:3, :3] = _rot_y(0.01 * f)
        P[:3, 3] = [0.0, 0.0, spacing * f]
        poses.append(P)
    (root / "poses").mkdir(parents=True, exist_ok=True)
    np.savetxt(root / "poses" / f"{seq:02d}.txt", np.stack([P[:3].reshape(-1) for P in poses]), fmt="%.12e")
    seq_dir = root / "sequences" / f"{seq:02d}"
    (seq_dir / "velodyne").mkdir(parents=True)
    (seq_dir / "calib.txt").write_text(
        "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: " + " ".join(f"{v:.12e}" for v in TR[:3].reshape(-1)) + "\n"
    )
    world = np.random.default_rng(0).uniform(-20, 20, size=(200, 3))
    for f in range(n_frames) if scans is None else scans:
        # velodyne points of world points: inv(Tr) · inv(P) · world
        M = np.linalg.inv(TR) @ np.linalg.inv(poses[f])
        velo = world @ M[:3, :3].T + M[:3, 3]
        scan = np.concatenate([velo, np.full((len(velo), 1), 0.5)], axis=1).astype(np.float32)
        scan.tofile(seq_dir / "velodyne" / f"{f:06d}.bin")
    return np.stack(poses)


@pytest.fixture(scope="module")
def real_dataset() -> KITTIPairs:
    if not (SAMPLE / "poses" / "00.txt").is_file():
        pytest.skip("shared KITTI sample not available")
    return KITTIPairs(SAMPLE, pairs=[(0, 1, 0), (0, 5, 1)])


@pytest.fixture(scope="module")
def real_pairs(real_dataset):
    return [real_dataset[0], real_dataset[1]]


class TestReadKittiPoses:
    def test_round_trip(self, tmp_path):
        poses = make_sequence(tmp_path, n_frames=4)
        np.testing.assert_allclose(read_kitti_poses(tmp_path / "poses" / "03.txt"), poses, atol=1e-10)

    def test_short_line_names_file_and_line(self, tmp_path):
        (tmp_path / "00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
        with pytest.raises(PointCloudFormatError, match=r"00\.txt:2.*12 numbers"):
            read_kitti_poses(tmp_path / "00.txt")

    @pytest.mark.shared_data
    def test_real_poses(self):
        if not (SAMPLE / "poses" / "00.txt").is_file():
            pytest.skip("shared KITTI sample not available")
        poses = read_kitti_poses(SAMPLE / "poses" / "00.txt")
        assert poses.shape == (16, 4, 4) and poses.dtype == np.float64


class TestReadKittiCalib:
    def test_reads_tr_line(self, tmp_path):
        make_sequence(tmp_path, n_frames=1)
        np.testing.assert_allclose(read_kitti_calib(tmp_path / "sequences" / "03" / "calib.txt"), TR, atol=1e-12)

    def test_missing_tr_line(self, tmp_path):
        (tmp_path / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
        with pytest.raises(PointCloudFormatError, match=r"calib\.txt.*Tr"):
            read_kitti_calib(tmp_path / "calib.txt")


class TestKittiRelativePose:
    def test_maps_source_scan_onto_target_scan(self):
        P_s, P_t = np.eye(4), np.eye(4)
        P_s[:3, :3], P_s[:3, 3] = _rot_y(0.2), [1.0, 0.0, 3.0]
        P_t[:3, 3] = [0.0, 0.5, 8.0]
        world = np.random.default_rng(1).normal(size=(10, 3))
        to_velo = lambda P: np.linalg.inv(TR) @ np.linalg.inv(P)  # noqa: E731
        src = world @ to_velo(P_s)[:3, :3].T + to_velo(P_s)[:3, 3]
        tgt = world @ to_velo(P_t)[:3, :3].T + to_velo(P_t)[:3, 3]
        T = kitti_relative_pose(P_s, P_t, TR)
        np.testing.assert_allclose(src @ T[:3, :3].T + T[:3, 3], tgt, atol=1e-10)


class TestKITTIPairs:
    def test_defaults(self):
        assert KITTI_TEST_SEQUENCES == (8, 9, 10)

    def test_fcgf_protocol_takes_frame_before_first_beyond(self, tmp_path):
        make_sequence(tmp_path, spacing=1.0)
        ds = KITTIPairs(tmp_path, sequences=[3], min_distance=10.0, voxel_size=None)
        # frame 11 is the first > 10 m from 0, FCGF pairs 0 with 10 and restarts at 11; no frame is > 10 m from 22.
        assert ds.pairs == [(3, 0, 10), (3, 11, 21)]

    def test_every_frame_protocol(self, tmp_path):
        make_sequence(tmp_path, spacing=1.0)
        ds = KITTIPairs(tmp_path, sequences=[3], min_distance=10.0, voxel_size=None, protocol="every_frame")
        assert ds.pairs == [(3, i, i + 10) for i in range(20)]

    def test_selection_skips_frames_without_scans(self, tmp_path):
        make_sequence(tmp_path, scans=[0, 2, 3, 9])
        ds = KITTIPairs(tmp_path, sequences=[3], min_distance=2.5, voxel_size=None, protocol="every_frame")
        assert ds.pairs == [(3, 0, 3), (3, 2, 9), (3, 3, 9)]

    def test_synthetic_ground_truth_is_exact(self, tmp_path):
        make_sequence(tmp_path)
        ds = KITTIPairs(tmp_path, sequences=[3], min_distance=10.0, voxel_size=None)
        p = ds[1]
        assert p.meta["name"] == "03/000011_to_000021" == ds.pair_name(1) and p.meta["distance"] == pytest.approx(10.0)
        assert p.meta["source_frame"] == 11 and p.meta["target_frame"] == 21 and p.meta["dataset"] == "KITTI"
        s, t, T = p.source.double().numpy(), p.target.double().numpy(), p.T_target_source.numpy()
        np.testing.assert_allclose(s @ T[:3, :3].T + T[:3, 3], t, atol=1e-4)
        assert p.source.dtype == torch.float32 and p.T_target_source.dtype == torch.float64

    def test_explicit_pair_with_missing_scan(self, tmp_path):
        make_sequence(tmp_path, scans=[0, 1])
        with pytest.raises(FileNotFoundError, match="000002.bin"):
            KITTIPairs(tmp_path, pairs=[(3, 0, 2)])

    def test_explicit_pair_without_pose(self, tmp_path):
        make_sequence(tmp_path, n_frames=3)
        with pytest.raises(PointCloudFormatError, match=r"03\.txt.*frame 7"):
            KITTIPairs(tmp_path, pairs=[(3, 0, 7)])

    def test_missing_sequence(self, tmp_path):
        make_sequence(tmp_path, n_frames=3)
        with pytest.raises(FileNotFoundError, match="sequence 08"):
            KITTIPairs(tmp_path)

    def test_bad_arguments(self, tmp_path):
        make_sequence(tmp_path, n_frames=3)
        with pytest.raises(ValueError, match="protocol"):
            KITTIPairs(tmp_path, sequences=[3], protocol="dgr")  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="min_distance"):
            KITTIPairs(tmp_path, sequences=[3], min_distance=-1.0)

    @pytest.mark.shared_data
    def test_real_ground_truth_matches_uniform_pairs(self, real_pairs):
        if not UNIFORM.is_dir():
            pytest.skip("shared uniform KITTI pairs not available")
        for p, folder in zip(real_pairs, ["frame000001_to_frame000000", "frame000005_to_frame000001"]):
            np.testing.assert_allclose(p.T_target_source.numpy(), np.load(UNIFORM / folder / "T_gt.npy"), atol=1e-5)
            assert p.meta["voxel_size"] == 0.3

    @pytest.mark.shared_data
    def test_real_direction_by_nearest_neighbours(self, real_pairs):
        for p in real_pairs:
            s, t, T = p.source.double().numpy(), p.target.double().numpy(), p.T_target_source.numpy()
            aligned = median_nn(s, t, T)
            # LiDAR ring spacing bounds how far a small (0.7 m) motion can push the median; hence 0.6, not less.
            assert aligned < 0.2, p.meta["name"]
            assert aligned < 0.6 * median_nn(s, t, np.eye(4)), p.meta["name"]
            assert aligned < 0.6 * median_nn(s, t, np.linalg.inv(T)), p.meta["name"]

    @pytest.mark.shared_data
    def test_real_pair_selection(self):
        if not (SAMPLE / "poses" / "00.txt").is_file():
            pytest.skip("shared KITTI sample not available")
        # Scans 0, 1, 5 exist; camera centres are ~0.7 m apart per frame.
        assert KITTIPairs(SAMPLE, sequences=[0], min_distance=1.0).pairs == [(0, 0, 1)]
        assert KITTIPairs(SAMPLE, sequences=[0], min_distance=0.5, protocol="every_frame").pairs == [
            (0, 0, 1),
            (0, 1, 5),
        ]
        assert KITTIPairs(SAMPLE, sequences=[0]).pairs == []  # frame 13 (last within 10 m of 0) has no scan

    @pytest.mark.shared_data
    def test_real_icp_refinement_is_small_and_cached(self):
        if not (SAMPLE / "poses" / "00.txt").is_file():
            pytest.skip("shared KITTI sample not available")
        ds = KITTIPairs(SAMPLE, pairs=[(0, 5, 1)], icp_refine=True, icp_voxel_size=0.3, icp_max_distance=0.5)
        first = ds[0]
        T_icp, T_pose = first.T_target_source.numpy(), ds.ground_truth(0)
        assert first.meta["icp_refined"]
        assert 1e-6 < np.linalg.norm(T_icp[:3, 3] - T_pose[:3, 3]) < 0.1  # poses agree with ICP to a few cm
        s, t = first.source.double().numpy(), first.target.double().numpy()
        assert median_nn(s, t, T_icp) < 1.05 * median_nn(s, t, T_pose)
        assert torch.equal(ds[0].T_target_source, first.T_target_source) and len(ds._icp_cache) == 1
