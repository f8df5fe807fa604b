"""Specification of the pcr-tta command line (eval / register / demo)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from pcr_tta import cli
from pcr_tta.data.synthetic import make_pair

EVAL = ["eval", "--method", "fpfh-ransac", "--data", "object", "--pairs", "2", "--voxel-size", "0.005",
        "--max-iterations", "20000", "--no-progress"]


def rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


class TestEval:
    def test_writes_outputs_and_resumes(self, tmp_path, capsys, monkeypatch):
        out = tmp_path / "run"
        assert cli.main(EVAL + ["--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert "fpfh-ransac" in printed and "RR %" in printed
        first = rows(out / "scores.csv")
        assert [r["pair"] for r in first] == ["object-0", "object-1"]
        assert (out / "recall_curves.png").stat().st_size > 1000
        doc = json.loads((out / "scores.json").read_text())
        assert len(doc["pairs"]) == 2 and doc["summaries"][0]["method"] == "fpfh-ransac"

        calls = []
        real = cli.score_method
        monkeypatch.setattr(cli, "score_method", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
        assert cli.main(EVAL[:6] + ["3"] + EVAL[7:] + ["--out", str(out)]) == 0
        assert len(calls) == 1  # only the new pair object-2 is scored
        second = rows(out / "scores.csv")
        assert len(second) == 3 and second[:2] == first

    def test_workers_match_sequential(self, tmp_path):
        cli.main(EVAL + ["--out", str(tmp_path / "a")])
        cli.main(EVAL + ["--out", str(tmp_path / "b"), "--workers", "2"])
        a, b = rows(tmp_path / "a" / "scores.csv"), rows(tmp_path / "b" / "scores.csv")
        assert [r["rotation_error"] for r in a] == [r["rotation_error"] for r in b]

    def test_unknown_method(self, tmp_path, capsys):
        with pytest.raises(SystemExit):
            cli.main(["eval", "--method", "magic", "--data", "object", "--out", str(tmp_path)])
        assert "unknown method 'magic'" in capsys.readouterr().err

    def test_every_command_tunes_the_allocator_first(self, tmp_path, monkeypatch):
        calls = []
        monkeypatch.setattr(cli, "tune_malloc", lambda: calls.append(1) or True)
        with pytest.raises(SystemExit):
            cli.main(["eval", "--method", "magic", "--data", "object", "--out", str(tmp_path)])
        assert calls == [1]

    def test_unknown_domain_or_path(self, tmp_path, capsys):
        with pytest.raises(SystemExit):
            cli.main(["eval", "--method", "fgr", "--data", "no-such-domain", "--out", str(tmp_path)])
        assert "neither a synthetic domain" in capsys.readouterr().err

    def test_classical_with_tta_on(self, tmp_path, capsys):
        with pytest.raises(SystemExit):
            cli.main(["eval", "--method", "fgr", "--data", "object", "--tta", "on", "--out", str(tmp_path)])
        assert "nothing to adapt" in capsys.readouterr().err

    def test_folder_data(self, tmp_path, capsys):
        pair = make_pair("object", 3)
        folder = tmp_path / "pairs" / "mine" / "p0"
        folder.mkdir(parents=True)
        np.save(folder / "source.npy", pair.source.numpy())
        np.save(folder / "target.npy", pair.target.numpy())
        np.save(folder / "T_gt.npy", pair.T_target_source.numpy())
        assert cli.main(["eval", "--method", "fpfh-ransac-icp", "--data", str(tmp_path / "pairs"), "--voxel-size",
                         "0.005", "--max-iterations", "20000", "--no-progress", "--out", str(tmp_path / "o")]) == 0
        assert rows(tmp_path / "o" / "scores.csv")[0]["pair"] == "mine/p0"


class TestReadScores:
    def test_rejects_foreign_csv(self, tmp_path):
        path = tmp_path / "x.csv"
        path.write_text("a,b\n1,2\n")
        with pytest.raises(ValueError, match="missing columns"):
            cli.read_scores(path)


class TestRegister:
    def test_prints_transform(self, tmp_path, capsys):
        pair = make_pair("object", 0)
        np.save(tmp_path / "s.npy", pair.source.numpy())
        np.save(tmp_path / "t.npy", pair.target.numpy())
        png = tmp_path / "reg.png"
        assert cli.main(["register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), "--method", "fpfh-ransac-icp",
                         "--voxel-size", "0.005", "--png", str(png)]) == 0
        out = capsys.readouterr().out
        assert "into" in out and "frame" in out
        matrix = [line.split() for line in out.splitlines() if len(line.split()) == 4]
        T = torch.tensor([[float(v) for v in r] for r in matrix[:4]], dtype=torch.float64)
        assert T.shape == (4, 4) and torch.allclose(T[3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))
        assert torch.allclose(T[:3, 3], pair.T_target_source[:3, 3], atol=0.02)
        assert png.stat().st_size > 1000

    @pytest.mark.skipif(not __import__("pcr_tta.zoo").zoo.available(), reason="no shipped weights")
    def test_default_method_is_the_shipped_model_of_the_preset(self, tmp_path, capsys):
        pair = make_pair("indoor-rgbd", 0)
        np.save(tmp_path / "s.npy", pair.source.numpy())
        np.save(tmp_path / "t.npy", pair.target.numpy())
        assert cli.main(["register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy")]) == 0
        assert "(pointdsc-indoor)" in capsys.readouterr().out

    @pytest.mark.skipif(not __import__("pcr_tta.zoo").zoo.available(), reason="no shipped weights")
    def test_rotation_search_registers_a_source_turned_half_way_round(self, tmp_path, capsys):
        # A pair the shipped indoor model registers (RE 1.0 deg); turned by 180 deg about z it fails, and a ring
        # of 2 yaws holds the way back.
        pair = make_pair("indoor-rgbd", 2)
        c = pair.source.double().mean(0)
        R = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        turned = (pair.source.double() - c) @ R.T + c
        A = torch.eye(4, dtype=torch.float64)
        A[:3, :3], A[:3, 3] = R, c - R @ c
        T_gt = pair.T_target_source.double() @ torch.linalg.inv(A)
        np.save(tmp_path / "s.npy", turned.float().numpy())
        np.save(tmp_path / "t.npy", pair.target.numpy())
        errors = []
        for extra in ([], ["--rotation-search", "yaw:2"]):
            assert cli.main(["register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"),
                             "--method", "pointdsc-indoor", *extra]) == 0
            rows = [line.split() for line in capsys.readouterr().out.splitlines() if len(line.split()) == 4]
            T = torch.tensor([[float(v) for v in r] for r in rows[:4]], dtype=torch.float64)
            errors.append(float(__import__("pcr_tta").rotation_error(T, T_gt)))
        assert errors[0] > 15.0 and errors[1] < 15.0, errors

    def test_a_bad_rotation_search_spec_or_method_is_refused(self, tmp_path, capsys):
        pair = make_pair("object", 0)
        np.save(tmp_path / "s.npy", pair.source.numpy())
        np.save(tmp_path / "t.npy", pair.target.numpy())
        for method, spec, message in (("pointdsc-indoor", "yaw:0", "bad rotation search spec"),
                                      ("reference", "yaw:4", "shipped models and 'trained'")):
            with pytest.raises(SystemExit):
                cli.main(["register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), "--method", method,
                          "--rotation-search", spec])
            assert message in capsys.readouterr().err

    def test_missing_file(self, tmp_path, capsys):
        with pytest.raises(SystemExit):
            cli.main(["register", str(tmp_path / "nope.npy"), str(tmp_path / "nope2.npy")])
        assert "no such file" in capsys.readouterr().err

    def test_a_folder_is_named_as_a_folder(self, tmp_path, capsys):
        with pytest.raises(SystemExit):
            cli.main(["register", str(tmp_path), str(tmp_path / "t.npy")])
        assert "is a folder, not a point cloud file" in capsys.readouterr().err

    def test_two_kitti_bin_files_take_the_outdoor_preset_unless_told_otherwise(self, tmp_path, capsys):
        pair = make_pair("object", 0)
        for name, cloud in (("s.bin", pair.source), ("t.bin", pair.target)):
            rows = np.concatenate([cloud.numpy() * 100, np.zeros((len(cloud), 1), np.float32)], 1)
            rows.astype("<f4").tofile(tmp_path / name)
        files = [str(tmp_path / "s.bin"), str(tmp_path / "t.bin")]
        assert cli._preset_of_files(files) == "outdoor"
        assert "using --preset outdoor" in capsys.readouterr().err
        assert cli._preset_of_files([files[0], str(tmp_path / "t.ply")]) == "indoor"
        assert capsys.readouterr().err == ""
        seen = []
        real = cli._one_method
        cli_args = ["register", *files, "--method", "fgr"]
        try:
            cli._one_method = lambda args: (seen.append(args.preset), real(args))[1]
            assert cli.main(cli_args) == 0 and cli.main([*cli_args, "--preset", "indoor"]) == 0
        finally:
            cli._one_method = real
        assert seen == ["outdoor", "indoor"]

    def test_classical_methods_with_tta_name_the_flag_to_drop(self, tmp_path, capsys):
        pair = make_pair("object", 0)
        np.save(tmp_path / "s.npy", pair.source.numpy())
        np.save(tmp_path / "t.npy", pair.target.numpy())
        with pytest.raises(SystemExit):
            cli.main(["register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), "--method", "fgr", "--tta"])
        assert "drop --tta" in capsys.readouterr().err

    @pytest.mark.skipif(not __import__("pcr_tta.zoo").zoo.available(), reason="no shipped weights")
    def test_shipped_models_refuse_another_voxel_and_say_when_tta_does_nothing(self, tmp_path, capsys):
        pair = make_pair("outdoor-lidar", 0)
        np.save(tmp_path / "s.npy", pair.source[::4].numpy())
        np.save(tmp_path / "t.npy", pair.target[::4].numpy())
        args = ["register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), "--preset", "outdoor"]
        with pytest.raises(SystemExit):
            cli.main([*args, "--model-voxel-size", "0.1"])
        assert "does not apply to the shipped model 'pointdsc-outdoor': it was trained at 0.3 m" in \
            capsys.readouterr().err
        assert cli.main([*args, "--tta"]) == 0
        captured = capsys.readouterr()
        assert "takes no adaptation steps" in captured.err and "(pointdsc-outdoor)" in captured.out

    @pytest.mark.skipif(not __import__("pcr_tta.zoo").zoo.available(), reason="no shipped weights")
    def test_every_shipped_model_is_a_register_method(self):
        from pcr_tta.zoo import SHIPPED_MODELS

        parser = cli.build_parser()
        for name in SHIPPED_MODELS:
            assert name in cli.available_methods()
            assert parser.parse_args(["register", "a.npy", "b.npy", "--method", name]).method == name


class TestDemo:
    def test_mentions_make_demo(self, capsys):
        assert cli.main(["demo"]) == 0
        assert "make demo" in capsys.readouterr().out
