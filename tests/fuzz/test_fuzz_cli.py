"""Fuzz the ``pcr-tta`` command line in-process: ``pcr_tta.cli.main([...])`` with fuzzed argv and bad paths.

Every run either succeeds (exit status 0, a finite rigid matrix printed by ``register``, the files ``eval``
promises) or ends with ``SystemExit`` with a non-zero code and a one-line message on stderr, never a traceback
or an exception escaping ``main``. One unreadable pair must not abort an evaluation of many; see ``_oracle.py``.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
import traceback
import warnings
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fuzz._oracle import FUZZ, Outcome, check, classify, good_cloud, mutated, transform_problem

# ------------------------------------------------------------------------------------------------ workspace
CLOUDS = ("good", "good", "good", "missing", "dir", "garbage_ply", "empty_npy", "nan_npy", "two_points",
          "unknown_ext", "text_npy")
DATA = ("synthetic", "synthetic", "folder", "folder_one_bad", "missing", "file", "empty_dir", "bad_3dmatch",
        "bad_kitti", "unknown_domain")
OUTS = ("fresh", "fresh", "under_file", "torn_csv", "nul_csv", "garbage_csv", "is_file")
CHECKPOINTS = ("none", "none", "valid", "missing", "garbage", "dir", "nan_weights", "not_trainer")


@lru_cache(maxsize=1)
def _trainer_checkpoint() -> bytes:
    from helpers import seeded, tiny_model
    from pcr_tta import MetaAuxTrainer, TTAWrapper

    w = seeded(lambda: TTAWrapper(tiny_model(max_points=60), aux_tasks=["reconstruction", "correspondence"],
                                  steps=1, lr=1e-3))
    buf = io.BytesIO()
    torch.save(MetaAuxTrainer(w).state_dict(), buf)
    return buf.getvalue()


def _cloud(root: Path, name: str, kind: str) -> str:
    pts = good_cloud(60, hash(name) % 4).numpy()
    if kind == "good":
        path = root / f"{name}.npy"
        np.save(path, pts)
    elif kind == "missing":
        path = root / f"{name}_missing.npy"
    elif kind == "dir":
        path = root / f"{name}_dir.npy"
        path.mkdir()
    elif kind == "garbage_ply":
        path = root / f"{name}.ply"
        path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 9\nproperty float x\nend_header\n1 2")
    elif kind == "empty_npy":
        path = root / f"{name}.npy"
        np.save(path, np.zeros((0, 3), np.float32))
    elif kind == "nan_npy":
        path = root / f"{name}.npy"
        bad = pts.copy()
        bad[3] = math.nan
        np.save(path, bad)
    elif kind == "two_points":
        path = root / f"{name}.npy"
        np.save(path, pts[:2])
    elif kind == "unknown_ext":
        path = root / f"{name}.xyz"
        path.write_text("0 0 0\n1 1 1\n")
    else:  # text_npy: text under a .npy name
        path = root / f"{name}.npy"
        path.write_text("not numpy")
    return str(path)


def _pair_folder(folder: Path, seed: int, bad: bool = False) -> None:
    folder.mkdir(parents=True)
    pts = good_cloud(60, seed).numpy()
    np.save(folder / "source.npy", pts)
    np.save(folder / "target.npy", pts + np.float32(0.01))
    np.savetxt(folder / "T_gt.txt", np.array([[1, 0, 0, 0.01], [0, 1, 0, 0.01], [0, 0, 1, 0.01], [0, 0, 0, 1.0]]))
    if bad:
        (folder / "source.npy").write_bytes(b"\x93NUMPY garbage")


def _data(root: Path, kind: str) -> str:
    if kind == "synthetic":
        return "object"
    if kind == "unknown_domain":
        return "object-typo"
    path = root / f"data_{kind}"
    if kind == "folder":
        _pair_folder(path / "scene" / "p0", 0)
    elif kind == "folder_one_bad":  # the unreadable pair sorts first, so even --pairs 1 reaches it
        _pair_folder(path / "scene" / "p0", 0, bad=True)
        _pair_folder(path / "scene" / "p1", 1)
    elif kind == "file":
        path.write_text("x")
    elif kind == "empty_dir":
        path.mkdir()
    elif kind == "bad_3dmatch":
        (path / "scene").mkdir(parents=True)
        (path / "scene" / "gt.log").write_bytes(b"0 1 2\n1 0 0\x00\xff\n")
    elif kind == "bad_kitti":
        (path / "poses").mkdir(parents=True)
        (path / "poses" / "08.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 nan\n")
    return str(path)


def _out(root: Path, kind: str) -> str:
    path = root / "out"
    header = "method,pair,scene,rotation_error,translation_error,success,seconds,tta_accepted,tta_loss_first," \
             "tta_loss_last,tta_fallback\n"
    if kind == "under_file":
        (root / "afile").write_text("x")
        return str(root / "afile" / "out")
    if kind == "is_file":
        path.write_text("x")
        return str(path)
    if kind in ("torn_csv", "nul_csv", "garbage_csv"):
        path.mkdir()
        tail = {"torn_csv": "fgr,object-1,,0.5,0.0", "nul_csv": "\x00" * 64,
                "garbage_csv": "\xff\xfe,,\n\"unterminated"}
        (path / "scores.csv").write_text(header + tail[kind], errors="surrogateescape")
    return str(path)


def _checkpoint(root: Path, kind: str) -> str | None:
    if kind == "none":
        return None
    path = root / "ckpt.pth"
    if kind == "valid":
        path.write_bytes(_trainer_checkpoint())
    elif kind == "garbage":
        path.write_bytes(b"PK\x03\x04 not a zip")
    elif kind == "dir":
        path.mkdir()
    elif kind == "nan_weights":
        state = torch.load(io.BytesIO(_trainer_checkpoint()), weights_only=True)
        k = next(iter(state["wrapper"]))
        state["wrapper"][k] = torch.full_like(state["wrapper"][k], math.nan)
        torch.save(state, path)
    elif kind == "not_trainer":
        torch.save({"weight": torch.zeros(3)}, path)
    return str(path)


# ------------------------------------------------------------------------------------------------ strategies
METHODS = ("fgr", "fgr", "reference", "", ",", "nope", "fgr,fgr", "FGR")
option_values = {
    "--voxel-size": st.sampled_from(["0.05", "0", "-1", "nan", "inf", "abc", "1e9"]),
    "--seed": st.sampled_from(["0", "-5", str(2**70), "x"]),
    "--preset": st.sampled_from(["indoor", "outdoor", "bogus"]),
}
OPTIONS = st.dictionaries(st.sampled_from(sorted(option_values)), st.just(None), min_size=1, max_size=2)
VALUES = st.fixed_dictionaries(option_values)
register_specs = mutated(
    {"command": "register", "source": "good", "target": "good", "method": "fgr", "tta": False, "checkpoint": "none",
     "png": "none", "options": {}, "values": {}},
    {
        "source": st.sampled_from(CLOUDS),
        "target": st.sampled_from(CLOUDS),
        "method": st.sampled_from(METHODS),
        "tta": st.booleans(),
        "checkpoint": st.sampled_from(CHECKPOINTS),
        "png": st.sampled_from(["ok", "missing_dir", "under_file"]),
        "options": OPTIONS,
        "values": VALUES,
    },
)
eval_specs = mutated(
    {"command": "eval", "method": "fgr", "data": "synthetic", "out": "fresh", "checkpoint": "none", "tta": "off",
     "pairs": "1", "format": "auto", "extra": [], "options": {}, "values": {}},
    {
        "method": st.sampled_from(METHODS),
        "data": st.sampled_from(DATA),
        "out": st.sampled_from(OUTS),
        "checkpoint": st.sampled_from(CHECKPOINTS),
        "tta": st.sampled_from(["on", "both", "maybe"]),
        "pairs": st.sampled_from(["2", "0", "-1", "x"]),
        "format": st.sampled_from(["folder", "3dmatch", "kitti", "ply"]),
        "extra": st.sampled_from([["--workers", "0"], ["--max-iterations", "0"], ["--max-iterations", "5"],
                                  ["--bogus"]]),
        "options": OPTIONS,
        "values": VALUES,
    },
)
misc_specs = st.sampled_from([[], ["demo"], ["bogus"], ["eval"], ["register"], ["register", "a"], ["--help"],
                              ["eval", "--help"], ["--version"], ["register", "--method"]])


def build_argv(spec: Any, root: Path) -> list[str]:
    if isinstance(spec, list):
        return list(spec)
    argv = [spec["command"]]
    method = spec["method"]
    if spec["command"] == "register":
        argv += [_cloud(root, "source", spec["source"]), _cloud(root, "target", spec["target"]), "--method", method]
        if spec["tta"]:
            argv.append("--tta")
        if spec["png"] != "none":
            (root / "afile").write_text("x")
            argv += ["--png", str({"ok": root / "fig.png", "missing_dir": root / "nodir" / "fig.png",
                                   "under_file": root / "afile" / "fig.png"}[spec["png"]])]
    else:
        argv += ["--method", method, "--data", _data(root, spec["data"]), "--out", _out(root, spec["out"]),
                 "--tta", spec["tta"], "--pairs", spec["pairs"], "--format", spec["format"], "--no-progress"]
        argv += spec["extra"]
    ckpt = _checkpoint(root, spec["checkpoint"])
    if ckpt is not None:
        argv += ["--checkpoint", ckpt]
    for opt in spec["options"]:
        argv += [opt, spec["values"].get(opt, "0.05")]
    return argv


# ------------------------------------------------------------------------------------------------ oracle
def _register_output_problem(stdout: str) -> str | None:
    rows = []
    for line in stdout.splitlines():
        parts = line.split()
        try:
            values = [float(v) for v in parts]
        except ValueError:
            continue
        if len(values) == 4:
            rows.append(values)
    if len(rows) != 4:
        return f"register printed {len(rows)} matrix rows, expected 4:\n{stdout[-400:]}"
    return transform_problem(np.array(rows), "printed T_target_source")


def run_cli(spec: Any) -> Outcome:
    from pcr_tta.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        argv = build_argv(spec, root)
        out, err = io.StringIO(), io.StringIO()
        cwd = os.getcwd()
        status: dict[str, Any] = {}

        def run() -> int:
            os.chdir(tmp)
            try:
                with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    try:
                        return main(argv)
                    except SystemExit as exc:  # argparse's (and the CLI's) way to fail; judged below
                        status["exit"] = exc.code
                        return exc.code  # type: ignore[return-value]
                    except Exception as exc:  # noqa: BLE001 - anything escaping main is a traceback for the user
                        status["escaped"] = exc
                        return None
            finally:
                os.chdir(cwd)

        def check_result(code: Any) -> str | None:
            stderr = err.getvalue()
            if "escaped" in status:
                exc = status["escaped"]
                frame = traceback.extract_tb(exc.__traceback__)[-1]
                return (f"{type(exc).__name__} escaped main (a traceback for the user), raised at "
                        f"{Path(frame.filename).name}:{frame.lineno}: {' '.join(str(exc).split())[:200]}")
            if "Traceback (most recent call last)" in stderr:
                return f"a traceback on stderr: {stderr[-300:]}"
            if "exit" in status and code not in (0, None):
                if isinstance(code, str):  # sys.exit("message"): status 1, the message printed by Python
                    return None if code.strip() and "\n" not in code.strip() else f"SystemExit({code!r})"
                lines = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("usage:")
                         and not ln.startswith(" ")]
                if not lines:
                    return f"exit status {code} without a message on stderr"
                if isinstance(spec, dict) and spec.get("data") == "folder_one_bad" and "source.npy" in stderr:
                    return f"one unreadable pair aborted the whole evaluation: {lines[-1][:200]}"
                return None
            if code not in (0, None):  # returned, not raised: the same rule, a one-line reason on stderr
                lines = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith(" ")]
                return None if lines else f"main returned {code!r} without a message"
            if isinstance(spec, dict) and spec["command"] == "register":
                return _register_output_problem(out.getvalue())
            if isinstance(spec, dict) and spec["command"] == "eval":
                missing = [n for n in ("scores.csv", "scores.json", "summary.txt", "recall_curves.png")
                           if not (Path(argv[argv.index("--out") + 1]) / n).is_file()]
                if missing:
                    return f"eval exited 0 without writing {missing}"
            return None

        outcome = classify(run, check_result=check_result)
        if outcome.kind == "ok" and "exit" in status and status["exit"] not in (0, None):
            outcome = Outcome("clear", f"exit {status['exit']}: {err.getvalue().strip().splitlines()[-1][:160]}")
        if outcome.kind == "leak":
            if "escaped main" in outcome.detail or "traceback" in outcome.detail:
                outcome.detail = outcome.detail.replace("silently wrong result: ", "")
            outcome.detail = f"pcr-tta {' '.join(Path(a).name if a.startswith(tmp) else a for a in argv)}: " \
                             f"{outcome.detail}"
        return outcome


@settings(FUZZ, max_examples=30)
@given(register_specs)
def test_cli_register(spec):
    """``pcr-tta register`` prints a finite rigid 4x4 or exits non-zero with a one-line message."""
    check(run_cli(spec))


@settings(FUZZ, max_examples=30)
@given(eval_specs)
def test_cli_eval(spec):
    """``pcr-tta eval`` writes its four outputs or exits non-zero with a one-line message."""
    check(run_cli(spec))


@settings(FUZZ, max_examples=10)
@given(misc_specs)
def test_cli_other_argv(spec):
    """Odd argv (no command, unknown command, --help) never escapes main with a traceback."""
    check(run_cli(spec))


ENTRY_POINTS = {
    "pcr_tta.cli.main register": ((register_specs,), run_cli, 30),
    "pcr_tta.cli.main eval": ((eval_specs,), run_cli, 30),
    "pcr_tta.cli.main (other argv)": ((misc_specs,), run_cli, 10),
}
