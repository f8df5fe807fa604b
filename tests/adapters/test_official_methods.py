"""The registered ``dgr`` / ``dhvr`` methods: official checkpoint files through build_method and the CLI."""

from __future__ import annotations

import json

import pytest
import torch
from helpers import surface_pair

from pcr_tta import cli
from pcr_tta.backbones.dgr import DGRConfig
from pcr_tta.methods import available_methods, build_method


@pytest.fixture
def cheap_upstream(monkeypatch):
    """Upstream's settings with a small RANSAC budget (its 4M-iteration safeguard would dominate a unit test)."""
    original = DGRConfig.upstream.__func__

    def upstream(cls, **overrides):
        return original(cls, **{"ransac_max_iteration": 2000, "global_refine_max_iter": 50, **overrides})

    monkeypatch.setattr(DGRConfig, "upstream", classmethod(upstream))


def test_methods_are_registered():
    assert {"dgr", "dhvr"} <= set(available_methods())


def test_dgr_method_runs_an_official_file_plain_and_with_tta(tmp_path, official_dgr_file, cheap_upstream):
    path = tmp_path / "ResUNetBN2C-feat32-3dmatch-v0.05.pth"
    official_dgr_file(path)
    pair = surface_pair(seed=1, n=300)
    run = build_method("dgr", checkpoint=path)
    result = run(pair)
    assert result.transform.shape == (4, 4) and bool(torch.isfinite(result.transform).all())
    assert run.wrapper.model.model.config.icp_refine  # upstream's register: ICP always
    with pytest.warns(RuntimeWarning, match="no auxiliary heads"):
        adapted = build_method("dgr", checkpoint=path, tta=True, steps=1, lr=1e-4)
    assert adapted(pair).extras["tta"].finite


def test_dgr_method_errors(tmp_path, official_dgr_file):
    with pytest.raises(ValueError, match="needs a checkpoint"):
        build_method("dgr")
    path = tmp_path / "dgr.pth"
    official_dgr_file(path)
    with pytest.raises(ValueError, match="contradicts the checkpoint's 0.05"):
        build_method("dgr", checkpoint=path, voxel_size=0.3)


def test_dhvr_method_needs_the_fcgf_file_and_runs(tmp_path, official_dhvr_files):
    from pcr_tta.backbones.dhvr import DHVRConfig

    ckpt, fcgf, _, _ = official_dhvr_files(tmp_path)
    with pytest.raises(ValueError, match="fcgf_checkpoint"):
        build_method("dhvr", checkpoint=ckpt)
    run = build_method("dhvr", checkpoint=ckpt, fcgf_checkpoint=fcgf, config=DHVRConfig.upstream(num_trial=1000))
    result = run(surface_pair(seed=2, n=300))
    assert result.transform.shape == (4, 4) and result.extras["solver"] in ("hough", "procrustes_fallback")


def test_cli_eval_with_an_official_dgr_checkpoint(tmp_path, official_dgr_file, cheap_upstream):
    path = tmp_path / "dgr.pth"
    official_dgr_file(path)
    out = tmp_path / "out"
    assert cli.main(["eval", "--method", "dgr", "--checkpoint", str(path), "--data", "object", "--pairs", "1",
                     "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "scores.json").read_text())["summaries"][0]
    assert summary["method"] == "dgr" and summary["pairs"] == 1  # tiny random weights: recall is not the point


def test_cli_eval_dhvr_takes_the_fcgf_file_from_its_flag(tmp_path, official_dhvr_files, capsys):
    ckpt, fcgf, _, _ = official_dhvr_files(tmp_path)
    out = tmp_path / "out"
    base = ["eval", "--checkpoint", str(ckpt), "--data", "object", "--pairs", "1", "--no-progress"]
    assert cli.main([*base, "--method", "dhvr", "--fcgf-checkpoint", str(fcgf), "--out", str(out)]) == 0
    summary = json.loads((out / "scores.json").read_text())["summaries"][0]
    assert summary["method"] == "dhvr" and summary["pairs"] == 1
    with pytest.raises(SystemExit) as exc:
        cli.main([*base, "--method", "dgr", "--fcgf-checkpoint", str(fcgf), "--out", str(tmp_path / "o2")])
    assert exc.value.code != 0 and "dhvr" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main([*base, "--method", "dhvr", "--fcgf-checkpoint", str(tmp_path / "missing.pth"),
                  "--out", str(tmp_path / "o3")])
