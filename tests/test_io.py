"""Specification of pcr_tta.io: point-cloud and transform files are read exactly or rejected with the file's name."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from pcr_tta.io import (
    POINT_EXTENSIONS,
    PointCloudFormatError,
    read_points,
    read_transform,
    validate_transform,
    write_points,
)

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _cloud(n: int = 50, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)


def _binary_ply(path: Path, pts: np.ndarray, order: str = "<", count: int | None = None) -> None:
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex {len(pts) if count is None else count}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    path.write_bytes(header.encode() + pts.astype(order + "f4").tobytes())


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [1.0, -2.0, 0.5]
    return T


class TestReadPoints:
    @pytest.mark.parametrize("ext", [".npy", ".ply", ".pcd"])
    def test_round_trip_through_write_points(self, tmp_path, ext):
        pts = _cloud()
        write_points(tmp_path / f"c{ext}", pts)
        out = read_points(tmp_path / f"c{ext}")
        assert out.dtype == torch.float32 and out.shape == (50, 3)
        np.testing.assert_array_equal(out.numpy(), pts)

    def test_float64_and_extra_columns_become_float32_xyz(self, tmp_path):
        arr = np.random.default_rng(1).normal(size=(10, 6))
        np.save(tmp_path / "c.npy", arr)
        out = read_points(tmp_path / "c.npy")
        assert out.dtype == torch.float32
        np.testing.assert_allclose(out.numpy(), arr[:, :3], rtol=1e-6)

    def test_binary_big_endian_ply(self, tmp_path):
        pts = _cloud()
        _binary_ply(tmp_path / "be.ply", pts, order=">")
        np.testing.assert_array_equal(read_points(tmp_path / "be.ply").numpy(), pts)

    def test_binary_ply_with_extra_properties_and_faces(self, tmp_path):
        pts = _cloud(4)
        header = (
            "ply\nformat binary_little_endian 1.0\ncomment extra props\nelement vertex 4\n"
            "property double z\nproperty float x\nproperty uchar red\nproperty float y\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        )
        rows = b"".join(struct.pack("<dfBf", p[2], p[0], 7, p[1]) for p in pts)
        face = struct.pack("<B3i", 3, 0, 1, 2)
        (tmp_path / "mixed.ply").write_bytes(header.encode() + rows + face)
        np.testing.assert_allclose(read_points(tmp_path / "mixed.ply").numpy(), pts, rtol=1e-6)

    def test_ascii_ply_with_column_order_and_comments(self, tmp_path):
        pts = _cloud(5)
        body = "\n".join(f"{p[1]:.7g} 0.5 {p[0]:.7g} {p[2]:.7g}" for p in pts)
        text = (
            "ply\nformat ascii 1.0\ncomment hello\nelement vertex 5\nproperty float y\nproperty float nx\n"
            f"property float x\nproperty float z\nend_header\n{body}\n"
        )
        (tmp_path / "a.ply").write_text(text)
        np.testing.assert_allclose(read_points(tmp_path / "a.ply").numpy(), pts, rtol=1e-6)

    @pytest.mark.parametrize("key", ["points", "pcd"])
    def test_npz_named_key(self, tmp_path, key):
        pts = _cloud()
        np.savez(tmp_path / "c.npz", **{key: pts, "color": np.zeros((50, 3))})
        np.testing.assert_array_equal(read_points(tmp_path / "c.npz").numpy(), pts)

    def test_npz_single_array(self, tmp_path):
        pts = _cloud()
        np.savez(tmp_path / "c.npz", xyz=pts)
        np.testing.assert_array_equal(read_points(tmp_path / "c.npz").numpy(), pts)

    def test_npz_ambiguous_keys_raise(self, tmp_path):
        np.savez(tmp_path / "c.npz", a=_cloud(), b=_cloud())
        with pytest.raises(PointCloudFormatError, match=r"c\.npz.*keys"):
            read_points(tmp_path / "c.npz")

    def test_kitti_bin_drops_reflectance(self, tmp_path):
        scan = np.random.default_rng(2).normal(size=(30, 4)).astype(np.float32)
        scan.tofile(tmp_path / "000000.bin")
        np.testing.assert_array_equal(read_points(tmp_path / "000000.bin").numpy(), scan[:, :3])

    def test_kitti_bin_of_wrong_size_names_file(self, tmp_path):
        (tmp_path / "bad.bin").write_bytes(b"\0" * 70)
        with pytest.raises(PointCloudFormatError, match=r"bad\.bin.*multiple of 16"):
            read_points(tmp_path / "bad.bin")

    def test_kitti_bin_of_float64_rows_says_what_it_looks_like(self, tmp_path):
        scan = np.random.default_rng(3).uniform(-40, 40, size=(200, 4))
        scan.astype(np.float64).tofile(tmp_path / "f64.bin")  # 200 x 32 bytes: a multiple of 16, so it reads
        with pytest.raises(PointCloudFormatError, match=r"f64\.bin: \d+ of 400 rows have coordinates beyond.*float64 rows"):
            read_points(tmp_path / "f64.bin")

    def test_pickled_npy_is_refused_without_numpys_unsafe_advice(self, tmp_path):
        np.save(tmp_path / "obj.npy", np.array([{"points": 1}], dtype=object), allow_pickle=True)
        with pytest.raises(PointCloudFormatError, match=r"obj\.npy: is not a plain numeric \.npy array") as err:
            read_points(tmp_path / "obj.npy")
        assert "allow_pickle" not in str(err.value)

    def test_pth_needs_trusted(self, tmp_path):
        pts = _cloud()
        torch.save(pts, tmp_path / "frag.pth")
        with pytest.raises(PointCloudFormatError, match=r"frag\.pth.*trusted=True"):
            read_points(tmp_path / "frag.pth")
        np.testing.assert_array_equal(read_points(tmp_path / "frag.pth", trusted=True).numpy(), pts)

    def test_truncated_binary_ply_names_file(self, tmp_path):
        pts = _cloud(100)
        _binary_ply(tmp_path / "full.ply", pts)
        raw = (tmp_path / "full.ply").read_bytes()
        (tmp_path / "cut.ply").write_bytes(raw[: len(raw) - 500])
        with pytest.raises(PointCloudFormatError, match=r"cut\.ply.*truncated.*100 vertices"):
            read_points(tmp_path / "cut.ply")

    def test_truncated_ascii_ply_names_file(self, tmp_path):
        text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        (tmp_path / "cut.ply").write_text(text + "end_header\n0 0 0\n1 1 1\n")
        with pytest.raises(PointCloudFormatError, match=r"cut\.ply.*truncated"):
            read_points(tmp_path / "cut.ply")

    def test_ply_without_header_end_raises(self, tmp_path):
        (tmp_path / "h.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n")
        with pytest.raises(PointCloudFormatError, match=r"h\.ply.*end_header"):
            read_points(tmp_path / "h.ply")

    def test_nan_rows_raise_by_default_and_can_be_dropped(self, tmp_path):
        pts = _cloud(10)
        pts[[2, 7], 1] = np.nan
        _binary_ply(tmp_path / "nan.ply", pts)
        with pytest.raises(PointCloudFormatError, match=r"nan\.ply.*2 of 10.*drop_nonfinite"):
            read_points(tmp_path / "nan.ply")
        out = read_points(tmp_path / "nan.ply", drop_nonfinite=True)
        np.testing.assert_array_equal(out.numpy(), np.delete(pts, [2, 7], axis=0))

    def test_nan_rows_in_pcd_are_seen(self, tmp_path):
        pts = _cloud(10)
        pts[3] = np.inf
        write_points(tmp_path / "nan.pcd", pts)
        with pytest.raises(PointCloudFormatError, match=r"nan\.pcd.*1 of 10"):
            read_points(tmp_path / "nan.pcd")
        assert read_points(tmp_path / "nan.pcd", drop_nonfinite=True).shape == (9, 3)

    def test_all_nan_dropped_is_empty(self, tmp_path):
        np.save(tmp_path / "c.npy", np.full((4, 3), np.nan, dtype=np.float32))
        with pytest.raises(PointCloudFormatError, match=r"c\.npy.*no points"):
            read_points(tmp_path / "c.npy", drop_nonfinite=True)

    @pytest.mark.parametrize("name", ["empty.ply", "empty.npy", "empty.bin"])
    def test_empty_cloud_names_file(self, tmp_path, name):
        path = tmp_path / name
        if name.endswith(".ply"):
            _binary_ply(path, np.zeros((0, 3), np.float32))
        elif name.endswith(".npy"):
            np.save(path, np.zeros((0, 3), np.float32))
        else:
            path.write_bytes(b"")
        with pytest.raises(PointCloudFormatError, match=rf"{name.replace('.', '[.]')}.*no points"):
            read_points(path)

    def test_three_by_n_array_hints_transpose(self, tmp_path):
        np.save(tmp_path / "t.npy", _cloud().T)
        with pytest.raises(PointCloudFormatError, match=r"t\.npy.*3xN"):
            read_points(tmp_path / "t.npy")

    def test_unknown_extension_names_file(self, tmp_path):
        (tmp_path / "cloud.xyz").write_text("0 0 0\n")
        with pytest.raises(PointCloudFormatError, match=r"cloud\.xyz.*unknown point-cloud extension"):
            read_points(tmp_path / "cloud.xyz")

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nothere.ply"):
            read_points(tmp_path / "nothere.ply")

    def test_error_is_a_value_error(self):
        assert issubclass(PointCloudFormatError, ValueError)
        assert ".ply" in POINT_EXTENSIONS and ".bin" in POINT_EXTENSIONS

    @pytest.mark.shared_data
    def test_real_3dmatch_ply_matches_uniform_copy(self):
        ply = SHARED / "formats" / "3dmatch" / "7-scenes-redkitchen" / "cloud_bin_0.ply"
        npy = SHARED / "pairs" / "3dmatch_redkitchen" / "bin1_to_bin0" / "target.npy"
        if not (ply.is_file() and npy.is_file()):
            pytest.skip("shared 3DMatch sample not available")
        np.testing.assert_array_equal(read_points(ply).numpy(), np.load(npy))

    @pytest.mark.shared_data
    def test_real_ascii_bunny_ply_matches_open3d(self):
        ply = SHARED / "formats" / "stanford_bunny" / "bun000.ply"
        if not ply.is_file():
            pytest.skip("shared bunny sample not available")
        import open3d as o3d

        ref = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
        np.testing.assert_allclose(read_points(ply).numpy(), ref, atol=1e-7)


class TestWritePoints:
    def test_accepts_tensor_and_writes_float32(self, tmp_path):
        pts = torch.randn(20, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        write_points(tmp_path / "c.npy", pts)
        arr = np.load(tmp_path / "c.npy")
        assert arr.dtype == np.float32
        np.testing.assert_allclose(arr, pts.numpy(), rtol=1e-6)

    def test_ply_header_is_binary_little_endian(self, tmp_path):
        write_points(tmp_path / "c.ply", _cloud(3))
        raw = (tmp_path / "c.ply").read_bytes()
        assert raw.startswith(b"ply\nformat binary_little_endian 1.0\n") and b"element vertex 3\n" in raw

    def test_unsupported_extension(self, tmp_path):
        with pytest.raises(PointCloudFormatError, match=r"c\.bin.*cannot write"):
            write_points(tmp_path / "c.bin", _cloud())

    def test_wrong_shape(self, tmp_path):
        with pytest.raises(PointCloudFormatError, match=r"c\.npy.*\(N, 3\)"):
            write_points(tmp_path / "c.npy", np.zeros((5, 2)))

    def test_empty(self, tmp_path):
        with pytest.raises(PointCloudFormatError, match="empty"):
            write_points(tmp_path / "c.ply", np.zeros((0, 3)))


class TestReadTransform:
    def test_text_4x4_and_3x4_and_npy_agree(self, tmp_path):
        T = _rotation_z(0.3)
        np.savetxt(tmp_path / "T4.txt", T, header="T_target_source")
        np.savetxt(tmp_path / "T3.txt", T[:3])
        np.save(tmp_path / "T.npy", T)
        for name in ("T4.txt", "T3.txt", "T.npy"):
            out = read_transform(tmp_path / name)
            assert out.dtype == np.float64 and out.shape == (4, 4)
            np.testing.assert_allclose(out, T, atol=1e-12)

    def test_3x3_file_names_file(self, tmp_path):
        np.savetxt(tmp_path / "R.txt", np.eye(3))
        with pytest.raises(PointCloudFormatError, match=r"R\.txt.*4x4.*\(3, 3\)"):
            read_transform(tmp_path / "R.txt")

    def test_ragged_rows(self, tmp_path):
        (tmp_path / "T.txt").write_text("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n")
        with pytest.raises(PointCloudFormatError, match=r"T\.txt.*same length"):
            read_transform(tmp_path / "T.txt")

    def test_nan(self, tmp_path):
        T = np.eye(4)
        T[0, 3] = np.nan
        np.save(tmp_path / "T.npy", T)
        with pytest.raises(PointCloudFormatError, match=r"T\.npy.*NaN"):
            read_transform(tmp_path / "T.npy")

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="gone.txt"):
            read_transform(tmp_path / "gone.txt")

    @pytest.mark.shared_data
    def test_real_ground_truth(self):
        f = SHARED / "pairs" / "kitti_seq00" / "frame000001_to_frame000000" / "T_gt.npy"
        if not f.is_file():
            pytest.skip("shared KITTI pair not available")
        T = read_transform(f)
        assert 0.5 < T[0, 3] < 0.9  # the car drives ~0.67 m forward (velodyne x) between frames 0 and 1


class TestValidateTransform:
    def test_returns_float64_copy_of_valid_transform(self):
        T = _rotation_z(1.0).astype(np.float32)
        out = validate_transform(T)
        assert out.dtype == np.float64

    def test_bad_last_row(self):
        T = np.eye(4)
        T[3, 0] = 0.1
        with pytest.raises(PointCloudFormatError, match="my.txt.*last row"):
            validate_transform(T, "my.txt")

    def test_not_orthonormal(self):
        T = np.eye(4)
        T[0, 0] = 1.01
        with pytest.raises(PointCloudFormatError, match="orthonormal"):
            validate_transform(T, "my.txt")
        validate_transform(T, "my.txt", rotation_tol=0.05)

    def test_reflection(self):
        with pytest.raises(PointCloudFormatError, match="reflection"):
            validate_transform(np.diag([1.0, 1.0, -1.0, 1.0]))


def _pcd_header(n: int, data: str = "binary", fields: str = "x y z", sizes: str = "4 4 4", types: str = "F F F") -> str:
    k = len(fields.split())
    return (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {' '.join(['1'] * k)}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")


class TestHostileFiles:
    """Files that Open3D or a naive reader turn into silent garbage must fail with the file and the problem."""

    def test_ply_negative_vertex_count(self, tmp_path):
        _binary_ply(tmp_path / "neg.ply", _cloud(10), count=-1)
        with pytest.raises(PointCloudFormatError, match=r"neg\.ply.*negative count"):
            read_points(tmp_path / "neg.ply")

    def test_ascii_ply_cut_mid_number(self, tmp_path):
        text = ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
                "end_header\n0 0 0\n1 1 0.25\n")
        (tmp_path / "ok.ply").write_text(text)
        assert read_points(tmp_path / "ok.ply")[1, 2] == 0.25
        (tmp_path / "cut.ply").write_text(text[:-2])  # "0.25\n" -> "0.2": still three numbers
        with pytest.raises(PointCloudFormatError, match=r"cut\.ply.*truncated ASCII PLY.*last vertex line"):
            read_points(tmp_path / "cut.ply")

    @pytest.mark.parametrize("data", ["binary", "ascii"])
    def test_header_only_pcd_does_not_return_stale_points(self, tmp_path, data):
        write_points(tmp_path / "full.pcd", _cloud(30))
        read_points(tmp_path / "full.pcd")  # leaves Open3D's buffers holding 30 points
        (tmp_path / "header.pcd").write_text(_pcd_header(30, data))
        with pytest.raises(PointCloudFormatError, match=r"header\.pcd.*truncated .*30 points"):
            read_points(tmp_path / "header.pcd")

    def test_truncated_binary_pcd(self, tmp_path):
        pts = _cloud(30)
        (tmp_path / "cut.pcd").write_bytes(_pcd_header(30).encode() + pts.astype("<f4").tobytes()[:-7])
        with pytest.raises(PointCloudFormatError, match=r"cut\.pcd.*truncated binary PCD.*29 complete"):
            read_points(tmp_path / "cut.pcd")

    def test_pcd_without_data_line(self, tmp_path):
        (tmp_path / "nodata.pcd").write_text(_pcd_header(3).replace("DATA binary\n", ""))
        with pytest.raises(PointCloudFormatError, match=r"nodata\.pcd.*no DATA line"):
            read_points(tmp_path / "nodata.pcd")

    def test_truncated_ascii_pcd(self, tmp_path):
        (tmp_path / "cut.pcd").write_text(_pcd_header(3, "ascii") + "0 0 0\n1 1 1\n2 2 2.5")
        with pytest.raises(PointCloudFormatError, match=r"cut\.pcd.*middle of its last point"):
            read_points(tmp_path / "cut.pcd")
        (tmp_path / "short.pcd").write_text(_pcd_header(3, "ascii") + "0 0 0\n1 1 1\n")
        with pytest.raises(PointCloudFormatError, match=r"short\.pcd.*3 points but only 2 lines"):
            read_points(tmp_path / "short.pcd")

    def test_pcl_style_ascii_pcd_with_colour_and_padding(self, tmp_path):
        header = _pcd_header(2, "ascii", fields="x y z rgb _", sizes="4 4 4 4 1", types="F F F U U")
        (tmp_path / "rgb.pcd").write_text(header + "0.5 1 2 4808000 0\n3 4 5.25 4808000 0\n")
        np.testing.assert_array_equal(read_points(tmp_path / "rgb.pcd").numpy(), [[0.5, 1, 2], [3, 4, 5.25]])

    def test_binary_pcd_with_extra_field_matches_open3d(self, tmp_path):
        import open3d as o3d

        pts = _cloud(20).astype(np.float64)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        cloud.colors = o3d.utility.Vector3dVector(np.abs(pts) / np.abs(pts).max())
        for compressed in (False, True):
            path = tmp_path / f"c{int(compressed)}.pcd"
            assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=compressed)
            np.testing.assert_allclose(read_points(path).numpy(), pts, rtol=1e-6)

    def test_compressed_pcd_with_wrong_sizes(self, tmp_path):
        import open3d as o3d

        path = tmp_path / "c.pcd"
        assert o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            _cloud(20).astype(np.float64))), compressed=True)
        raw = path.read_bytes()
        (tmp_path / "cut.pcd").write_bytes(raw[:-10])
        with pytest.raises(PointCloudFormatError, match=r"cut\.pcd.*truncated binary_compressed"):
            read_points(tmp_path / "cut.pcd")

    def test_pcd_negative_points(self, tmp_path):
        (tmp_path / "neg.pcd").write_text(_pcd_header(3).replace("POINTS 3", "POINTS -3"))
        with pytest.raises(PointCloudFormatError, match=r"neg\.pcd.*POINTS is negative"):
            read_points(tmp_path / "neg.pcd")

    def test_a_failed_write_keeps_the_previous_file(self, tmp_path, monkeypatch):
        import pcr_tta.io as io_mod

        path = tmp_path / "c.npy"
        write_points(path, _cloud(5))
        before = path.read_bytes()

        def half_then_fail(fh, arr):
            fh.write(b"\x93NUMPY half")
            raise OSError("disk full")

        monkeypatch.setattr(io_mod.np, "save", half_then_fail)
        with pytest.raises(OSError, match="disk full"):
            write_points(path, _cloud(7, seed=1))
        assert path.read_bytes() == before
        assert [p.name for p in tmp_path.iterdir()] == ["c.npy"]


class TestPlyWithLists:
    """List properties (faces before the vertices, per-vertex lists) are walked here, with every byte counted."""

    @staticmethod
    def _ply(pts: np.ndarray, *, faces_first: bool, vertex_list: bool) -> bytes:
        header = "ply\nformat binary_little_endian 1.0\n"
        face = "element face 2\nproperty list uchar int vertex_indices\n"
        vertex = (f"element vertex {len(pts)}\nproperty float x\n"
                  + ("property list uchar float extra\n" if vertex_list else "")
                  + "property float y\nproperty float z\n")
        header += (face + vertex if faces_first else vertex + face) + "end_header\n"
        faces = struct.pack("<B3i", 3, 0, 1, 2) + struct.pack("<B4i", 4, 0, 1, 2, 0)
        body = b""
        for k, (x, y, z) in enumerate(pts):
            body += struct.pack("<f", x)
            if vertex_list:
                body += struct.pack("<B", k % 3) + struct.pack(f"<{k % 3}f", *([9.0] * (k % 3)))
            body += struct.pack("<2f", y, z)
        return header.encode() + (faces + body if faces_first else body + faces)

    @pytest.mark.parametrize("faces_first, vertex_list", [(True, False), (False, True), (True, True)])
    def test_reads_exact_points(self, tmp_path, faces_first, vertex_list):
        pts = _cloud(7)
        (tmp_path / "m.ply").write_bytes(self._ply(pts, faces_first=faces_first, vertex_list=vertex_list))
        np.testing.assert_array_equal(read_points(tmp_path / "m.ply").numpy(), pts)

    def test_truncated_file_is_not_padded_with_zeros(self, tmp_path):
        raw = self._ply(_cloud(7), faces_first=True, vertex_list=True)
        (tmp_path / "cut.ply").write_bytes(raw[:-5])
        with pytest.raises(PointCloudFormatError, match=r"cut\.ply.*truncated binary PLY.*vertex 6"):
            read_points(tmp_path / "cut.ply")

    def test_ascii_vertex_with_list(self, tmp_path):
        text = ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty list uchar float w\n"
                "property float y\nproperty float z\nend_header\n1 2 7 7 2 3\n4 0 5 6\n")
        (tmp_path / "a.ply").write_text(text)
        np.testing.assert_array_equal(read_points(tmp_path / "a.ply").numpy(), [[1, 2, 3], [4, 5, 6]])
        (tmp_path / "b.ply").write_text(text.replace("4 0 5 6", "4 1 5 6"))
        with pytest.raises(PointCloudFormatError, match=r"b\.ply: corrupt ASCII PLY vertex 1"):
            read_points(tmp_path / "b.ply")
