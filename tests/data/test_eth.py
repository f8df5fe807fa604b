"""Specification of the ETH reader on a tiny synthetic layout (no ETH sample exists beside the project)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pcr_tta.data.eth import ETH_SCENES, ETHPairs
from pcr_tta.io import PointCloudFormatError, write_points


def median_nn(source: np.ndarray, target: np.ndarray, T: np.ndarray) -> float:
    """Median distance (m) from each transformed source point to its nearest target point."""
    moved = source @ T[:3, :3].T + T[:3, 3]
    return float(np.median(cKDTree(target).query(moved)[0]))


def _pose(angle: float, t) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def make_eth(root: Path, scene: str = "gazebo_summer", stem: str = "Hokuyo_{k}") -> None:
    """Scans 0-2 of one scene (``stem`` naming) and a 3DMatch-format gt.log: record 'i j' maps j into i."""
    world = np.random.default_rng(3).uniform(-5.0, 5.0, size=(400, 3))
    poses = [np.eye(4), _pose(0.5, (1.0, 0.0, 0.0)), _pose(-0.3, (0.0, 2.0, 0.1))]
    folder = root / scene
    folder.mkdir(parents=True)
    for k, P in enumerate(poses):
        write_points(folder / f"{stem.format(k=k)}.ply", ((world - P[:3, 3]) @ P[:3, :3]).astype(np.float32))
    lines = []
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        M = np.linalg.inv(poses[i]) @ poses[j]
        lines.append(f"{i} {j} 3")
        lines.extend(" ".join(f"{v:.12e}" for v in row) for row in M)
    (folder / "gt.log").write_text("\n".join(lines) + "\n")


class TestETHPairs:
    def test_scene_constant(self):
        assert ETH_SCENES == ("gazebo_summer", "gazebo_winter", "wood_summer", "wood_autumn")

    @pytest.mark.parametrize("stem", ["Hokuyo_{k}", "PointCloud{k}"])
    def test_source_is_j_and_gt_aligns(self, tmp_path, stem):
        make_eth(tmp_path, stem=stem)
        ds = ETHPairs(tmp_path, voxel_size=None)
        assert len(ds) == 3 and ds.scenes == ["gazebo_summer"]
        p = ds[1]
        assert p.meta["name"] == "gazebo_summer/2_to_0" and p.meta["dataset"] == "ETH"
        assert p.meta["source_file"].endswith(stem.format(k=2) + ".ply")
        assert p.meta["target_file"].endswith(stem.format(k=0) + ".ply")
        for p in ds:
            s, t, T = p.source.double().numpy(), p.target.double().numpy(), p.T_target_source.numpy()
            assert median_nn(s, t, T) < 1e-5
            assert median_nn(s, t, np.linalg.inv(T)) > 0.1

    def test_invert_gt(self, tmp_path):
        make_eth(tmp_path)
        plain, inverted = ETHPairs(tmp_path, voxel_size=None)[0], ETHPairs(tmp_path, voxel_size=None, invert_gt=True)[0]
        np.testing.assert_allclose(
            inverted.T_target_source.numpy() @ plain.T_target_source.numpy(), np.eye(4), atol=1e-10
        )

    def test_default_voxel_is_indoor_5cm(self, tmp_path):
        make_eth(tmp_path)
        p = ETHPairs(tmp_path)[0]
        assert p.meta["voxel_size"] == 0.05 and p.source.dtype == torch.float32

    def test_discovery_ignores_folders_without_gt(self, tmp_path):
        make_eth(tmp_path, "gazebo_summer")
        make_eth(tmp_path, "wood_autumn")
        (tmp_path / "wood_autumn" / "gt.log").unlink()
        assert ETHPairs(tmp_path, voxel_size=None).scenes == ["gazebo_summer"]
        with pytest.raises(FileNotFoundError, match=r"wood_autumn"):
            ETHPairs(tmp_path, scenes=["wood_autumn"])

    def test_corrupt_scan_names_file(self, tmp_path):
        make_eth(tmp_path)
        f = tmp_path / "gazebo_summer" / "Hokuyo_1.ply"
        f.write_bytes(f.read_bytes()[:-100])
        with pytest.raises(PointCloudFormatError, match=r"Hokuyo_1\.ply.*truncated"):
            ETHPairs(tmp_path)[0]


def test_pair_names_match_meta_without_reading_scans(tmp_path):
    make_eth(tmp_path)
    ds = ETHPairs(tmp_path)
    names = [ds.pair_name(i) for i in range(len(ds))]
    assert names == [ds[i].meta["name"] for i in range(len(ds))]
