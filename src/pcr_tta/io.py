"""Point-cloud and transform file IO with validation.

Every reader returns points as an ``(N, 3)`` float32 :class:`torch.Tensor` in metres (rows of ``x y z``) and
transforms as ``(4, 4)`` float64 numpy arrays in the column convention ``y = R x + t``. Numpy arrays are converted
to tensors here, at the edge of the library.

Bad files fail loudly: a missing file raises :class:`FileNotFoundError`; everything else (unknown extension,
truncated or corrupt file, non-finite rows, empty cloud, malformed transform) raises :class:`PointCloudFormatError`,
a :class:`ValueError` whose message names the file and the problem. This matters because Open3D, on a truncated
binary PLY, prints a warning and returns a cloud of the *header's* size padded with zeros; binary and ASCII PLY
vertex data are therefore parsed here with numpy, where the byte count can be checked, and so are ASCII and binary
PCD files (given a header-only PCD, Open3D returned the previous file's points from stale memory). PLY elements
with list properties are walked row by row with the same byte accounting. Open3D is used only to decompress
``binary_compressed`` PCD data, after its sizes are checked.

Supported point formats (by extension, case-insensitive):

- ``.npy``: an ``(N, 3)`` or ``(N, >3)`` numeric array (the first three columns are ``x y z``).
- ``.npz``: key ``"points"``, else ``"pcd"`` (FCGF's 3DMatch files), else the only array in the archive.
- ``.ply``: ASCII, binary little-endian and binary big-endian; the ``x y z`` properties of element ``vertex``.
- ``.pcd``: ASCII and binary parsed here with numpy (header, sizes and counts checked); ``binary_compressed``
  is decompressed by Open3D after its sizes are checked.
- ``.bin``: KITTI velodyne scans, float32 ``x y z reflectance`` rows (file size a multiple of 16 bytes).
- ``.pth``: legacy ``torch.save`` of a numpy array or tensor (OverlapPredator's 3DMatch fragments). Loading it
  unpickles arbitrary objects, so it needs ``trusted=True``.
"""

from __future__ import annotations

import io as _io
import os
import tokenize
import zipfile
from pathlib import Path
from typing import Union

import numpy as np
import torch
from torch import Tensor

from ._atomic import atomic_write

__all__ = [
    "PointCloudFormatError",
    "POINT_EXTENSIONS",
    "read_points",
    "write_points",
    "read_transform",
    "validate_transform",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Extensions :func:`read_points` understands.
POINT_EXTENSIONS = (".npy", ".npz", ".ply", ".pcd", ".bin", ".pth")
_WRITE_EXTENSIONS = (".npy", ".ply", ".pcd")

_PLY_TYPES = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}


class PointCloudFormatError(ValueError):
    """A point-cloud or transform file is malformed; the message names the file and the problem."""


def _fail(path: Path, problem: str) -> PointCloudFormatError:
    return PointCloudFormatError(f"{path}: {problem}")


def _existing(path: PathLike) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    if p.is_dir():
        raise _fail(p, "is a directory, expected a point-cloud file")
    return p


def read_points(path: PathLike, *, drop_nonfinite: bool = False, trusted: bool = False) -> Tensor:
    """Read a point cloud file into an ``(N, 3)`` float32 tensor (metres).

    Args:
        path: file with one of the extensions in :data:`POINT_EXTENSIONS`.
        drop_nonfinite: Kinect and LiDAR exports can contain NaN/inf rows (invalid depth). ``False`` (default)
            raises on them; ``True`` drops those rows silently.
        trusted: allow ``.pth`` files, which are read with ``torch.load(weights_only=False)`` and can therefore
            execute code embedded in the pickle. Only set this for files from a source you trust.

    Returns:
        ``(N, 3)`` float32 tensor, ``N >= 1``, all finite.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        PointCloudFormatError: unknown extension, corrupt/truncated file, wrong array shape, non-finite rows
            (unless ``drop_nonfinite``), no points, or an untrusted ``.pth``.
    """
    p = _existing(path)
    ext = p.suffix.lower()
    if ext == ".npy":
        arr = _load_npy(p)
    elif ext == ".npz":
        arr = _load_npz(p)
    elif ext == ".ply":
        arr = _read_ply(p)
    elif ext == ".pcd":
        arr = _read_pcd(p)
    elif ext == ".bin":
        # The layout is fixed (x y z reflectance rows): no 3xN guess, a 3-point scan is (3, 4) legitimately.
        arr = _read_kitti_bin(p)[:, :3]
    elif ext == ".pth":
        arr = _read_pth(p, trusted)
    else:
        raise _fail(p, f"unknown point-cloud extension {p.suffix!r}; expected one of {', '.join(POINT_EXTENSIONS)}")
    return _finish_points(p, arr, drop_nonfinite)


def _as_xyz(path: Path, arr: np.ndarray) -> np.ndarray:
    if not isinstance(arr, np.ndarray):
        raise _fail(path, f"expected a numeric array, found {type(arr).__name__}")
    if arr.dtype.kind not in "fiu":
        raise _fail(path, f"expected a numeric array, found dtype {arr.dtype}")
    # A (3, N>3) array is far more likely a transposed cloud than 3 points with extra columns.
    if arr.ndim == 2 and arr.shape[0] == 3 and arr.shape[1] > 3:
        raise _fail(path, f"array of shape {arr.shape} looks like 3xN; store N rows of xyz (e.g. points.T)")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise _fail(path, f"expected an (N, 3) array of xyz rows, found shape {arr.shape}")
    return arr[:, :3]


def _finish_points(path: Path, arr: np.ndarray, drop_nonfinite: bool) -> Tensor:
    xyz = np.asarray(_as_xyz(path, arr), dtype=np.float32)
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        if not drop_nonfinite:
            raise _fail(
                path,
                f"{int((~finite).sum())} of {len(xyz)} points are NaN or infinite "
                "(pass drop_nonfinite=True to drop them)",
            )
        xyz = xyz[finite]
    if xyz.shape[0] == 0:
        raise _fail(path, "contains no points" + (" after dropping non-finite rows" if not finite.all() else ""))
    return torch.from_numpy(np.ascontiguousarray(xyz))


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, SyntaxError, tokenize.TokenError) as exc:  # numpy parses the header
        if "allow_pickle" in str(exc):
            # numpy's own advice (load it unsafely) is wrong for a corrupt file and unsafe for a foreign one.
            raise _fail(path, "is not a plain numeric .npy array (corrupt, or pickled Python objects, which "
                              "pcr-tta never unpickles): save the points with np.save(path, float_array)") from exc
        raise _fail(path, f"not a readable .npy array ({exc})") from exc


def _load_npz(path: Path) -> np.ndarray:
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):  # np.load sniffs the content: .npy bytes named .npz
            raise _fail(path, "holds a single .npy array, not an .npz archive; rename it to .npy")
        with loaded as archive:
            keys = list(archive.keys())
            for key in ("points", "pcd"):
                if key in archive:
                    return archive[key]
            if len(keys) == 1:
                return archive[keys[0]]
    except (ValueError, OSError, EOFError, SyntaxError, tokenize.TokenError, zipfile.BadZipFile) as exc:
        raise _fail(path, f"not a readable .npz archive ({exc})") from exc
    raise _fail(path, f"cannot tell which array holds the points: keys {keys}; name it 'points'")


#: A KITTI ``.bin`` coordinate beyond this (metres) means the file is not float32 x y z reflectance rows.
_MAX_BIN_RANGE_M = 1.0e5


def _read_kitti_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16:
        raise _fail(
            path,
            f"size {size} bytes is not a multiple of 16; a KITTI velodyne scan is float32 rows of "
            "x y z reflectance (truncated or not a velodyne file?)",
        )
    rows = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    # Real velodyne coordinates are within a few hundred metres; float64 rows, or another layout (e.g. nuScenes'
    # five values per point), read as float32 x y z r give astronomically large values. (Non-finite rows are left
    # to read_points' own check, which can drop them.)
    far = (np.abs(np.nan_to_num(rows[:, :3], nan=0.0, posinf=0.0, neginf=0.0)) > _MAX_BIN_RANGE_M).any(axis=1)
    if far.any():
        raise _fail(
            path,
            f"{int(far.sum())} of {len(rows)} rows have coordinates beyond {_MAX_BIN_RANGE_M:g} m when read as "
            "KITTI velodyne float32 rows of x y z reflectance: float64 rows, or another layout (nuScenes .pcd.bin "
            "has 5 values per point)? Convert it to .npy or .ply",
        )
    return rows


def _read_pth(path: Path, trusted: bool) -> np.ndarray:
    if not trusted:
        raise _fail(
            path,
            ".pth files are pickles: loading one with torch.load(weights_only=False) can execute arbitrary code. "
            "Pass trusted=True only if you trust the file's origin, or convert it to .npy",
        )
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many unrelated types for corrupt pickles
        raise _fail(path, f"torch.load failed ({type(exc).__name__}: {exc})") from exc
    if isinstance(obj, Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, dict):
        for key in ("points", "pcd", "xyz"):
            if key in obj:
                obj = obj[key]
                break
        if isinstance(obj, Tensor):
            obj = obj.detach().cpu().numpy()
    if not isinstance(obj, np.ndarray):
        raise _fail(path, f"expected a pickled (N, 3) array or tensor, found {type(obj).__name__}")
    return obj


# --- PLY ------------------------------------------------------------------------------------------------------


class _PlyElement:
    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        self.props: list[tuple[str, str | None]] = []  # (name, numpy type) — None type for list properties
        self.lists: dict[str, tuple[str, str]] = {}  # list property name -> (count type, item type)

    @property
    def has_lists(self) -> bool:
        return any(t is None for _, t in self.props)


def _parse_ply_header(path: Path, raw: bytes) -> tuple[str, list[_PlyElement], int]:
    if not raw.startswith(b"ply"):
        raise _fail(path, "not a PLY file (missing 'ply' magic)")
    end = raw.find(b"end_header")
    if end < 0:
        raise _fail(path, "PLY header has no 'end_header' line (truncated or corrupt header)")
    newline = raw.find(b"\n", end)
    if newline < 0:
        raise _fail(path, "PLY header ends without a newline (truncated)")
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[_PlyElement] = []
    for line in header[1:]:
        tokens = line.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        if tokens[0] == "format":
            if len(tokens) < 2 or tokens[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise _fail(path, f"unsupported PLY format line {line.strip()!r}")
            fmt = tokens[1]
        elif tokens[0] == "element":
            try:
                elements.append(_PlyElement(tokens[1], int(tokens[2])))
            except (IndexError, ValueError):
                raise _fail(path, f"malformed PLY element line {line.strip()!r}") from None
            if elements[-1].count < 0:
                # numpy reads "count=-1" as "everything", so a negative count must never reach frombuffer.
                raise _fail(path, f"PLY element {tokens[1]!r} declares a negative count ({elements[-1].count})")
        elif tokens[0] == "property":
            if not elements:
                raise _fail(path, "PLY property declared before any element")
            if len(tokens) >= 5 and tokens[1] == "list":
                if tokens[2] not in _PLY_TYPES or tokens[3] not in _PLY_TYPES:
                    raise _fail(path, f"unsupported PLY property line {line.strip()!r}")
                elements[-1].props.append((tokens[4], None))
                elements[-1].lists[tokens[4]] = (_PLY_TYPES[tokens[2]], _PLY_TYPES[tokens[3]])
            elif len(tokens) >= 3 and tokens[1] in _PLY_TYPES:
                elements[-1].props.append((tokens[2], _PLY_TYPES[tokens[1]]))
            else:
                raise _fail(path, f"unsupported PLY property line {line.strip()!r}")
    if fmt is None:
        raise _fail(path, "PLY header has no format line")
    return fmt, elements, newline + 1


def _read_ply(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    fmt, elements, offset = _parse_ply_header(path, raw)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise _fail(path, f"PLY has no 'vertex' element (elements: {names})")
    k = names.index("vertex")
    vertex = elements[k]
    prop_names = [n for n, _ in vertex.props]
    missing = [c for c in "xyz" if c not in prop_names]
    if missing:
        raise _fail(path, f"PLY vertex element lacks properties {missing} (has {prop_names})")
    if vertex.count == 0:
        raise _fail(path, "contains no points (PLY header declares 0 vertices)")
    if fmt == "ascii":
        return _read_ply_ascii(path, raw[offset:], elements[:k], vertex)
    order = "<" if fmt == "binary_little_endian" else ">"
    if vertex.has_lists or any(e.has_lists for e in elements[:k]):
        # Open3D reads these, but on a truncated file it pads the header's count with zeros: walk them here.
        return _read_ply_binary_lists(path, raw, offset, elements[: k + 1], order)
    skip = sum(e.count * np.dtype([(n, order + t) for n, t in e.props]).itemsize for e in elements[:k])
    dtype = np.dtype([(n, order + t) for n, t in vertex.props])
    need = vertex.count * dtype.itemsize
    have = len(raw) - offset - skip
    if have < need:
        raise _fail(
            path,
            f"truncated binary PLY: header declares {vertex.count} vertices ({need} bytes) but only {max(have, 0)} "
            f"bytes of vertex data follow ({max(have, 0) // dtype.itemsize} complete vertices)",
        )
    rows = np.frombuffer(raw, dtype=dtype, count=vertex.count, offset=offset + skip)
    return np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(np.float64)


def _read_ply_ascii(path: Path, body: bytes, before: list[_PlyElement], vertex: _PlyElement) -> np.ndarray:
    lines = [ln for ln in body.decode("ascii", errors="replace").splitlines() if ln.strip()]
    start = sum(e.count for e in before)
    rows = lines[start : start + vertex.count]
    if len(rows) < vertex.count:
        raise _fail(
            path, f"truncated ASCII PLY: header declares {vertex.count} vertices but only {len(rows)} lines follow"
        )
    if start + vertex.count == len(lines) and not body.rstrip(b" \t").endswith((b"\n", b"\r")):
        # "0.25" cut to "0.2" still parses: a last vertex line without its newline is the only trace of the cut.
        raise _fail(path, "truncated ASCII PLY: the file ends in the middle of its last vertex line "
                          "(no final newline)")
    if vertex.has_lists:
        return _ascii_rows_with_lists(path, rows, vertex)
    try:
        data = np.loadtxt(_io.StringIO("\n".join(rows)), dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise _fail(path, f"corrupt ASCII PLY vertex data ({exc})") from exc
    if data.shape[1] != len(vertex.props):
        raise _fail(path, f"ASCII PLY vertex rows have {data.shape[1]} values, header declares {len(vertex.props)}")
    cols = [[n for n, _ in vertex.props].index(c) for c in "xyz"]
    return data[:, cols]


def _ascii_rows_with_lists(path: Path, rows: list[str], vertex: _PlyElement) -> np.ndarray:
    out = np.empty((len(rows), 3), dtype=np.float64)
    for r, line in enumerate(rows):
        tokens, pos, xyz = line.split(), 0, {}
        try:
            for name, kind in vertex.props:
                if kind is None:
                    pos += 1 + int(tokens[pos])
                else:
                    xyz[name] = float(tokens[pos])
                    pos += 1
        except (IndexError, ValueError):
            raise _fail(path, f"corrupt ASCII PLY vertex {r}: {line.strip()[:60]!r} does not match the header") from None
        if pos != len(tokens):
            raise _fail(path, f"corrupt ASCII PLY vertex {r}: {len(tokens)} values, the header implies {pos}")
        out[r] = (xyz["x"], xyz["y"], xyz["z"])
    return out


def _read_ply_binary_lists(path: Path, raw: bytes, offset: int, elements: list[_PlyElement], order: str) -> np.ndarray:
    """Walk binary PLY rows with list properties up to and including the vertices, checking every byte count."""
    pos = offset
    vertex = elements[-1]

    def take(code: str, what: str) -> float:
        nonlocal pos
        size = np.dtype(code).itemsize
        if pos + size > len(raw):
            raise _fail(path, f"truncated binary PLY: the file ends inside {what}")
        value = np.frombuffer(raw, dtype=order + code, count=1, offset=pos)[0]
        pos += size
        return value

    for e in elements:
        if not e.has_lists and e is not vertex:
            size = e.count * np.dtype([(n, order + t) for n, t in e.props]).itemsize
            if pos + size > len(raw):
                raise _fail(path, f"truncated binary PLY: the file ends inside element {e.name!r}")
            pos += size
            continue
        out = np.empty((e.count, 3), dtype=np.float64) if e is vertex else None
        for r in range(e.count):
            for name, kind in e.props:
                if kind is None:
                    count_code, item_code = e.lists[name]
                    n = int(take(count_code, f"{e.name} {r}"))
                    if n < 0:
                        raise _fail(path, f"PLY {e.name} {r}: negative list length {n}")
                    pos += n * np.dtype(item_code).itemsize
                    if pos > len(raw):
                        raise _fail(path, f"truncated binary PLY: the file ends inside {e.name} {r}")
                else:
                    value = take(kind, f"{e.name} {r}")
                    if out is not None and name in ("x", "y", "z"):
                        out[r, "xyz".index(name)] = value
        if out is not None:
            return out
    raise AssertionError("unreachable: the vertex element is the last one walked")


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _parse_pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """The PCD header's keyword lines (``FIELDS`` .. ``DATA``) and the byte offset where the data starts.

    Open3D is not trusted with the header: given a header-only file it returned rows from stale memory (the
    previous file's points), so every size and count is checked here before any data is read.
    """
    header: dict[str, list[str]] = {}
    offset = 0
    for _ in range(64):  # PCD headers are 10-11 lines; bound the scan for binary garbage
        newline = raw.find(b"\n", offset)
        if newline < 0:
            break
        line = raw[offset:newline].decode("ascii", errors="replace").strip()
        offset = newline + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, offset
    if "DATA" not in header and any(k in header for k in ("FIELDS", "POINTS", "WIDTH")):
        raise _fail(path, "PCD header has no DATA line (truncated header?)")
    raise _fail(path, "not a PCD file (no FIELDS/POINTS/DATA header)")


def _pcd_layout(path: Path, header: dict[str, list[str]]) -> tuple[np.dtype, int, str]:
    for key in ("FIELDS", "SIZE", "TYPE"):
        if not header.get(key):
            raise _fail(path, f"PCD header lacks a {key} line")
    fields, sizes, types = header["FIELDS"], header["SIZE"], header["TYPE"]
    counts = header.get("COUNT") or ["1"] * len(fields)
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise _fail(path, f"PCD header FIELDS/SIZE/TYPE/COUNT have different lengths "
                          f"({len(fields)}/{len(sizes)}/{len(types)}/{len(counts)})")
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise _fail(path, f"PCD FIELDS lack {missing} (has {fields})")

    def integer(key: str, text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise _fail(path, f"malformed PCD {key} value {text!r}") from None
        if value < 0:
            raise _fail(path, f"PCD {key} is negative ({value})")
        return value

    columns = []
    for name, size, kind, count in zip(fields, sizes, types, counts):
        code = _PCD_TYPES.get((kind.upper(), integer("SIZE", size)))
        if code is None:
            raise _fail(path, f"unsupported PCD field type {kind}{size} for field {name!r}")
        n = integer("COUNT", count)
        columns.append((name, "<" + code, (n,)) if n != 1 else (name, "<" + code))
    # Padding fields are all called "_"; structured dtypes need unique names.
    columns = [(f"_pad{i}", *c[1:]) if c[0] == "_" else c for i, c in enumerate(columns)]
    if len({c[0] for c in columns}) != len(columns):
        raise _fail(path, f"PCD FIELDS repeat a name ({fields})")
    if "POINTS" in header:
        points = integer("POINTS", (header["POINTS"] or ["?"])[0])
    elif "WIDTH" in header and "HEIGHT" in header:
        points = integer("WIDTH", (header["WIDTH"] or ["?"])[0]) * integer("HEIGHT", (header["HEIGHT"] or ["?"])[0])
    else:
        raise _fail(path, "PCD header has neither POINTS nor WIDTH/HEIGHT")
    data = (header["DATA"] or ["?"])[0].lower()
    if data not in ("ascii", "binary", "binary_compressed"):
        raise _fail(path, f"unsupported PCD DATA type {data!r} (expected ascii, binary or binary_compressed)")
    return np.dtype(columns), points, data


def _read_pcd(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    header, offset = _parse_pcd_header(path, raw)
    dtype, declared, data = _pcd_layout(path, header)
    if declared == 0:
        raise _fail(path, "contains no points (PCD header declares 0 points)")
    if data == "binary":
        need = declared * dtype.itemsize
        have = len(raw) - offset
        if have < need:
            raise _fail(path, f"truncated binary PCD: header declares {declared} points ({need} bytes) but only "
                              f"{have} bytes of data follow ({have // dtype.itemsize} complete points)")
        rows = np.frombuffer(raw, dtype=dtype, count=declared, offset=offset)
        return np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(np.float64)
    if data == "ascii":
        lines = [ln for ln in raw[offset:].decode("ascii", errors="replace").splitlines() if ln.strip()]
        if len(lines) < declared:
            raise _fail(path, f"truncated ASCII PCD: header declares {declared} points but only {len(lines)} "
                              "lines follow")
        if len(lines) == declared and not raw.endswith(b"\n"):
            raise _fail(path, "truncated ASCII PCD: the file ends in the middle of its last point line")
        width = sum(int(np.prod(dtype[n].shape)) if dtype[n].shape else 1 for n in dtype.names)
        try:
            values = np.loadtxt(_io.StringIO("\n".join(lines[:declared])), dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise _fail(path, f"corrupt ASCII PCD point data ({exc})") from exc
        if values.shape[1] != width:
            raise _fail(path, f"ASCII PCD rows have {values.shape[1]} values, the header declares {width}")
        starts = np.cumsum([0] + [int(np.prod(dtype[n].shape)) if dtype[n].shape else 1 for n in dtype.names])
        cols = [int(starts[list(dtype.names).index(c)]) for c in "xyz"]
        return values[:, cols]
    # binary_compressed: LZF-compressed columns; sizes are checked here, decompression is left to Open3D.
    if len(raw) - offset < 8:
        raise _fail(path, "truncated binary_compressed PCD: no compressed-size record after the header")
    compressed, uncompressed = np.frombuffer(raw, dtype="<u4", count=2, offset=offset)
    if uncompressed != declared * dtype.itemsize:
        raise _fail(path, f"binary_compressed PCD: uncompressed size {int(uncompressed)} bytes does not match "
                          f"{declared} points of {dtype.itemsize} bytes")
    if len(raw) - offset - 8 < int(compressed):
        raise _fail(path, f"truncated binary_compressed PCD: {int(compressed)} compressed bytes declared, "
                          f"{len(raw) - offset - 8} present")
    import open3d as o3d

    # Open3D drops NaN rows only when asked; keep them so the caller's drop_nonfinite policy applies.
    cloud = o3d.io.read_point_cloud(str(path), format="pcd", remove_nan_points=False, remove_infinite_points=False)
    pts = np.asarray(cloud.points)
    if pts.shape[0] != declared:
        raise _fail(path, f"PCD header declares {declared} points but {pts.shape[0]} were read (corrupt data?)")
    return pts


# --- writing --------------------------------------------------------------------------------------------------


def write_points(path: PathLike, points: Tensor | np.ndarray) -> None:
    """Write an ``(N, 3)`` point cloud (metres) as ``.npy`` (float32), ``.ply`` (binary little-endian float32)
    or ``.pcd`` (Open3D, binary).

    Args:
        path: destination; its extension selects the format. Parent folders must exist.
        points: ``(N, 3)`` tensor or array, ``N >= 1``; written as float32. Non-finite values are written as is.

    Raises:
        PointCloudFormatError: unsupported extension, wrong shape or no points.
        FileNotFoundError: the parent folder does not exist.

    The file is written atomically (:func:`pcr_tta._atomic.atomic_write`): a crash leaves the previous file.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in _WRITE_EXTENSIONS:
        raise _fail(p, f"cannot write extension {p.suffix!r}; expected one of {', '.join(_WRITE_EXTENSIONS)}")
    arr = points.detach().cpu().numpy() if isinstance(points, Tensor) else np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise _fail(p, f"points to write must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise _fail(p, "refusing to write an empty cloud (0 points)")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if ext == ".npy":
        with atomic_write(p) as fh:
            np.save(fh, arr)
    elif ext == ".ply":
        header = (
            "ply\nformat binary_little_endian 1.0\ncomment written by pcr_tta\n"
            f"element vertex {arr.shape[0]}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
        )
        with atomic_write(p) as fh:
            fh.write(header.encode("ascii"))
            fh.write(arr.astype("<f4").tobytes())
    else:
        import open3d as o3d

        cloud = o3d.geometry.PointCloud()
        cloud.points = o3d.utility.Vector3dVector(arr.astype(np.float64))
        # Open3D writes to a path, not a file object: let it write a temporary sibling that is then renamed.
        with atomic_write(p) as fh:
            tmp = p.with_name(f".{p.name}.{os.getpid()}.open3d.pcd")
            try:
                if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False):
                    raise _fail(p, "Open3D failed to write the PCD file")
                fh.write(tmp.read_bytes())
            finally:
                tmp.unlink(missing_ok=True)


# --- transforms -----------------------------------------------------------------------------------------------


def validate_transform(T: np.ndarray, source: str = "transform", *, rotation_tol: float = 1e-3) -> np.ndarray:
    """Check that ``T`` is a finite rigid ``(4, 4)`` transform and return it as float64.

    Args:
        T: ``(4, 4)`` array, column convention ``y = R x + t`` (``T_target_source``).
        source: what to name in error messages (usually the file path).
        rotation_tol: allowed max-abs deviation of ``Rᵀ R`` from the identity. Published ground truth is often
            stored with 6-9 digits (3DMatch's ``gt.log`` deviates by ~5e-5), hence not machine precision.

    Raises:
        PointCloudFormatError: wrong shape, non-finite entries, last row not ``[0, 0, 0, 1]``, or a ``R`` that is
            not a rotation (not orthonormal, or a reflection).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise PointCloudFormatError(f"{source}: transform must be 4x4 (or 3x4 rows in a text file), got shape {T.shape}")
    if not np.isfinite(T).all():
        raise PointCloudFormatError(f"{source}: transform contains NaN or infinite entries")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise PointCloudFormatError(f"{source}: transform's last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > rotation_tol:
        raise PointCloudFormatError(
            f"{source}: rotation block is not orthonormal (max |RᵀR - I| = {err:.3g} > {rotation_tol:g})"
        )
    if np.linalg.det(R) < 0:
        raise PointCloudFormatError(f"{source}: rotation block has determinant < 0 (a reflection, not a rotation)")
    return T


def read_transform(path: PathLike, *, rotation_tol: float = 1e-3) -> np.ndarray:
    """Read a rigid transform ``T_target_source`` (column convention ``y = R x + t``) from a file.

    Args:
        path: ``.npy`` holding a ``(4, 4)`` or ``(3, 4)`` array, or a whitespace-separated text file with 4 rows of
            4 numbers or 3 rows of 4 numbers (the ``[0, 0, 0, 1]`` row implied); ``#`` starts a comment.
        rotation_tol: see :func:`validate_transform`.

    Returns:
        ``(4, 4)`` float64 numpy array.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        PointCloudFormatError: unreadable file or a matrix that is not a finite rigid transform.
    """
    p = _existing(path)
    if p.suffix.lower() == ".npy":
        T = _load_npy(p)
        if T.dtype.kind not in "fiu":
            raise _fail(p, f"transform must be numeric, found dtype {T.dtype}")
        T = T.astype(np.float64)
    else:
        rows = []
        for line in p.read_text(errors="replace").splitlines():
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            try:
                rows.append([float(v) for v in line.replace(",", " ").split()])
            except ValueError:
                raise _fail(p, f"non-numeric transform row {line!r}") from None
        if not rows or any(len(r) != len(rows[0]) for r in rows):
            raise _fail(p, f"transform rows must all have the same length, got lengths {[len(r) for r in rows]}")
        T = np.asarray(rows, dtype=np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    return validate_transform(T, str(p), rotation_tol=rotation_tol)
