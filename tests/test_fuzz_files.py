"""Property-based fuzzing of the file readers and the scores-CSV resume parser.

Whatever bytes a file holds, a reader returns a valid ``(N, 3)`` float32 finite tensor or raises a
``ValueError``/``FileNotFoundError`` whose message names the file; nothing else escapes (no IndexError, no
struct/numpy internals, no stale Open3D data). Inputs are mutations of valid files (truncation, byte flips, header
edits), which reach far deeper than random bytes. Counts are printed with ``pytest -s``.
"""

from __future__ import annotations

import collections
import json
import struct

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcr_tta import cli
from pcr_tta.data.threedmatch import read_gt_log
from pcr_tta.evaluation import PairScore
from pcr_tta.io import read_points, read_transform

COUNTS: collections.Counter = collections.Counter()
FAST = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

@pytest.fixture(scope="module", autouse=True)
def _report_counts():
    yield
    print("\nfuzz counts (inputs tried / clear errors / read):", json.dumps(dict(sorted(COUNTS.items())), indent=1))


_PTS = np.arange(24, dtype=np.float32).reshape(8, 3) / 7.0


def _ply_binary() -> bytes:
    head = ("ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
            "element vertex 8\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    return head.encode() + struct.pack("<B3i", 3, 0, 1, 2) + _PTS.tobytes()


def _ply_ascii() -> bytes:
    head = "ply\nformat ascii 1.0\nelement vertex 8\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    return (head + "".join(" ".join(f"{v:.6f}" for v in r) + "\n" for r in _PTS)).encode()


def _pcd(data: str) -> bytes:
    head = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 8\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 8\nDATA {data}\n")
    body = _PTS.tobytes() if data == "binary" else "".join(" ".join(map(str, r)) + "\n" for r in _PTS).encode()
    return head.encode() + body


def _gt_log() -> bytes:
    return b"0 1 2\n1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"


SEEDS = {".ply": [_ply_binary(), _ply_ascii()], ".pcd": [_pcd("binary"), _pcd("ascii")],
         ".bin": [np.hstack([_PTS, np.ones((8, 1), np.float32)]).tobytes()],
         ".txt": [b"1 0 0 0\n0 1 0 0\n0 0 1 0\n"], ".log": [_gt_log()]}


@st.composite
def mutated(draw, ext):
    data = bytearray(draw(st.sampled_from(SEEDS[ext])))
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "digit", "nul"]))
        if not data:
            break
        at = draw(st.integers(0, len(data) - 1))
        if op == "truncate":
            del data[at:]
        elif op == "flip":
            data[at] = draw(st.integers(0, 255))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == "digit":  # header counts are where the defects hide: rewrite one digit
            digits = [i for i, b in enumerate(data[:200]) if chr(b).isdigit()]
            if digits:
                data[draw(st.sampled_from(digits))] = ord(draw(st.sampled_from("0123456789-")))
        else:
            data[at:at] = b"\x00" * draw(st.integers(1, 64))
    return bytes(data)


def _classify(path, fn):
    try:
        out = fn()
    except (ValueError, FileNotFoundError) as exc:
        assert path.name in str(exc), f"error does not name the file: {exc}"
        return "clear error"
    return out


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".bin"])
def test_point_readers_never_leak(tmp_path, ext):
    @FAST
    @given(data=mutated(ext))
    def check(data):
        path = tmp_path / f"cloud{ext}"
        path.write_bytes(data)
        out = _classify(path, lambda: read_points(path))
        COUNTS[f"read_points{ext}"] += 1
        if isinstance(out, str):
            COUNTS[f"read_points{ext}: {out}"] += 1
            return
        assert out.dtype == torch.float32 and out.ndim == 2 and out.shape[1] == 3 and out.shape[0] >= 1
        assert torch.isfinite(out).all()
        COUNTS[f"read_points{ext}: read"] += 1

    check()


@pytest.mark.parametrize("ext, reader", [(".txt", read_transform), (".log", read_gt_log)])
def test_transform_readers_never_leak(tmp_path, ext, reader):
    @FAST
    @given(data=mutated(ext))
    def check(data):
        path = tmp_path / f"gt{ext}"
        path.write_bytes(data)
        out = _classify(path, lambda: reader(path))
        COUNTS[reader.__name__] += 1
        COUNTS[f"{reader.__name__}: {'clear error' if isinstance(out, str) else 'read'}"] += 1

    check()


ROW = PairScore("fgr", "p0", "s", 1.5, 0.02, True, 0.25)


@FAST
@given(tail=st.binary(max_size=80), keep=st.integers(0, 200))
def test_resume_parser_keeps_every_complete_row_whatever_follows(tmp_path_factory, tail, keep):
    """Complete rows survive any tail; the tail never raises past the parser and never becomes a row."""
    path = tmp_path_factory.mktemp("csv") / "scores.csv"
    cli._write_csv(path, [ROW, PairScore("fgr", "p1", "s", 2.5, 0.03, True, 0.5)])
    good = path.read_bytes()
    damaged = good + tail[:keep]
    path.write_bytes(damaged)
    scores, problems = cli._parse_scores(path, None)
    COUNTS["resume parser"] += 1
    assert [s.pair for s in scores[:2]] == ["p0", "p1"]
    if len(scores) > 2:  # only a tail holding a whole line (with its line break) can add a row
        assert b"\n" in tail[:keep] or b"\r" in tail[:keep]
    COUNTS["resume parser: tail dropped with a message" if problems else "resume parser: tail harmless"] += 1
