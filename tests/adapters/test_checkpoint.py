"""Specification of adapters._checkpoint: digest check, safe loading, trusted configs, prefix stripping."""

from __future__ import annotations

import hashlib
import sys
from collections import OrderedDict

import pytest
import torch

from pcr_tta.adapters._checkpoint import CheckpointError, load_checkpoint, sha256sum, strip_prefix


def _state_dict() -> OrderedDict:
    g = torch.Generator().manual_seed(0)
    return OrderedDict(weight=torch.randn(4, 3, generator=g), bias=torch.randn(4, generator=g))


def _save_dgr_like(path, easydict_module):
    config = easydict_module.EasyDict({"conv1_kernel_size": 7, "model_n_out": 32, "voxel_size": 0.05})
    torch.save({"state_dict": _state_dict(), "epoch": 3, "config": config}, path)


class TestSha256sum:
    def test_matches_hashlib(self, tmp_path):
        f = tmp_path / "x.bin"
        f.write_bytes(b"pcr-tta" * 1000)
        assert sha256sum(f, chunk_size=7) == hashlib.sha256(b"pcr-tta" * 1000).hexdigest()


class TestLoadCheckpoint:
    def test_bare_state_dict(self, tmp_path):
        f = tmp_path / "model_best.pkl"
        sd = _state_dict()
        torch.save(sd, f)
        out = load_checkpoint(f)
        assert list(out) == ["weight", "bias"]
        assert torch.equal(out["weight"], sd["weight"])

    def test_correct_sha256_passes_wrong_one_fails(self, tmp_path):
        f = tmp_path / "m.pth"
        torch.save(_state_dict(), f)
        assert "bias" in load_checkpoint(f, sha256=sha256sum(f).upper())
        with pytest.raises(CheckpointError, match=r"sha256 mismatch for .*m\.pth"):
            load_checkpoint(f, sha256="0" * 64)

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nope.pth"):
            load_checkpoint(tmp_path / "nope.pth")

    @pytest.mark.parametrize("content", [b"this is not a checkpoint at all", b"\x80\x02garbage"])
    def test_corrupt_file_names_path(self, tmp_path, content):
        f = tmp_path / "broken.pth"
        f.write_bytes(content)
        with pytest.raises(CheckpointError, match=r"broken\.pth.*corrupt"):
            load_checkpoint(f, trusted=True)

    def test_truncated_zip_names_path(self, tmp_path):
        f = tmp_path / "cut.pth"
        torch.save(_state_dict(), f)
        f.write_bytes(f.read_bytes()[:200])
        with pytest.raises(CheckpointError, match=r"cut\.pth"):
            load_checkpoint(f)

    def test_pickled_config_untrusted_refused_with_hint(self, tmp_path, easydict_module):
        f = tmp_path / "dgr.pth"
        _save_dgr_like(f, easydict_module)
        with pytest.raises(CheckpointError, match=r"dgr\.pth.*trusted=True"):
            load_checkpoint(f)

    def test_pickled_config_trusted_becomes_plain_dict_without_the_class(self, tmp_path, easydict_module, monkeypatch):
        f = tmp_path / "dgr.pth"
        _save_dgr_like(f, easydict_module)
        # The user's environment has no easydict installed: the allow-list must not need it.
        monkeypatch.delitem(sys.modules, "easydict")
        monkeypatch.setattr(sys, "path", [])
        out = load_checkpoint(f, trusted=True)
        assert type(out["config"]) is dict
        assert out["config"] == {"conv1_kernel_size": 7, "model_n_out": 32, "voxel_size": 0.05}
        assert out["epoch"] == 3
        assert torch.equal(out["state_dict"]["bias"], _state_dict()["bias"])

    def test_numpy_scalar_metric_loads_trusted(self, tmp_path):
        import numpy as np

        f = tmp_path / "m.pth"
        torch.save({"state_dict": _state_dict(), "best_val": np.float64(0.93)}, f)
        out = load_checkpoint(f, trusted=True)
        assert float(out["best_val"]) == pytest.approx(0.93)

    def test_unknown_class_trusted_falls_back_with_warning(self, tmp_path):
        f = tmp_path / "odd.pth"
        torch.save({"state_dict": _state_dict(), "extra": _Opaque(5)}, f)
        with pytest.raises(CheckpointError, match="trusted=True"):
            load_checkpoint(f)
        with pytest.warns(UserWarning, match=r"odd\.pth.*_Opaque"):
            out = load_checkpoint(f, trusted=True)
        assert out["extra"].value == 5

    def test_configs_only_trust_loads_easydict_configs_but_never_runs_other_code(self, tmp_path, easydict_module):
        f = tmp_path / "dgr.pth"
        _save_dgr_like(f, easydict_module)
        out = load_checkpoint(f, trusted="configs")
        assert type(out["config"]) is dict and out["config"]["model_n_out"] == 32
        odd = tmp_path / "odd.pth"
        torch.save({"state_dict": _state_dict(), "extra": _Opaque(5)}, odd)
        with pytest.raises(CheckpointError, match=r"odd\.pth.*_Opaque.*trusted='configs'"):
            load_checkpoint(odd, trusted="configs")
        with pytest.raises(ValueError, match="trusted must be"):
            load_checkpoint(f, trusted="yes")

    def test_non_dict_top_level_rejected(self, tmp_path):
        f = tmp_path / "t.pth"
        torch.save(torch.zeros(3), f)
        with pytest.raises(CheckpointError, match="Tensor"):
            load_checkpoint(f)


class _Opaque:
    def __init__(self, value):
        self.value = value


class TestStripPrefix:
    def test_strips_lightning_prefix(self):
        sd = {"model.conv.weight": 1, "model.conv.bias": 2, "epoch_marker": 3}
        assert strip_prefix(sd, "model.") == {"conv.weight": 1, "conv.bias": 2, "epoch_marker": 3}
        assert strip_prefix(sd, "model.", drop_others=True) == {"conv.weight": 1, "conv.bias": 2}

    def test_only_leading_occurrence(self):
        assert strip_prefix({"a.model.x": 1}, "model.") == {"a.model.x": 1}

    def test_collision_and_bad_prefix(self):
        with pytest.raises(ValueError, match="two keys"):
            strip_prefix({"model.x": 1, "x": 2}, "model.")
        with pytest.raises(ValueError, match="non-empty"):
            strip_prefix({"x": 1}, "")
