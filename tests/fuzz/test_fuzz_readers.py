"""Fuzz the file readers: ``pcr_tta.io.read_points`` (PLY / PCD / NPY / NPZ / KITTI .bin), ``read_gt_log``,
``read_kitti_poses``, ``FolderPairs`` (``meta.json``, ``T_gt.txt``) and ``load_pair_npz``.

Files are written here byte by byte (not with the library's writers) from a known cloud and then corrupted:
truncated, bytes flipped, header counts edited, lines dropped, garbage appended. A reader either returns exactly
what the file holds (never fewer points from a truncated file, never points from a previously read file, never
NaN) or raises a clear error naming the file; see ``_oracle.py``.
"""

from __future__ import annotations

import io
import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fuzz._oracle import (
    FUZZ,
    Outcome,
    check,
    classify,
    cloud_specs,
    first_problem,
    good_cloud,
    make_cloud,
    make_transform_value,
    transform_problem,
    transform_specs,
)
from pcr_tta.io import read_points

FORMATS = ("ply_ascii", "ply_le", "ply_be", "ply_face_first", "pcd_ascii", "pcd_binary", "npy", "npz", "bin")
EXT = {"ply_ascii": ".ply", "ply_le": ".ply", "ply_be": ".ply", "ply_face_first": ".ply", "pcd_ascii": ".pcd",
       "pcd_binary": ".pcd", "npy": ".npy", "npz": ".npz", "bin": ".bin"}
SENTINEL = 777.0  # every coordinate of the decoy cloud read just before the file under test
REFUSE = "refuse"  # expected outcome of a file that no reader may accept


# ------------------------------------------------------------------------------------------------ writers
def _ply(fmt: str, pts: np.ndarray, count: Any) -> tuple[bytes, bytes]:
    kind = {"ply_ascii": "ascii", "ply_face_first": "ascii", "ply_le": "binary_little_endian",
            "ply_be": "binary_big_endian"}[fmt]
    face = "element face 0\nproperty list uchar int vertex_indices\n" if fmt == "ply_face_first" else ""
    header = (f"ply\nformat {kind} 1.0\ncomment fuzz\n{face}element vertex {count}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    if kind == "ascii":
        body = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts).encode()
    else:
        body = pts.astype("<f4" if kind.endswith("little_endian") else ">f4").tobytes()
    return header, body


def _pcd(fmt: str, pts: np.ndarray, count: Any, data_line: bool = True) -> tuple[bytes, bytes]:
    kind = "ascii" if fmt == "pcd_ascii" else "binary"
    header = ("# .PCD v0.7 - fuzz\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {count}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {count}\n"
              + (f"DATA {kind}\n" if data_line else "")).encode()
    if kind == "ascii":
        body = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts).encode()
    else:
        body = pts.astype("<f4").tobytes()
    return header, body


def encode(fmt: str, pts: np.ndarray, count: Any = None, data_line: bool = True) -> tuple[bytes, bytes]:
    """``(header, body)`` bytes of ``pts`` ``(N, 3)`` in ``fmt``; ``count`` overrides the declared point count."""
    count = len(pts) if count is None else count
    if fmt.startswith("ply"):
        return _ply(fmt, pts, count)
    if fmt.startswith("pcd"):
        return _pcd(fmt, pts, count, data_line)
    buf = io.BytesIO()
    if fmt == "npy":
        np.save(buf, pts.astype(np.float32))
    elif fmt == "npz":
        np.savez(buf, points=pts.astype(np.float32))
    else:  # KITTI velodyne: x y z reflectance, float32
        buf.write(np.hstack([pts, np.full((len(pts), 1), 0.5)]).astype("<f4").tobytes())
    return b"", buf.getvalue()


# ------------------------------------------------------------------------------------------------ strategies
CORRUPTIONS = ("none", "none", "truncate", "truncate", "flip", "count", "count", "no_data_line", "header_only",
               "no_end_header", "append", "garbage", "empty", "nan_row", "wrong_ext")

def file_specs_for(formats: tuple[str, ...] = FORMATS) -> st.SearchStrategy[dict[str, Any]]:
    """A file of one of ``formats``, written from a known cloud, then (maybe) corrupted."""
    return st.fixed_dictionaries(_file_fields(formats))


def _file_fields(formats: tuple[str, ...]) -> dict[str, st.SearchStrategy[Any]]:
    return {
        "format": st.sampled_from(formats),
        "n": st.sampled_from([1, 2, 3, 7, 40]),
        "seed": st.integers(0, 3),
        "corruption": st.sampled_from(CORRUPTIONS),
        "frac": st.floats(0.0, 1.0, exclude_max=True),
        "flips": st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(1, 255)), min_size=1,
                          max_size=4),
        "count": st.sampled_from(["-n", "n+1", "n-1", "0", "abc", "1e3", str(10**20), "-1"]),
        "garbage": st.binary(max_size=96),
        "ext": st.sampled_from([".ply", ".pcd", ".npy", ".npz", ".bin", ".PLY", ".xyz", ""]),
    }


file_specs = file_specs_for()


def _declared(spec: dict[str, Any]) -> Any:
    n = spec["n"]
    return {"-n": -n, "n+1": n + 1, "n-1": n - 1, "0": 0, "abc": "abc", "1e3": "1e3", "-1": -1}.get(
        spec["count"], spec["count"])


def build_file(spec: dict[str, Any]) -> tuple[bytes, str, Any]:
    """``(bytes, extension, expected)``. ``expected``: the ``(N, 3)`` array a successful read must return exactly;
    :data:`REFUSE` (no read may succeed); ``("prefix", array)`` (the result must start with these rows); or
    ``None`` when any sane cloud is acceptable (bytes flipped, wrong extension, unreadable garbage)."""
    fmt, n = spec["format"], spec["n"]
    pts = (good_cloud(n, spec["seed"]).numpy().astype(np.float64) - 0.2).round(6)
    ext = EXT[fmt]
    header, body = encode(fmt, pts)
    data = header + body
    expected: Any = pts
    c = spec["corruption"]
    if c == "truncate":
        # A truncated file may be read only if nothing but trailing whitespace (or digits that do not change a
        # value) was lost; a .bin has no header, so a cut on a row boundary is just a smaller scan.
        cut = int(len(data) * spec["frac"])
        data = data[:cut]
        if fmt == "bin":
            expected = pts[: cut // 16]
    elif c == "flip":
        arr = bytearray(data)
        for pos, val in spec["flips"]:
            if arr:
                arr[int(pos * len(arr))] ^= val
        data, expected = bytes(arr), None
    elif c == "count" and header:
        declared = _declared(spec)
        header, _ = encode(fmt, pts, count=declared)
        data = header + body
        expected = pts[:declared] if isinstance(declared, int) and 0 < declared <= n else REFUSE
    elif c == "no_data_line" and fmt.startswith("pcd"):
        header, _ = encode(fmt, pts, data_line=False)
        data = header + body
        expected = REFUSE
    elif c == "header_only" and header:
        data = header
        expected = REFUSE
    elif c == "no_end_header" and fmt.startswith("ply"):
        data = data.replace(b"end_header\n", b"")
        expected = REFUSE
    elif c == "append":
        data = data + spec["garbage"]
        if fmt == "bin":
            expected = ("prefix", pts)  # a .bin has no header to check appended rows against
        elif fmt in ("npy", "npz"):
            expected = None
    elif c == "garbage":
        data, expected = spec["garbage"], None
    elif c == "empty":
        data, expected = b"", REFUSE
    elif c == "nan_row":
        bad = pts.copy()
        bad[0, 1] = math.nan
        header, body = encode(fmt, bad)
        data, expected = header + body, REFUSE
    elif c == "wrong_ext":
        ext, expected = spec["ext"], None
    return data, ext, expected


def _points_problem(result: Any, expected: Any) -> str | None:
    if not isinstance(result, torch.Tensor):
        return f"returned {type(result).__name__}"
    if result.dim() != 2 or result.shape[1] != 3 or result.dtype != torch.float32:
        return f"returned shape {tuple(result.shape)} dtype {result.dtype}, expected (N, 3) float32"
    if result.shape[0] < 1:
        return "returned an empty cloud"
    if not bool(torch.isfinite(result).all()):
        return "returned NaN/inf points"
    if bool((result == SENTINEL).all(dim=1).any()):
        return "returned points of the previously read file (stale memory)"
    if isinstance(expected, str) and expected == REFUSE:
        return f"read {result.shape[0]} points from a file that should have been refused"
    if isinstance(expected, tuple):
        want = expected[1]
        got = result.numpy().astype(np.float64)
        if got.shape[0] < want.shape[0] or not np.allclose(got[: want.shape[0]], want, atol=1e-5):
            return f"read {got.shape[0]} points, which do not start with the {want.shape[0]} written"
        return None
    if expected is not None:
        got = result.numpy().astype(np.float64)
        if got.shape != expected.shape:
            return f"read {got.shape[0]} points, the file holds {expected.shape[0]}"
        if not np.allclose(got, expected, atol=1e-5):
            return f"read different values than written (max error {np.abs(got - expected).max():.3g})"
    return None


def run_read_points(spec: dict[str, Any]) -> Outcome:
    data, ext, expected = build_file(spec)
    with tempfile.TemporaryDirectory() as tmp:
        fmt = spec["format"]
        decoy = Path(tmp) / f"decoy{EXT[fmt]}"
        header, body = encode(fmt, np.full((8, 3), SENTINEL))
        decoy.write_bytes(header + body)
        read_points(decoy)  # fills Open3D's / numpy's buffers with sentinel rows
        path = Path(tmp) / f"cloud{ext}"
        path.write_bytes(data)
        return classify(lambda: read_points(path), check_result=lambda r: _points_problem(r, expected),
                        mention=(path.name,), must_succeed=spec["corruption"] == "none")


#: Formats whose fuzz test currently finds a leak (owner: cli engineer); the lead removes these after the fixes.
_READER_LEAKS: dict[str, str] = {}  # entry points with known leaks (none since 0.2): xfail(strict=False) marks


def _reader_params() -> list[Any]:
    return [pytest.param(f, marks=pytest.mark.xfail(strict=False, reason=f"known leak (owner cli): {_READER_LEAKS[f]}"))
            if f in _READER_LEAKS else f for f in FORMATS]


@pytest.mark.parametrize("fmt", _reader_params())
@settings(FUZZ, max_examples=30)
@given(data=st.data())
def test_read_points_corrupted_files(fmt, data):
    """A corrupted file is read exactly as written or refused naming the file; never padded, stale or NaN."""
    check(run_read_points(data.draw(file_specs_for((fmt,)), label="spec")))


# ------------------------------------------------------------------------------------------------ text records
TEXT_MUTATIONS = ("none", "none", "drop_line", "token", "nan", "scaled", "reflected", "extra_col", "blank_lines",
                  "crlf", "tabs", "non_utf8", "huge_int", "negative_index", "empty", "garbage", "bom", "float_index")

text_specs = st.fixed_dictionaries(
    {
        "which": st.sampled_from(["gt.log", "gt.log", "kitti_poses"]),
        "records": st.integers(1, 3),
        "seed": st.integers(0, 3),
        "mutation": st.sampled_from(TEXT_MUTATIONS),
        "where": st.floats(0.0, 1.0, exclude_max=True),
        "garbage": st.binary(max_size=64),
    }
)
BENIGN = ("none", "blank_lines", "crlf", "tabs", "bom")


def build_text(spec: dict[str, Any]) -> bytes:
    lines: list[str] = []
    for r in range(spec["records"]):
        T = make_transform_value({"kind": "rigid", "seed": spec["seed"] + r}).numpy()
        if spec["mutation"] == "scaled" and r == 0:
            T[:3, :3] *= 1.5
        if spec["mutation"] == "reflected" and r == 0:
            T[:3, 0] *= -1
        if spec["which"] == "gt.log":
            i = {"huge_int": str(10**20), "negative_index": "-1", "float_index": "0.5"}.get(spec["mutation"], str(r))
            lines.append(f"{i} {r + 1} 60")
            lines.extend(" ".join(f"{v:.9f}" for v in row) for row in T)
        else:
            lines.append(" ".join(f"{v:.9e}" for v in T[:3].reshape(-1)))
    m = spec["mutation"]
    k = int(spec["where"] * len(lines))
    if m == "drop_line":
        del lines[k]
    elif m == "token":
        toks = lines[k].split()
        toks[len(toks) // 2] = "abc"
        lines[k] = " ".join(toks)
    elif m == "nan":
        toks = lines[k].split()
        toks[-1] = "nan"
        lines[k] = " ".join(toks)
    elif m == "extra_col":
        lines[k] += " 1.0"
    elif m == "blank_lines":
        lines.insert(k, "")
        lines.append("   ")
    elif m == "tabs":
        lines = [ln.replace(" ", "\t") for ln in lines]
    elif m == "empty":
        return b""
    elif m == "garbage":
        return spec["garbage"]
    text = ("\r\n" if m == "crlf" else "\n").join(lines) + "\n"
    data = text.encode()
    if m == "non_utf8":
        pos = int(spec["where"] * len(data))
        data = data[:pos] + b"\xff\xfe" + data[pos:]
    if m == "bom":
        data = b"\xef\xbb\xbf" + data
    return data


def run_text_records(spec: dict[str, Any]) -> Outcome:
    from pcr_tta.data.kitti import read_kitti_poses
    from pcr_tta.data.threedmatch import read_gt_log

    data = build_text(spec)

    def check_result(result: Any) -> str | None:
        transforms = [e.transform for e in result] if spec["which"] == "gt.log" else list(result)
        if spec["mutation"] in BENIGN and len(transforms) != spec["records"]:
            return f"read {len(transforms)} records of {spec['records']}"
        if spec["mutation"] in ("scaled", "reflected", "drop_line", "token", "nan", "extra_col", "empty",
                                "non_utf8") and len(transforms) == spec["records"]:
            # the damaged record must not come back as if it were intact (non_utf8 may land in a comment-free
            # number and change it)
            if spec["mutation"] != "non_utf8":
                return f"accepted a file with a {spec['mutation']} record"
        return first_problem(*(transform_problem(np.asarray(T), f"record {i}") for i, T in enumerate(transforms)))

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / ("gt.log" if spec["which"] == "gt.log" else "08.txt")
        path.write_bytes(data)
        reader = read_gt_log if spec["which"] == "gt.log" else read_kitti_poses
        return classify(lambda: reader(path), check_result=check_result, mention=(path.name,))


@settings(FUZZ, max_examples=80)
@given(text_specs)
def test_gt_log_and_kitti_poses(spec):
    """Ground-truth text files give rigid transforms, all records, or a clear error naming the file."""
    check(run_text_records(spec))


# ------------------------------------------------------------------------------------------------ pair folders
json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8,
)
META_KINDS = ("json", "json", "object_keys", "bytes", "latin1", "bom", "nan", "deep", "not_object", "absent")
meta_specs = st.fixed_dictionaries(
    {
        "kind": st.sampled_from(META_KINDS),
        "value": st.dictionaries(st.sampled_from(["name", "scene", "dataset", "source_file", "voxel_size", "x"]),
                                 json_values, max_size=4),
        "raw": st.binary(max_size=48),
        "gt": st.sampled_from(["absent", "txt", "txt34", "npy", "scaled_txt", "garbage_txt", "non_utf8_txt"]),
    }
)


def _meta_bytes(spec: dict[str, Any]) -> bytes | None:
    kind = spec["kind"]
    if kind == "absent":
        return None
    if kind == "bytes":
        return spec["raw"]
    if kind == "latin1":
        return '{"name": "caf\xe9"}'.encode("latin-1")
    if kind == "bom":
        return b"\xef\xbb\xbf" + json.dumps(spec["value"]).encode()
    if kind == "nan":
        return b'{"overlap": NaN, "x": Infinity}'
    if kind == "deep":
        return b"[" * 100_000 + b"]" * 100_000
    if kind == "not_object":
        return b"[1, 2, 3]"
    if kind == "object_keys":
        return json.dumps({"name": {"nested": [1, 2]}, "scene": None, "dataset": 5}).encode()
    return json.dumps(spec["value"]).encode()


def _gt_file(folder: Path, kind: str) -> str | None:
    T = make_transform_value({"kind": "rigid", "seed": 1}).numpy()
    if kind == "absent":
        return None
    if kind == "npy":
        np.save(folder / "T_gt.npy", T)
        return "rigid"
    text = "\n".join(" ".join(f"{v:.9f}" for v in row) for row in (T[:3] if kind == "txt34" else T))
    if kind == "scaled_txt":
        S = T.copy()
        S[:3, :3] *= 2
        text = "\n".join(" ".join(f"{v:.9f}" for v in row) for row in S)
    if kind == "garbage_txt":
        text = "1 2 3\nfour five"
    data = text.encode()
    if kind == "non_utf8_txt":
        data = b"\xff\xfe" + data
    (folder / "T_gt.txt").write_bytes(data)
    return "rigid" if kind in ("txt", "txt34") else "bad"


def run_folder_pairs(spec: dict[str, Any]) -> Outcome:
    from pcr_tta.data.folder import FolderPairs
    from pcr_tta.types import RegistrationPair

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "scene" / "pair0"
        folder.mkdir(parents=True)
        src = good_cloud(30, 0).numpy()
        np.save(folder / "source.npy", src)
        np.save(folder / "target.npy", src + 0.01)
        meta = _meta_bytes(spec)
        if meta is not None:
            (folder / "meta.json").write_bytes(meta)
        gt = _gt_file(folder, spec["gt"])

        def check_result(pair: Any) -> str | None:
            if not isinstance(pair, RegistrationPair):
                return f"returned {type(pair).__name__}"
            if not isinstance(pair.meta, dict) or not isinstance(pair.meta.get("name"), str):
                return f"meta is {pair.meta!r}"
            if gt == "bad":
                return f"accepted a bad T_gt file ({spec['gt']})"
            if gt is None and pair.T_target_source is not None:
                return "invented a ground truth"
            if gt == "rigid":
                problem = transform_problem(pair.T_target_source, "T_target_source")
                if problem:
                    return problem
            if not torch.equal(pair.source, torch.from_numpy(src)):
                return "source differs from source.npy"
            return None

        return classify(lambda: FolderPairs(Path(tmp))[0], check_result=check_result,
                        mention=("meta.json", "T_gt", "pair0"))


@settings(FUZZ, max_examples=60)
@given(meta_specs)
def test_folder_pairs_meta_and_gt(spec):
    """Any meta.json / T_gt bytes give a pair with a dict meta and a rigid (or no) ground truth, or a clear error."""
    check(run_folder_pairs(spec))


# ------------------------------------------------------------------------------------------------ NPZ pairs
npz_specs = st.fixed_dictionaries(
    {
        "source": st.one_of(st.just("good"), cloud_specs(max_mutations=1)),
        "target": st.one_of(st.just("good"), cloud_specs(max_mutations=1)),
        "gt": st.one_of(st.just({"kind": "rigid", "seed": 0}), transform_specs()),
        "meta": st.sampled_from(["json", "absent", "invalid", "list", "bytes", "number", "object_array"]),
        "extra": st.sampled_from([None, "junk"]),
        "corruption": st.sampled_from(["none", "none", "none", "truncate", "flip"]),
        "frac": st.floats(0.0, 1.0, exclude_max=True),
        "flip": st.integers(1, 255),
    }
)


def _npz_array(spec: Any) -> Any:
    if spec == "good":
        return good_cloud(40, 2).numpy()
    obj = make_cloud(spec)
    if isinstance(obj, torch.Tensor):
        if obj.device.type == "meta":
            return None
        if obj.layout != torch.strided:
            obj = obj.to_dense()
        obj = obj.detach()
        return obj.float().numpy() if obj.dtype == torch.bfloat16 else obj.numpy()
    if obj is None:
        return None
    return np.asarray(obj)


def _npz_bytes(spec: dict[str, Any]) -> tuple[bytes, dict[str, Any]]:
    arrays: dict[str, Any] = {}
    for key in ("source", "target"):
        a = _npz_array(spec[key])
        if a is not None:
            arrays[key] = a
    T = make_transform_value(spec["gt"])
    if T is not None:
        arrays["T_target_source"] = np.asarray(T.numpy() if isinstance(T, torch.Tensor) else T)
    meta = {"json": np.array(json.dumps({"name": "p"})), "invalid": np.array("{name"), "list": np.array("[1]"),
            "bytes": np.array(b"\xff\xfe"), "number": np.array(3.0),
            "object_array": np.array([{"a": 1}], dtype=object)}.get(spec["meta"])
    if meta is not None:
        arrays["meta"] = meta
    if spec["extra"] == "junk":
        arrays["junk"] = np.zeros(3)
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # an object array is pickled into the archive: the reader must refuse it
    data = buf.getvalue()
    if spec["corruption"] == "truncate":
        data = data[: int(len(data) * spec["frac"])]
    elif spec["corruption"] == "flip" and data:
        arr = bytearray(data)
        arr[int(spec["frac"] * len(arr))] ^= spec["flip"]
        data = bytes(arr)
    return data, arrays


def run_load_pair_npz(spec: dict[str, Any]) -> Outcome:
    from pcr_tta.data.dataset import load_pair_npz
    from pcr_tta.types import RegistrationPair

    data, arrays = _npz_bytes(spec)

    def check_result(pair: Any) -> str | None:
        if not isinstance(pair, RegistrationPair):
            return f"returned {type(pair).__name__}"
        for name in ("source", "target"):
            c = getattr(pair, name)
            if c.dim() != 2 or c.shape[1] != 3 or c.dtype != torch.float32 or c.shape[0] < 1:
                return f"{name} has shape {tuple(c.shape)} dtype {c.dtype}"
            if not bool(torch.isfinite(c).all()):
                return f"{name} holds NaN/inf"
        if pair.T_target_source is not None:
            problem = transform_problem(pair.T_target_source, "T_target_source")
            if problem:
                return problem
        if not isinstance(pair.meta, dict):
            return f"meta is {type(pair.meta).__name__}"
        if spec["corruption"] == "none" and "source" in arrays:
            want = np.asarray(arrays["source"], dtype=np.float32)
            if want.shape == tuple(pair.source.shape) and not np.array_equal(pair.source.numpy(), want):
                return "source differs from what was saved"
        return None

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "pair.npz"
        path.write_bytes(data)
        return classify(lambda: load_pair_npz(path), check_result=check_result, mention=(path.name,))


@settings(FUZZ, max_examples=80)
@given(npz_specs)
def test_load_pair_npz(spec):
    """NPZ pair files with any arrays give finite clouds and a rigid ground truth, or a clear error."""
    check(run_load_pair_npz(spec))


ENTRY_POINTS = {
    "io.read_points (PLY/PCD/NPY/NPZ/BIN)": ((file_specs,), run_read_points, 30 * len(FORMATS)),
    "read_gt_log / read_kitti_poses": ((text_specs,), run_text_records, 80),
    "FolderPairs (meta.json, T_gt)": ((meta_specs,), run_folder_pairs, 60),
    "data.load_pair_npz": ((npz_specs,), run_load_pair_npz, 80),
}
