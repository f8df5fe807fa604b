"""pcr-tta eval as a user runs it: crash-safe outputs, resumable through torn files, honest about changed options,
one-line errors, failed pairs recorded instead of aborting, and the settings published protocols need."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pcr_tta import cli
from pcr_tta.data.synthetic import make_pair
from pcr_tta.evaluation import PairScore

# FGR on two small synthetic objects: ~0.1 s a pair.
FGR = ["eval", "--method", "fgr", "--data", "object", "--pairs", "2", "--voxel-size", "0.005", "--no-progress"]


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def count_scoring(monkeypatch) -> list[str]:
    calls: list[str] = []
    real = cli.score_method
    monkeypatch.setattr(cli, "score_method", lambda label, fn, pairs, *a, **k: (
        calls.extend(p.name for p in pairs), real(label, fn, pairs, *a, **k))[1])
    return calls


def error_lines(err: str) -> list[str]:
    assert "Traceback" not in err
    return [line for line in err.splitlines() if "error:" in line]


def write_pair(folder: Path, seed: int, meta: dict | None = None) -> None:
    pair = make_pair("object", seed)
    folder.mkdir(parents=True)
    np.save(folder / "source.npy", pair.source.numpy())
    np.save(folder / "target.npy", pair.target.numpy())
    np.save(folder / "T_gt.npy", pair.T_target_source.numpy())
    if meta is not None:
        (folder / "meta.json").write_text(json.dumps(meta))


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("template") / "run"
    assert cli.main(FGR + ["--out", str(out)]) == 0
    return out


@pytest.fixture
def run(finished, tmp_path):
    """A copy of a finished two-pair FGR run, in tmp_path/run."""
    import shutil

    return Path(shutil.copytree(finished, tmp_path / "run"))


# ------------------------------------------------------------------------------------------------ resume


TAILS = {
    # what a crash (of an older version, another tool, a full disk) can leave after the last complete row
    "torn": lambda last: last[: len(last) // 2],
    "torn-at-a-field-boundary": lambda last: last.rstrip(b"\r\n").rsplit(b",", 1)[0],
    "blank-line-after": lambda last: last + b"\r\n",
    "nul-padded": lambda last: b"\x00" * 4096,
    "torn-then-nul": lambda last: last[:10] + b"\x00" * 100,
    "garbage": lambda last: b"\xff\xfe\x9c garbage; not a row\r\n",
}


class TestResumeThroughDamagedCsv:
    @pytest.mark.parametrize("kind", sorted(TAILS))
    def test_damaged_last_line_is_dropped_and_recomputed(self, run, kind, monkeypatch, capsys):
        path = run / "scores.csv"
        lines = path.read_bytes().splitlines(keepends=True)
        good, last = b"".join(lines[:-1]), lines[-1]
        path.write_bytes(good + TAILS[kind](last))
        capsys.readouterr()
        calls = count_scoring(monkeypatch)
        assert cli.main(FGR + ["--out", str(run)]) == 0
        err = capsys.readouterr().err
        assert "Traceback" not in err
        lost = kind != "blank-line-after"  # a blank line after a complete row loses nothing
        assert calls == (["object-1"] if lost else [])
        if lost:
            assert "dropped and its pair recomputed" in err and "scores.csv:3" in err
        # the file is whole again: strict reading accepts it and every pair is there once
        scores = cli.read_scores(path)
        assert sorted(s.pair for s in scores) == ["object-0", "object-1"]

    def test_empty_file_is_no_rows(self, run, monkeypatch):
        (run / "scores.csv").write_bytes(b"")
        calls = count_scoring(monkeypatch)
        assert cli.main(FGR + ["--out", str(run)]) == 0
        assert calls == ["object-0", "object-1"]
        assert len(cli.read_scores(run / "scores.csv")) == 2

    def test_read_scores_strict_names_file_and_line(self, run):
        path = run / "scores.csv"
        path.write_bytes(path.read_bytes() + b"fgr,object-9,obj")
        with pytest.raises(ValueError, match=r"scores\.csv:4: torn last line"):
            cli.read_scores(path)
        assert len(cli.read_scores(path, on_error="skip")) == 2

    def test_multi_line_text_is_written_as_one_line(self, tmp_path):
        path = tmp_path / "scores.csv"
        row = PairScore("m", "p  q", "s", 1.0, 0.1, True, 0.5,
                        extras={"tta_accepted": False, "tta_fallback": "a\nb,\u2028c"})
        cli._write_csv(path, [row])
        assert len(path.read_text().splitlines()) == 2
        (back,) = cli.read_scores(path)
        assert back.extras["tta_fallback"] == "a b, c" and back.pair == "p  q"

    def test_foreign_csv_is_never_overwritten(self, tmp_path, capsys):
        out = tmp_path / "o"
        out.mkdir()
        (out / "scores.csv").write_text("a,b\n1,2\n")
        with pytest.raises(SystemExit):
            cli.main(FGR + ["--out", str(out)])
        assert "not a pcr-tta scores CSV" in capsys.readouterr().err
        assert (out / "scores.csv").read_text() == "a,b\n1,2\n"


# ------------------------------------------------------------------------------------------------ options


class TestChangedOptions:
    def test_changed_voxel_size_refuses_with_the_difference(self, run, capsys):
        before = (run / "scores.csv").read_bytes()
        with pytest.raises(SystemExit) as info:
            cli.main(FGR[:-2] + ["0.01", "--no-progress", "--out", str(run)])
        assert info.value.code == 2
        (line,) = error_lines(capsys.readouterr().err)
        assert "'fgr' rows computed with other options: voxel_size=0.005 -> 0.01" in line and "--recompute" in line
        assert (run / "scores.csv").read_bytes() == before

    def test_recompute_replaces_the_rows(self, run, monkeypatch):
        calls = count_scoring(monkeypatch)
        assert cli.main(FGR[:-2] + ["0.01", "--no-progress", "--recompute", "--out", str(run)]) == 0
        assert calls == ["object-0", "object-1"]
        assert json.loads((run / "run.json").read_text())["settings"]["fgr"]["voxel_size"] == 0.01
        assert len(rows(run / "scores.csv")) == 2

    def test_same_options_resume_and_other_labels_are_kept(self, run, monkeypatch):
        calls = count_scoring(monkeypatch)
        assert cli.main(FGR + ["--out", str(run)]) == 0
        assert calls == []
        record = json.loads((run / "run.json").read_text())["settings"]["fgr"]
        assert record["method"] == "fgr" and record["seed"] == 0 and record["data"] == "synthetic:object"

    def test_rows_without_a_record_refuse(self, run, capsys):
        (run / "run.json").unlink()
        with pytest.raises(SystemExit):
            cli.main(FGR + ["--out", str(run)])
        assert "no record of the options" in capsys.readouterr().err

    def test_changed_seed_refuses(self, run, capsys):
        with pytest.raises(SystemExit):
            cli.main(FGR + ["--seed", "1", "--out", str(run)])
        assert "seed=0 -> 1" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ failures


class TestOneLineErrors:
    @pytest.mark.parametrize("case", ["checkpoint", "out-under-file", "empty-method", "threads", "confidence",
                                      "seed", "checkpoint-dir"])
    def test_bad_arguments(self, tmp_path, capsys, case):
        (tmp_path / "file").write_text("x")
        (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
        argv = {
            "checkpoint": ["eval", "--method", "reference", "--checkpoint", str(tmp_path / "garbage.pt"),
                           "--data", "object", "--pairs", "1", "--out", str(tmp_path / "o")],
            "out-under-file": FGR + ["--out", str(tmp_path / "file" / "run")],
            "empty-method": ["eval", "--method", ",", "--data", "object", "--out", str(tmp_path / "o")],
            "threads": FGR + ["--threads", "0", "--out", str(tmp_path / "o")],
            "confidence": FGR + ["--ransac-confidence", "1.5", "--out", str(tmp_path / "o")],
            "seed": FGR + ["--seed", "-1", "--out", str(tmp_path / "o")],
            "checkpoint-dir": ["eval", "--method", "reference", "--checkpoint", str(tmp_path), "--data", "object",
                               "--out", str(tmp_path / "o")],
        }[case]
        match = {"checkpoint": "cannot read checkpoint", "out-under-file": "cannot create --out",
                 "empty-method": "--method names no method", "threads": "--threads must be >= 1",
                 "confidence": "--ransac-confidence must be at most 1", "seed": "--seed must be >= 0",
                 "checkpoint-dir": "is not a file"}[case]
        with pytest.raises(SystemExit) as info:
            cli.main(argv)
        assert info.value.code == 2
        (line,) = error_lines(capsys.readouterr().err)
        assert match in line

    def test_out_that_is_a_file(self, tmp_path, capsys):
        (tmp_path / "file").write_text("x")
        with pytest.raises(SystemExit):
            cli.main(FGR + ["--out", str(tmp_path / "file")])
        assert "is a file" in error_lines(capsys.readouterr().err)[0]

    def test_png_into_missing_folder_fails_before_registering(self, tmp_path, capsys, monkeypatch):
        pair = make_pair("object", 0)
        np.save(tmp_path / "s.npy", pair.source.numpy())
        np.save(tmp_path / "t.npy", pair.target.numpy())
        monkeypatch.setattr(cli, "build_method", lambda *a, **k: pytest.fail("registered before checking --png"))
        with pytest.raises(SystemExit):
            cli.main(["register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), "--png",
                      str(tmp_path / "nope" / "x.png")])
        assert "does not exist" in error_lines(capsys.readouterr().err)[0]

    def test_unreadable_register_input(self, tmp_path, capsys):
        (tmp_path / "s.ply").write_bytes(b"ply\nformat ascii 1.0\n")
        np.save(tmp_path / "t.npy", np.zeros((5, 3), np.float32))
        with pytest.raises(SystemExit):
            cli.main(["register", str(tmp_path / "s.ply"), str(tmp_path / "t.npy")])
        assert "s.ply" in error_lines(capsys.readouterr().err)[0]

    def test_unexpected_exception_is_one_line_and_status_1(self, run, capsys, monkeypatch):
        monkeypatch.setattr(cli, "format_table", lambda *a: (_ for _ in ()).throw(RuntimeError("boom\nsecond")))
        assert cli.main(FGR + ["--out", str(run)]) == 1
        (line,) = error_lines(capsys.readouterr().err)
        assert "RuntimeError: boom second" in line and "PCR_TTA_TRACEBACK" in line


class TestFailedPairs:
    def test_unreadable_pair_is_recorded_and_the_rest_scored(self, tmp_path, capsys):
        write_pair(tmp_path / "d" / "a", 0)
        write_pair(tmp_path / "d" / "b", 1)
        (tmp_path / "d" / "a" / "source.npy").write_bytes(b"\x93NUMPY garbage")
        out = tmp_path / "o"
        assert cli.main(["eval", "--method", "fgr", "--data", str(tmp_path / "d"), "--voxel-size", "0.005",
                         "--no-progress", "--out", str(out)]) == 0
        got = {r["pair"]: r for r in rows(out / "scores.csv")}
        assert set(got) == {"d/a", "d/b"}
        assert "cannot read pair" in got["d/a"]["error"] and "source.npy" in got["d/a"]["error"]
        assert got["d/a"]["success"] == "False" and got["d/b"]["error"] == ""
        summary = json.loads((out / "scores.json").read_text())["summaries"][0]
        assert summary["failed"] == 1 and summary["pairs"] == 2
        assert "1 pair score(s) failed" in capsys.readouterr().err

    def test_failed_pairs_are_retried_on_resume(self, tmp_path, monkeypatch):
        write_pair(tmp_path / "d" / "a", 0)
        good = (tmp_path / "d" / "a" / "source.npy").read_bytes()
        (tmp_path / "d" / "a" / "source.npy").write_bytes(b"garbage")
        argv = ["eval", "--method", "fgr", "--data", str(tmp_path / "d"), "--voxel-size", "0.005",
                "--no-progress", "--out", str(tmp_path / "o")]
        assert cli.main(argv) == 1  # every pair failed: nothing was scored
        (tmp_path / "d" / "a" / "source.npy").write_bytes(good)
        calls = count_scoring(monkeypatch)
        assert cli.main(argv) == 0
        assert calls == ["d/a"] and rows(tmp_path / "o" / "scores.csv")[0]["error"] == ""

    def test_method_failure_on_a_pair_is_recorded(self, tmp_path):
        out = tmp_path / "o"
        assert cli.main(FGR[:-2] + ["2.0", "--no-progress", "--out", str(out)]) == 1  # 2 m voxels: < 3 points
        for r in rows(out / "scores.csv"):
            assert "after 2 m voxelisation" in r["error"] and r["rotation_error"] == "nan"


# ------------------------------------------------------------------------------------------------ crash safety


WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from pcr_tta import cli
    from pcr_tta.evaluation import PairScore

    def rows(tag, n):
        for i in range(n):
            if tag == "new" and i == n // 2:
                print("midway", flush=True)
                time.sleep(60)  # the parent kills us here, half way through the new file
            yield PairScore("fgr", f"{tag}-{i}", "s", 1.0, 0.01, True, 0.5)

    path = Path(sys.argv[1])
    cli._write_csv(path, rows("old", 300))
    print("old written", flush=True)
    cli._write_csv(path, rows("new", 300))
""")


class TestKillDuringSave:
    def test_sigkill_while_rewriting_the_csv_keeps_the_previous_file(self, tmp_path):
        path = tmp_path / "scores.csv"
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "old written"
            old = path.read_bytes()
            assert proc.stdout.readline().strip() == "midway"
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.kill()
            proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
        assert path.read_bytes() == old
        assert [s.pair for s in cli.read_scores(path)] == [f"old-{i}" for i in range(300)]
        leftovers = [p.name for p in tmp_path.iterdir() if p.name != "scores.csv"]
        assert len(leftovers) == 1 and leftovers[0].startswith(".scores.csv.")  # the kill did land mid-write

    def test_every_output_survives_a_failure_midway_through_its_write(self, run, monkeypatch):
        names = ["scores.csv", "scores.json", "summary.txt", "recall_curves.png", "run.json"]
        assert cli.main(FGR + ["--out", str(run)]) == 0  # scores.json records --out: rewrite it for this folder
        before = {n: (run / n).read_bytes() for n in names}
        real = cli.atomic_write
        failures: list[str] = []

        class HalfThenFail:
            def __init__(self, fh, name):
                self.fh, self.name = fh, name

            def write(self, data):
                self.fh.write(data[: len(data) // 2])
                failures.append(self.name)
                raise OSError(28, "No space left on device")

            def __getattr__(self, item):
                return getattr(self.fh, item)

        from contextlib import contextmanager

        @contextmanager
        def failing(path, mode="wb", **kw):
            with real(path, mode, **kw) as fh:
                yield HalfThenFail(fh, Path(path).name) if Path(path).name == target else fh

        monkeypatch.setattr(cli, "atomic_write", failing)
        for target in names:
            assert cli.main(FGR + ["--out", str(run)]) == 1
            for n in names:
                assert (run / n).read_bytes() == before[n], (target, n)
            assert sorted(p.name for p in run.iterdir()) == sorted(names)
        assert failures == names
        # a --recompute that dies rewriting the CSV must not leave the new options recorded over the old rows
        target = "scores.csv"
        assert cli.main(FGR + ["--seed", "1", "--recompute", "--out", str(run)]) == 1
        assert (run / "run.json").read_bytes() == before["run.json"]


# ------------------------------------------------------------------------------------------------ settings


class TestProtocolSettings:
    def test_thresholds_override_and_medians(self, run, capsys):
        capsys.readouterr()
        assert cli.main(FGR + ["--re-max", "1e-9", "--out", str(run)]) == 0
        printed = capsys.readouterr().out
        assert "RE med" in printed and "TE med" in printed
        summary = json.loads((run / "scores.json").read_text())["summaries"][0]
        assert summary["recall"] == 0.0  # success is recomputed from RE/TE under the new threshold
        assert cli.main(FGR + ["--re-max", "360", "--te-max", "100", "--out", str(run)]) == 0
        summary = json.loads((run / "scores.json").read_text())["summaries"][0]
        assert summary["recall"] == 1.0 and summary["median_re"] is not None

    def test_auto_preset_per_source_and_warning_when_forced(self, tmp_path, capsys, monkeypatch):
        write_pair(tmp_path / "d" / "lidar_scans" / "a", 0)
        write_pair(tmp_path / "d" / "mine" / "b", 1, meta={"preset": "outdoor"})
        write_pair(tmp_path / "d" / "3dmatch_sample" / "c", 2)
        built = []
        real = cli.build_method
        monkeypatch.setattr(cli, "build_method", lambda name, **k: built.append(k["preset"]) or real(name, **k))
        base = ["eval", "--method", "fgr", "--data", str(tmp_path / "d"), "--voxel-size", "0.005", "--no-progress"]
        assert cli.main(base + ["--out", str(tmp_path / "o")]) == 0
        got = {r["pair"]: r["preset"] for r in rows(tmp_path / "o" / "scores.csv")}
        assert got == {"lidar_scans/a": "outdoor", "mine/b": "outdoor", "3dmatch_sample/c": "indoor"}
        assert set(built) == {"indoor", "outdoor"}
        err = capsys.readouterr().err
        assert "preset outdoor for lidar_scans" in err and "meta 'preset'" in err
        assert cli.main(base + ["--preset", "indoor", "--out", str(tmp_path / "o2")]) == 0
        err = capsys.readouterr().err
        assert "--preset indoor applied to lidar_scans" in err and "--preset auto" in err
        assert {r["preset"] for r in rows(tmp_path / "o2" / "scores.csv")} == {"indoor"}

    def test_voxel_size_is_for_classical_methods_only(self, tmp_path, monkeypatch):
        built = {}
        real = cli.build_method
        monkeypatch.setattr(cli, "build_method", lambda name, **k: built.setdefault(name, k) and real(name, **k)
                            or real(name, **k))
        monkeypatch.setattr(cli, "_set_threads", lambda n: built.setdefault("threads", n))
        with pytest.warns(RuntimeWarning, match="UNTRAINED"):
            assert cli.main(["eval", "--method", "fgr,reference", "--data", "object-sparse", "--pairs", "1",
                             "--voxel-size", "0.2", "--no-progress", "--out", str(tmp_path / "o")]) in (0, 1)
        assert built["fgr"]["voxel_size"] == 0.2
        assert "voxel_size" not in built["reference"]
        assert built["threads"] == 1  # learned methods get a deliberate thread count, not torch's default

    def test_model_voxel_size_and_threads_reach_learned_methods(self, tmp_path, monkeypatch):
        built = {}
        monkeypatch.setattr(cli, "build_method", lambda name, **k: built.update(k) or (_ for _ in ()).throw(
            ValueError("stop here")))
        monkeypatch.setattr(cli, "_set_threads", lambda n: built.setdefault("threads", n))
        with pytest.raises(SystemExit):
            cli.main(["eval", "--method", "reference", "--data", "object", "--pairs", "1", "--threads", "3",
                      "--model-voxel-size", "0.01", "--no-progress", "--out", str(tmp_path / "o")])
        assert built["voxel_size"] == 0.01 and built["threads"] == 3

    def test_ransac_options_reach_the_method(self, tmp_path, monkeypatch):
        built = {}
        real = cli.build_method
        monkeypatch.setattr(cli, "build_method", lambda name, **k: built.update(k) or real(name, **k))
        assert cli.main(["eval", "--method", "fpfh-ransac", "--data", "object", "--pairs", "1", "--voxel-size",
                         "0.005", "--max-iterations", "500", "--ransac-confidence", "0.9",
                         "--ransac-distance-mult", "2.0", "--no-voxelize", "--no-progress",
                         "--out", str(tmp_path / "o")]) == 0
        assert built["confidence"] == 0.9 and built["ransac_distance_mult"] == 2.0 and built["voxelize"] is False
        record = json.loads((tmp_path / "o" / "run.json").read_text())["settings"]["fpfh-ransac"]
        assert record["ransac_confidence"] == 0.9 and record["no_voxelize"] is True


def test_kitti_download_layout_with_some_test_sequences(tmp_path, capsys, monkeypatch):
    """The official zip unpacks into dataset/{poses,sequences}; a partial download scores what is there."""
    monkeypatch.syspath_prepend(str(Path(__file__).parent / "data"))
    from test_kitti import make_sequence

    make_sequence(tmp_path / "kitti" / "dataset", seq=8, n_frames=24, spacing=1.0)
    out = tmp_path / "o"
    assert cli.main(["eval", "--method", "fgr", "--data", str(tmp_path / "kitti"), "--no-progress",
                     "--out", str(out)]) in (0, 1)
    err = capsys.readouterr().err
    assert "scoring test sequence(s) 08" in err and "error:" not in err
    got = rows(out / "scores.csv")
    assert got and all(r["pair"].startswith("08/") and r["preset"] == "outdoor" for r in got)
