"""The examples' command lines: bad input ends in one clear line and exit status 2; real-size scans are capped.

The examples are scripts, not package modules: they are imported from ``examples/`` (``register_dhvr`` and
``register_pointdsc`` share ``register_dgr``'s pair reader) and their ``main(argv)`` is called in-process. Nothing
here trains or registers a full pair; those runs take minutes and are timed in ``docs/backbones-pointdsc.md``.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest
import torch

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCRIPTS = ["register_dgr", "register_dhvr", "register_pointdsc"]


@pytest.fixture
def load(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))

    def _load(name: str):
        return importlib.import_module(name)

    return _load


def run_main(module, argv: list[str], capsys) -> tuple[int, str, str]:
    """``(exit status, stdout, stderr)`` of ``module.main(argv)``, whether it returns or raises SystemExit."""
    try:
        rc = module.main(argv)
    except SystemExit as exit_:  # argparse errors
        rc = exit_.code
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc: int, err: str, *needles: str) -> None:
    assert rc == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]


def write_pair(folder: Path, *, source=True, target=True, gt=True, n=50) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    pts = np.random.default_rng(0).random((n, 3)).astype(np.float32)
    if source:
        np.save(folder / "source.npy", pts)
    if target:
        np.save(folder / "target.npy", pts)
    if gt:
        np.save(folder / "T_gt.npy", np.eye(4))
    return folder


# ------------------------------------------------------------------------------------------------ --pair
@pytest.mark.parametrize("script", SCRIPTS)
class TestBadPair:
    def test_missing_folder(self, script, load, capsys, tmp_path):
        missing = tmp_path / "no_such_pair"
        rc, out, err = run_main(load(script), ["--pair", str(missing)], capsys)
        assert_one_line_error(rc, err, "--pair", str(missing), "no such directory")
        assert "generated" not in out + err  # no silent fallback to a generated pair

    def test_folder_without_source(self, script, load, capsys, tmp_path):
        folder = write_pair(tmp_path / "pair", source=False)
        rc, _, err = run_main(load(script), ["--pair", str(folder)], capsys)
        assert_one_line_error(rc, err, "--pair", "no pair folder found", "source.<ext>")

    def test_folder_without_ground_truth(self, script, load, capsys, tmp_path):
        folder = write_pair(tmp_path / "pair", gt=False)
        rc, _, err = run_main(load(script), ["--pair", str(folder)], capsys)
        assert_one_line_error(rc, err, "--pair", "no T_gt.npy or T_gt.txt")

    def test_corrupt_cloud(self, script, load, capsys, tmp_path):
        folder = write_pair(tmp_path / "pair")
        (folder / "source.npy").write_bytes(b"\x93NUMPY garbage")
        rc, _, err = run_main(load(script), ["--pair", str(folder)], capsys)
        assert_one_line_error(rc, err, "--pair", "source.npy")

    def test_not_a_rigid_ground_truth(self, script, load, capsys, tmp_path):
        folder = write_pair(tmp_path / "pair")
        np.save(folder / "T_gt.npy", np.diag([2.0, 2.0, 2.0, 1.0]))  # a scaling, not a rotation
        rc, _, err = run_main(load(script), ["--pair", str(folder)], capsys)
        assert_one_line_error(rc, err, "--pair", "T_gt.npy", "orthonormal")

    def test_several_pairs(self, script, load, capsys, tmp_path):
        write_pair(tmp_path / "root" / "a")
        write_pair(tmp_path / "root" / "b")
        rc, _, err = run_main(load(script), ["--pair", str(tmp_path / "root")], capsys)
        assert_one_line_error(rc, err, "holds 2 pair folders")


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--voxel", "-0.1"], "--voxel"),
        (["--voxel", "nan"], "--voxel"),
        (["--voxel", "abc"], "--voxel"),
        (["--out", "missing_dir/x.png"], "--out"),
        (["--out", "x.jpg"], "--out"),
    ],
)
def test_bad_arguments_are_argparse_errors(script, argv, needle, load, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, _, err = run_main(load(script), argv, capsys)
    assert rc == 2 and needle in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--max-points", "2"], "--max-points"),
        (["--max-correspondences", "0"], "--max-correspondences"),
        (["--train-steps", "-1"], "--train-steps"),
        (["--steps", "2.5"], "--steps"),
        (["--threads", "0"], "--threads"),
        (["--generated", "--pair", "somewhere"], "exclude each other"),
    ],
)
def test_pointdsc_bad_arguments(argv, needle, load, capsys):
    rc, _, err = run_main(load("register_pointdsc"), argv, capsys)
    assert rc == 2 and needle in err


def test_dgr_without_pair_or_shared_data_says_it_generates(load, capsys, monkeypatch, tmp_path):
    dgr = load("register_dgr")
    monkeypatch.setattr(dgr, "DEFAULT_PAIR", tmp_path / "absent")
    src, tgt, T, what = dgr.load_pair(None, torch.Generator().manual_seed(0))
    assert what == "generated room corner" and src.shape[1] == 3 and T.shape == (4, 4)
    assert "using a generated pair" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- real-size clouds
def scan_like(n: int, seed: int = 0) -> torch.Tensor:
    """``n`` points on a 3 m room corner (three walls), ~1 cm apart at 300k points: a full-resolution fragment."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(n, 3, generator=g) * 3.0
    pts[torch.arange(n), torch.arange(n) % 3] = 0.0
    return pts


class TestPointDSCCapsRealScans:
    def test_large_cloud_is_voxelised_under_the_cap(self, load):
        example = load("register_pointdsc")
        src, tgt = scan_like(300_000), scan_like(250_000, seed=1)
        s, t, voxel = example.prepare_clouds(src, tgt, 3000, None, torch.Generator().manual_seed(0))
        assert voxel is not None and voxel > 0
        assert 1000 < s.shape[0] <= 3000 and 1000 < t.shape[0] <= 3000  # capped, but not to a handful
        # The smallest such voxel: 20 % finer would exceed the cap.
        fine = example.voxel_downsample(src, voxel / 1.2).shape[0]
        assert fine > 3000 or example.voxel_downsample(tgt, voxel / 1.2).shape[0] > 3000

    def test_explicit_voxel_still_capped(self, load):
        example = load("register_pointdsc")
        s, t, voxel = example.prepare_clouds(scan_like(50_000), scan_like(50_000, 1), 500, 0.01,
                                             torch.Generator().manual_seed(0))
        assert voxel == 0.01 and s.shape[0] == 500 and t.shape[0] == 500

    def test_small_clouds_untouched(self, load):
        example = load("register_pointdsc")
        src, tgt = scan_like(400), scan_like(380, 1)
        s, t, voxel = example.prepare_clouds(src, tgt, 3000, None, torch.Generator().manual_seed(0))
        assert voxel is None and s is src and t is tgt

    def test_model_caps_correspondences_and_bounds_descriptor_memory(self, load):
        example = load("register_pointdsc")
        g = torch.Generator().manual_seed(0)
        s, t, voxel = example.prepare_clouds(scan_like(100_000), scan_like(100_000, 1), 1500, None, g)
        model = example.build_model(voxel, voxel, 300, g).eval()
        with torch.no_grad():
            result = model(s, t)
        assert result.correspondences.shape[0] == 300
        assert torch.isfinite(result.transform).all()

    @pytest.mark.shared_data
    def test_full_resolution_3dmatch_pair(self, load, shared_data):
        example = load("register_pointdsc")
        folder = shared_data / "pairs" / "3dmatch_redkitchen" / "bin1_to_bin0"
        src, tgt, T_gt, _ = example.read_pair(folder)
        assert src.shape[0] > 200_000  # the scan that used to ask for 243 GB
        g = torch.Generator().manual_seed(0)
        s, t, voxel = example.prepare_clouds(src, tgt, 3000, None, g)
        assert s.shape[0] <= 3000 and t.shape[0] <= 3000
        assert 0.02 < voxel < 0.2  # a sensible indoor voxel, metres
        model = example.build_model(voxel, voxel, 300, g).eval()
        with torch.no_grad():
            result = model(s, t)
        assert result.correspondences.shape[0] == 300



def test_demo_quick_registers_with_the_shipped_model(load, capsys, tmp_path):
    from pcr_tta.zoo import available

    if "pointdsc-indoor" not in available():
        pytest.skip("no shipped weights")
    rc, out, _ = run_main(load("demo"), ["--quick", "--threads", "1", "--out", str(tmp_path)], capsys)
    assert rc == 0
    assert "pointdsc-indoor+tta" in out and "fpfh-ransac-1m" in out and "RR %" in out
    assert "pointdsc-outdoor-aux+tta" in out  # both domains adapt
    if "dhvr-indoor" in available():  # the second indoor head, on the same pairs
        assert "dhvr-indoor+tta" in out
    if "dgr-outdoor" in available():  # the DGR head on the outdoor encoder
        assert "dgr-outdoor+tta" in out
    if "dhvr-outdoor" in available():  # and the DHVR head
        assert "dhvr-outdoor+tta" in out
