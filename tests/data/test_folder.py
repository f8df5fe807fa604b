"""Specification of FolderPairs: one folder per pair, T_gt maps source onto target, meta.json lands in meta."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pcr_tta.data.folder import FolderPairs, find_pair_folders
from pcr_tta.io import PointCloudFormatError, write_points

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
PAIRS = SHARED / "pairs"

# voxel (m) used before nearest-neighbour queries, and the largest accepted aligned/misaligned median ratio.
REAL = {
    "3dmatch_redkitchen": (0.05, 0.4),
    "kitti_seq00": (0.3, 0.6),
    "stanford_bunny": (0.002, 0.2),
    "pcl_bunny_bun4_bun0": (None, 0.2),
}


def median_nn(source: np.ndarray, target: np.ndarray, T: np.ndarray) -> float:
    """Median distance (m) from each transformed source point to its nearest target point."""
    moved = source @ T[:3, :3].T + T[:3, 3]
    return float(np.median(cKDTree(target).query(moved)[0]))


def make_pair(folder: Path, ext: str = ".npy", gt: str | None = "T_gt.npy", meta: dict | None = None) -> np.ndarray:
    rng = np.random.default_rng(len(str(folder)))
    source = rng.normal(size=(120, 3)).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = [0.5, -0.2, 0.1]
    folder.mkdir(parents=True)
    write_points(folder / f"source{ext}", source)
    write_points(folder / f"target{ext}", source + T[:3, 3].astype(np.float32))
    if gt == "T_gt.npy":
        np.save(folder / gt, T)
    elif gt == "T_gt.txt":
        np.savetxt(folder / gt, T[:3])
    if meta is not None:
        (folder / "meta.json").write_text(json.dumps(meta))
    return T


class TestFindPairFolders:
    def test_one_and_two_levels(self, tmp_path):
        make_pair(tmp_path / "a" / "p1")
        make_pair(tmp_path / "a" / "p2")
        make_pair(tmp_path / "q")
        assert [f.relative_to(tmp_path).as_posix() for f in find_pair_folders(tmp_path)] == ["a/p1", "a/p2", "q"]
        assert find_pair_folders(tmp_path / "q") == [tmp_path / "q"]

    def test_nothing_found(self, tmp_path):
        (tmp_path / "x" / "y" / "z").mkdir(parents=True)
        make_pair(tmp_path / "x" / "y" / "z" / "too_deep")
        with pytest.raises(FileNotFoundError, match="no pair folder"):
            find_pair_folders(tmp_path)
        with pytest.raises(FileNotFoundError):
            find_pair_folders(tmp_path / "missing")


class TestFolderPairs:
    @pytest.mark.parametrize("ext", [".npy", ".ply", ".pcd"])
    def test_formats_and_ground_truth(self, tmp_path, ext):
        T = make_pair(tmp_path / "set" / "p", ext=ext, gt="T_gt.txt")
        p = FolderPairs(tmp_path / "set")[0]
        assert p.source.dtype == torch.float32 and p.T_target_source.dtype == torch.float64
        np.testing.assert_allclose(p.T_target_source.numpy(), T, atol=1e-12)
        assert median_nn(p.source.double().numpy(), p.target.double().numpy(), T) < 1e-6
        assert p.meta["name"] == "set/p" and p.meta["dataset"] == "set" and p.meta["scene"] == "set"
        assert p.meta["source_file"].endswith(f"source{ext}") and p.meta["gt_file"].endswith("T_gt.txt")

    def test_ground_truth_is_optional(self, tmp_path):
        make_pair(tmp_path / "p", gt=None)
        p = FolderPairs(tmp_path / "p")[0]
        assert p.T_target_source is None and p.meta["gt_file"] is None

    def test_meta_json_merged_local_paths_win(self, tmp_path):
        make_pair(tmp_path / "d" / "p", meta={"source_file": "repo@abc:x.ply", "overlap": 0.4, "scene": "kitchen"})
        meta = FolderPairs(tmp_path / "d")[0].meta
        assert meta["overlap"] == 0.4 and meta["scene"] == "kitchen"
        assert meta["source_file"].endswith("source.npy") and meta["meta_json"]["source_file"] == "repo@abc:x.ply"

    def test_bad_meta_json(self, tmp_path):
        make_pair(tmp_path / "p")
        (tmp_path / "p" / "meta.json").write_text("{not json")
        with pytest.raises(PointCloudFormatError, match=r"meta\.json"):
            FolderPairs(tmp_path / "p")[0]

    def test_meta_json_that_is_not_utf8_names_the_file(self, tmp_path):
        make_pair(tmp_path / "d" / "p")
        (tmp_path / "d" / "p" / "meta.json").write_bytes(b'{"scene": "caf\xe9"}')
        with pytest.raises(PointCloudFormatError, match=r"meta\.json: not UTF-8 text \(byte 14"):
            FolderPairs(tmp_path)[0]

    @pytest.mark.parametrize("diag, problem", [([2.0, 2.0, 2.0, 1.0], "not orthonormal"),
                                               ([1.0, 1.0, -1.0, 1.0], "reflection")])
    def test_non_rigid_ground_truth_names_the_file(self, tmp_path, diag, problem):
        make_pair(tmp_path / "d" / "p")
        np.save(tmp_path / "d" / "p" / "T_gt.npy", np.diag(diag))
        with pytest.raises(PointCloudFormatError, match=rf"T_gt\.npy.*{problem}"):
            FolderPairs(tmp_path)[0]

    def test_bad_ground_truth_names_file(self, tmp_path):
        make_pair(tmp_path / "p", gt=None)
        np.savetxt(tmp_path / "p" / "T_gt.txt", np.eye(3))
        with pytest.raises(PointCloudFormatError, match=r"T_gt\.txt.*4x4"):
            FolderPairs(tmp_path / "p")[0]

    def test_voxel_and_max_points(self, tmp_path):
        make_pair(tmp_path / "p")
        raw = FolderPairs(tmp_path / "p")[0]
        coarse = FolderPairs(tmp_path / "p", voxel_size=1.0)[0]
        capped = FolderPairs(tmp_path / "p", max_points=30)[0]
        assert raw.source.shape == (120, 3) and coarse.source.shape[0] < 120 and coarse.meta["voxel_size"] == 1.0
        assert capped.source.shape == (30, 3) and capped.target.shape == (30, 3)
        assert torch.equal(capped.source, FolderPairs(tmp_path / "p", max_points=30)[0].source)
        with pytest.raises(ValueError, match="max_points"):
            FolderPairs(tmp_path / "p", max_points=0)
        with pytest.raises(ValueError, match="voxel_size"):
            FolderPairs(tmp_path / "p", voxel_size=-1.0)

    def test_nan_points_policy(self, tmp_path):
        make_pair(tmp_path / "p")
        src = np.load(tmp_path / "p" / "source.npy")
        src[0] = np.nan
        np.save(tmp_path / "p" / "source.npy", src)
        with pytest.raises(PointCloudFormatError, match=r"source\.npy.*NaN"):
            FolderPairs(tmp_path / "p")[0]
        assert FolderPairs(tmp_path / "p", drop_nonfinite=True)[0].source.shape == (119, 3)

    @pytest.mark.shared_data
    def test_shared_pairs_discovered_two_levels_down(self):
        if not PAIRS.is_dir():
            pytest.skip("shared pairs not available")
        ds = FolderPairs(PAIRS)
        names = [f"{f.parent.name}/{f.name}" for f in ds.folders]
        assert "3dmatch_redkitchen/bin4_to_bin0" in names and "kitti_seq00/frame000005_to_frame000001" in names
        assert len(ds) >= 11

    @pytest.mark.shared_data
    @pytest.mark.parametrize("dataset", sorted(REAL))
    def test_shared_pairs_direction_by_nearest_neighbours(self, dataset):
        if not (PAIRS / dataset).is_dir():
            pytest.skip(f"shared pairs/{dataset} not available")
        voxel, ratio = REAL[dataset]
        for p in FolderPairs(PAIRS / dataset, voxel_size=voxel):
            s, t, T = p.source.double().numpy(), p.target.double().numpy(), p.T_target_source.numpy()
            aligned = median_nn(s, t, T)
            assert aligned < ratio * median_nn(s, t, np.eye(4)), p.meta["name"]
            assert aligned < ratio * median_nn(s, t, np.linalg.inv(T)), p.meta["name"]
            assert p.meta["dataset"] == dataset and "gt_derivation" in p.meta


def test_pair_name_is_known_without_reading(tmp_path):
    make_pair(tmp_path / "d" / "p")
    pairs = FolderPairs(tmp_path)
    (tmp_path / "d" / "p" / "source.npy").write_bytes(b"garbage")  # unreadable, yet named
    assert pairs.pair_name(0) == "d/p"
    with pytest.raises(PointCloudFormatError, match="source.npy"):
        pairs[0]
