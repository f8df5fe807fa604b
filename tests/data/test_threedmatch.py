"""Specification of the 3DMatch reader: gt.log record 'i j' yields source = cloud_bin_j, target = cloud_bin_i."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pcr_tta.data.threedmatch import (
    SPLIT_OVERLAP,
    THREEDMATCH_TEST_SCENES,
    GtLogEntry,
    ThreeDMatchPairs,
    read_gt_info,
    read_gt_log,
    read_overlap_file,
)
from pcr_tta.io import PointCloudFormatError, write_points
from pcr_tta.types import RegistrationPair

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
SAMPLE = SHARED / "formats" / "3dmatch"
SCENE = "7-scenes-redkitchen"


def median_nn(source: np.ndarray, target: np.ndarray, T: np.ndarray) -> float:
    """Median distance (m) from each transformed source point to its nearest target point."""
    moved = source @ T[:3, :3].T + T[:3, 3]
    return float(np.median(cKDTree(target).query(moved)[0]))


def _transform(angle: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


def _write_log(path: Path, records: list[tuple[int, int, np.ndarray]], n: int = 3, rows: int = 4) -> None:
    lines = []
    for i, j, M in records:
        lines.append(f"{i}\t {j}\t {n}\t")
        lines.extend(" ".join(f"{v:.9e}" for v in row) for row in M[:rows])
    path.write_text("\n".join(lines) + "\n")


def make_scene(root: Path, scene: str = "scene-a", ext: str = ".ply", stem: str = "cloud_bin_{k}", gt_dir=None):
    """Fragments 0, 1, 2 of one random scene; gt.log records (0,1) and (1,2) with the 3DMatch direction."""
    rng = np.random.default_rng(0)
    world = rng.uniform(-1.0, 1.0, size=(300, 3))
    poses = [np.eye(4), _transform(0.3, (0.2, 0.0, -0.1)), _transform(-0.4, (0.0, 0.3, 0.2))]  # fragment -> world
    folder = root / scene
    folder.mkdir(parents=True)
    for k, P in enumerate(poses):
        local = (world - P[:3, 3]) @ P[:3, :3]  # inv(P) applied to world points
        path = folder / (stem.format(k=k) + ext)
        if ext == ".npz":
            np.savez(path, pcd=local.astype(np.float32))
        else:
            write_points(path, local.astype(np.float32))
    # The record 'i j' maps fragment j into fragment i: inv(P_i) @ P_j.
    records = [(0, 1, np.linalg.inv(poses[0]) @ poses[1]), (1, 2, np.linalg.inv(poses[1]) @ poses[2])]
    gt_folder = folder if gt_dir is None else gt_dir / scene
    gt_folder.mkdir(parents=True, exist_ok=True)
    _write_log(gt_folder / "gt.log", records)
    return records


@pytest.fixture(scope="module")
def real_pairs() -> list[RegistrationPair]:
    if not (SAMPLE / SCENE / "gt.log").is_file():
        pytest.skip("shared 3DMatch sample not available")
    ds = ThreeDMatchPairs(SAMPLE)
    return [ds[k] for k in range(len(ds))]


class TestReadGtLog:
    @pytest.mark.shared_data
    def test_real_log(self):
        if not (SAMPLE / SCENE / "gt.log").is_file():
            pytest.skip("shared 3DMatch sample not available")
        entries = read_gt_log(SAMPLE / SCENE / "gt.log")
        assert [(e.i, e.j, e.n_fragments) for e in entries] == [(0, 1, 60), (0, 4, 60), (1, 4, 60)]
        assert all(e.transform.shape == (4, 4) and e.transform.dtype == np.float64 for e in entries)
        np.testing.assert_allclose(entries[0].transform[0, 3], -1.15576939e-01)

    def test_round_trip(self, tmp_path):
        records = make_scene(tmp_path)
        entries = read_gt_log(tmp_path / "scene-a" / "gt.log")
        assert isinstance(entries[0], GtLogEntry)
        for e, (i, j, M) in zip(entries, records):
            assert (e.i, e.j) == (i, j)
            np.testing.assert_allclose(e.transform, M, atol=1e-8)

    def test_truncated_record_names_file(self, tmp_path):
        _write_log(tmp_path / "gt.log", [(0, 1, np.eye(4))], rows=3)
        with pytest.raises(PointCloudFormatError, match=r"gt\.log.*not a multiple of 5"):
            read_gt_log(tmp_path / "gt.log")

    def test_bad_row_names_line(self, tmp_path):
        (tmp_path / "gt.log").write_text("0 1 3\n1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n")
        with pytest.raises(PointCloudFormatError, match=r"gt\.log:3"):
            read_gt_log(tmp_path / "gt.log")

    @pytest.mark.parametrize("text, match", [
        ("", "empty file"),
        ("-1 1 3\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", r"gt\.log:1: fragment indices must be >= 0"),
        ("0 1 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "n_fragments >= 1"),
        ("0 1 3\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\x00\x00\x00\n", "not a multiple of 5"),
    ])
    def test_malformed_logs_name_the_problem(self, tmp_path, text, match):
        (tmp_path / "gt.log").write_text(text)
        with pytest.raises(PointCloudFormatError, match=match):
            read_gt_log(tmp_path / "gt.log")

    def test_non_rigid_matrix(self, tmp_path):
        _write_log(tmp_path / "gt.log", [(0, 1, np.diag([2.0, 1.0, 1.0, 1.0]))])
        with pytest.raises(PointCloudFormatError, match=r"gt\.log \(record '0 1'\).*orthonormal"):
            read_gt_log(tmp_path / "gt.log")

    def test_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="gt.log"):
            read_gt_log(tmp_path / "gt.log")


class TestReadGtInfo:
    @pytest.mark.shared_data
    def test_real_info(self):
        if not (SAMPLE / SCENE / "gt.info").is_file():
            pytest.skip("shared 3DMatch sample not available")
        entries = read_gt_info(SAMPLE / SCENE / "gt.info")
        assert [(e.i, e.j) for e in entries] == [(0, 1), (0, 4), (1, 4)]
        assert entries[0].information.shape == (6, 6)
        assert entries[0].information[0, 0] == pytest.approx(5000.0)

    def test_asymmetric_rejected(self, tmp_path):
        M = np.eye(6)
        M[0, 5] = 3.0
        _write_log(tmp_path / "gt.info", [(0, 1, M)], rows=6)
        with pytest.raises(PointCloudFormatError, match=r"gt\.info.*symmetric"):
            read_gt_info(tmp_path / "gt.info")


class TestReadOverlapFile:
    def test_parse(self, tmp_path):
        (tmp_path / "ov.txt").write_text("# scene i j overlap\nscene-a 0 1 0.55\nscene-a 1 2 0.2\n")
        assert read_overlap_file(tmp_path / "ov.txt") == {("scene-a", 0, 1): 0.55, ("scene-a", 1, 2): 0.2}

    def test_bad_line(self, tmp_path):
        (tmp_path / "ov.txt").write_text("scene-a 0 1\n")
        with pytest.raises(PointCloudFormatError, match=r"ov\.txt:1"):
            read_overlap_file(tmp_path / "ov.txt")

    def test_overlap_out_of_range(self, tmp_path):
        (tmp_path / "ov.txt").write_text("scene-a 0 1 1.5\n")
        with pytest.raises(PointCloudFormatError, match=r"\[0, 1\]"):
            read_overlap_file(tmp_path / "ov.txt")


class TestThreeDMatchPairs:
    def test_standard_scenes_constant(self):
        assert len(THREEDMATCH_TEST_SCENES) == 8 and SCENE in THREEDMATCH_TEST_SCENES
        assert SPLIT_OVERLAP["3DLoMatch"] == (0.1, 0.3)

    @pytest.mark.shared_data
    def test_real_pairs_source_is_j_target_is_i(self, real_pairs):
        assert [p.meta["name"] for p in real_pairs] == [f"{SCENE}/1_to_0", f"{SCENE}/4_to_0", f"{SCENE}/4_to_1"]
        p = real_pairs[1]
        assert p.meta["source_file"].endswith("cloud_bin_4.ply") and p.meta["target_file"].endswith("cloud_bin_0.ply")
        assert p.meta["dataset"] == "3DMatch" and p.meta["scene"] == SCENE and p.meta["voxel_size"] == 0.05
        assert p.source.dtype == torch.float32 and p.T_target_source.dtype == torch.float64
        assert p.meta["information"].shape == (6, 6)
        assert p.source.shape[0] < p.meta["num_source_raw"]  # 5 cm voxel grid applied

    @pytest.mark.shared_data
    def test_real_direction_by_nearest_neighbours(self, real_pairs):
        for p in real_pairs:
            s, t, T = p.source.double().numpy(), p.target.double().numpy(), p.T_target_source.numpy()
            aligned = median_nn(s, t, T)
            assert aligned < 0.08, p.meta["name"]
            assert aligned < 0.4 * median_nn(s, t, np.eye(4)), p.meta["name"]
            assert aligned < 0.4 * median_nn(s, t, np.linalg.inv(T)), p.meta["name"]

    @pytest.mark.shared_data
    def test_real_matches_uniform_pairs(self, real_pairs):
        for p in real_pairs:
            pair_dir = SHARED / "pairs" / "3dmatch_redkitchen" / f"bin{p.meta['source_index']}_to_bin{p.meta['target_index']}"
            if not pair_dir.is_dir():
                pytest.skip("shared uniform 3DMatch pairs not available")
            np.testing.assert_allclose(p.T_target_source.numpy(), np.load(pair_dir / "T_gt.npy"), atol=1e-4)

    @pytest.mark.parametrize("ext", [".ply", ".npz", ".npy"])
    def test_synthetic_layout_aligns_exactly(self, tmp_path, ext):
        make_scene(tmp_path, ext=ext)
        ds = ThreeDMatchPairs(tmp_path, voxel_size=None)
        assert len(ds) == 2 and ds.scenes == ["scene-a"]
        for p in ds:
            s, t, T = p.source.double().numpy(), p.target.double().numpy(), p.T_target_source.numpy()
            assert median_nn(s, t, T) < 1e-5
            assert p.meta["overlap"] is None and "information" not in p.meta

    def test_evaluation_folder_and_gt_root(self, tmp_path):
        make_scene(tmp_path / "official", gt_dir=None)
        (tmp_path / "official" / "scene-a-evaluation").mkdir()
        (tmp_path / "official" / "scene-a" / "gt.log").rename(tmp_path / "official" / "scene-a-evaluation" / "gt.log")
        assert len(ThreeDMatchPairs(tmp_path / "official", voxel_size=None)) == 2
        make_scene(tmp_path / "frags", gt_dir=tmp_path / "logs")
        (tmp_path / "frags" / "scene-a" / "gt.log").unlink(missing_ok=True)
        assert len(ThreeDMatchPairs(tmp_path / "frags", gt_root=tmp_path / "logs", voxel_size=None)) == 2

    def test_overlap_file_selects_split(self, tmp_path):
        make_scene(tmp_path / "d")
        (tmp_path / "ov.txt").write_text("scene-a 0 1 0.55\nscene-a 2 1 0.2\n")  # order of i, j may differ
        hi = ThreeDMatchPairs(tmp_path / "d", voxel_size=None, overlap_file=tmp_path / "ov.txt")
        lo = ThreeDMatchPairs(tmp_path / "d", voxel_size=None, split="3DLoMatch", overlap_file=tmp_path / "ov.txt")
        assert len(hi) == 1 and hi[0].meta["name"] == "scene-a/1_to_0"
        assert len(lo) == 1 and lo[0].meta["name"] == "scene-a/2_to_1"
        assert lo[0].meta["overlap"] == pytest.approx(0.2) and lo[0].meta["dataset"] == "3DLoMatch"

    def test_lomatch_needs_a_source_of_low_overlap_pairs(self, tmp_path):
        make_scene(tmp_path)
        with pytest.raises(ValueError, match="3DLoMatch"):
            ThreeDMatchPairs(tmp_path, split="3DLoMatch")
        with pytest.raises(ValueError, match="split"):
            ThreeDMatchPairs(tmp_path, split="lomatch")  # type: ignore[arg-type]

    def test_max_points_is_reproducible(self, tmp_path):
        make_scene(tmp_path)
        a = ThreeDMatchPairs(tmp_path, voxel_size=None, max_points=50)[0]
        b = ThreeDMatchPairs(tmp_path, voxel_size=None, max_points=50)[0]
        c = ThreeDMatchPairs(tmp_path, voxel_size=None, max_points=50, seed=1)[0]
        assert a.source.shape == (50, 3) and torch.equal(a.source, b.source) and not torch.equal(a.source, c.source)

    def test_pth_fragments_need_trusted(self, tmp_path):
        make_scene(tmp_path, ext=".npy")
        for k in range(3):
            f = tmp_path / "scene-a" / f"cloud_bin_{k}.npy"
            torch.save(np.load(f), f.with_suffix(".pth"))
            f.unlink()
        with pytest.raises(PointCloudFormatError, match="trusted=True"):
            ThreeDMatchPairs(tmp_path, voxel_size=None)[0]
        assert ThreeDMatchPairs(tmp_path, voxel_size=None, trusted=True)[0].source.shape == (300, 3)

    def test_missing_fragment_named(self, tmp_path):
        make_scene(tmp_path)
        (tmp_path / "scene-a" / "cloud_bin_2.ply").unlink()
        with pytest.raises(FileNotFoundError, match="fragment 2"):
            ThreeDMatchPairs(tmp_path)

    def test_missing_scene_and_root(self, tmp_path):
        make_scene(tmp_path)
        with pytest.raises(FileNotFoundError, match="scene-b"):
            ThreeDMatchPairs(tmp_path, scenes=["scene-b"])
        with pytest.raises(FileNotFoundError):
            ThreeDMatchPairs(tmp_path / "nope")
        with pytest.raises(FileNotFoundError, match="no scene folder"):
            ThreeDMatchPairs(tmp_path / "scene-a")

    def test_index_out_of_range(self, tmp_path):
        make_scene(tmp_path)
        ds = ThreeDMatchPairs(tmp_path, voxel_size=None)
        assert ds[-1].meta["name"] == "scene-a/2_to_1"
        with pytest.raises(IndexError):
            ds[2]

    def test_bad_voxel_size(self, tmp_path):
        make_scene(tmp_path)
        with pytest.raises(ValueError, match="voxel_size"):
            ThreeDMatchPairs(tmp_path, voxel_size=0.0)
