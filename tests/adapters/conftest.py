"""Fixtures shared by the adapter tests."""

from __future__ import annotations

import sys
import types

import pytest
import torch
from helpers import seeded


class _FakeEasyDict(dict):
    """Mimics easydict.EasyDict: items mirrored as attributes (so pickling carries a __dict__ state too)."""

    def __init__(self, d=None):
        super().__init__()
        for k, v in (d or {}).items():
            setattr(self, k, v)

    def __setattr__(self, name, value):
        super().__setattr__(name, value)
        super().__setitem__(name, value)


@pytest.fixture
def easydict_module(monkeypatch):
    """Registers _FakeEasyDict as ``easydict.EasyDict`` while saving, as DGR/FCGF checkpoints reference it."""
    mod = types.ModuleType("easydict")
    _FakeEasyDict.__module__ = "easydict"
    _FakeEasyDict.__qualname__ = "EasyDict"
    mod.EasyDict = _FakeEasyDict
    monkeypatch.setitem(sys.modules, "easydict", mod)
    yield mod


TINY_INLIER = dict(channels=(4, 4, 8, 8), tr_channels=(4, 4, 4, 8))


@pytest.fixture
def official_dgr_file(easydict_module):
    """``make(path, **config_overrides) -> (fcgf, inlier)`` writes a file in the layout of DGR's released
    checkpoints (tiny widths, official key names and kernel layouts): FCGF ``state_dict``, 6-D
    ``state_dict_inlier``, optimizer/scheduler states and a pickled EasyDict config."""
    from pcr_tta.backbones.dgr import DGRSparseInlierNet
    from pcr_tta.backbones.fcgf import FCGFConfig, ResUNetBN2C

    def make(path, **config_overrides):
        fcgf = seeded(lambda: ResUNetBN2C.from_config(FCGFConfig.tiny(0.05)))
        inlier = seeded(lambda: DGRSparseInlierNet(**TINY_INLIER), seed=1)
        values = dict(
            voxel_size=0.05, feat_model="ResUNetBN2C", feat_model_n_out=8, feat_conv1_kernel_size=3,
            normalize_feature=True, inlier_model="ResUNetBN2C", inlier_feature_type="ones",
            inlier_conv1_kernel_size=3, bn_momentum=0.05, nn_max_n=250, clip_weight_thresh=0.05,
        )
        config = easydict_module.EasyDict({**values, **config_overrides})
        torch.save({"epoch": 100, "state_dict": fcgf.state_dict(), "state_dict_inlier": inlier.official_state_dict(),
                    "optimizer": {"state": {}, "param_groups": []}, "scheduler": {"last_epoch": 100},
                    "config": config, "best_val": 0.91, "best_val_epoch": 87, "best_val_metric": "succ_rate"}, path)
        return fcgf, inlier

    return make


TINY_REFINER = dict(channels=(4, 4, 8), tr_channels=(4, 4, 4))


@pytest.fixture
def official_dhvr_files(easydict_module):
    """``make(directory) -> (lightning_ckpt, fcgf_file, refiner, fcgf)`` writes DHVR's released layout (tiny
    widths, official names): a PyTorch Lightning checkpoint whose ``state_dict`` holds the ``model.``-prefixed
    SimpleNetBN refiner, and the FCGF file it is used with (legacy EasyDict config keys)."""
    from pcr_tta.backbones.dhvr import DHVRSparseRefiner
    from pcr_tta.backbones.fcgf import FCGFConfig, ResUNetBN2C

    def make(directory):
        refiner = seeded(lambda: DHVRSparseRefiner(**TINY_REFINER))
        fcgf = seeded(lambda: ResUNetBN2C.from_config(FCGFConfig.tiny(0.05)), seed=1)
        ckpt_path, fcgf_path = directory / "dhvr_3dmatch.ckpt", directory / "fcgf_3dmatch_50.pth"
        torch.save({
            "epoch": 9, "global_step": 12345, "pytorch-lightning_version": "1.4.9",
            "state_dict": {f"model.{k}": v for k, v in refiner.state_dict().items()},
            "callbacks": {}, "optimizer_states": [{"state": {}, "param_groups": []}],
            "lr_schedulers": [{"last_epoch": 9}],
        }, ckpt_path)
        config = easydict_module.EasyDict({"model": "ResUNetBN2C", "model_n_out": 8, "conv1_kernel_size": 3,
                                           "normalize_feature": True, "voxel_size": 0.05})
        torch.save({"epoch": 50, "state_dict": fcgf.state_dict(), "config": config}, fcgf_path)
        return ckpt_path, fcgf_path, refiner, fcgf

    return make
