"""Contract tests for pcr_tta.adapters.dhvr.DHVRAdapter (fake objects following DHVR's official interface; no ME)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from helpers import CoordEncoder, seeded
from pcr_tta.adapters._checkpoint import CheckpointError
from pcr_tta.adapters.dhvr import DHVRAdapter
from torch import nn

from pcr_tta.backbones.dhvr import DHVRConfig, DHVRModel, DHVRSparseRefiner, HoughRefiner

HAS_ME = importlib.util.find_spec("MinkowskiEngine") is not None






class FakeFCGFExtractor:
    """DHVR's feature.FCGF-like wrapper: extract_feature voxelises itself and returns rows in its own order."""

    def __init__(self, voxel_size=0.05):
        self.voxel_size = voxel_size
        self.model = nn.Linear(3, 4)  # the wrapped network, as DHVR's FCGF keeps it in .model

    def extract_feature(self, xyz, coords=None, feats=None):
        xyz = np.asarray(xyz)
        _, first = np.unique(np.floor(xyz / self.voxel_size), axis=0, return_index=True)
        down = xyz[first][::-1].copy()  # a different row order than the caller's
        with torch.no_grad():
            F = torch.as_tensor(down, dtype=torch.float32) * 10.0
        return F, down


class FakeMinkowskiRefiner(nn.Module):
    def forward(self, x):  # pragma: no cover
        raise AssertionError("must not be called without a SparseTensor")


FakeMinkowskiRefiner.__module__ = "MinkowskiEngine.MinkowskiNetwork"


class FakeDHVR:
    """Follows the official interface: feature_extractor, refine_model, register(pcd0, pcd1)."""

    def __init__(self, feature_extractor, refine_model, voxel_size=0.05, num_trial=3000):
        self.feature_extractor, self.refine_model = feature_extractor, refine_model
        self.voxel_size, self.num_trial, self.r_binsize, self.t_binsize = voxel_size, num_trial, 0.04, 0.03
        self.calls = 0

    def register(self, pcd0, pcd1, coord0=None, coord1=None, feat0=None, feat1=None):
        self.calls += 1
        return torch.eye(4), 0.01  # what DHVR's training module expects (T, time)


def cloud(n=250, seed=0):
    return torch.rand(n, 3, generator=torch.Generator().manual_seed(seed))


class TestDHVRAdapterNative:
    def test_delegates(self):
        model = DHVRModel(CoordEncoder(), seeded(HoughRefiner), config=DHVRConfig(num_trial=2000))
        adapter = DHVRAdapter(model)
        src = cloud()
        assert torch.equal(adapter(src, src.clone()).transform, model(src, src.clone()).transform)
        assert adapter.parameter_groups()["shared"] == ["model.encoder.scale"]
        mods = adapter.adaptable_modules()
        assert mods["encoder"] is model.encoder and mods["refiner"] is model.refiner
        assert adapter.differentiable_rejection is False  # pseudo logits: TTA leaves the reject-only tasks out

    def test_rejects_other_objects(self):
        with pytest.raises(TypeError, match="official DHVR interface"):
            DHVRAdapter(object())


class TestDHVRAdapterOfficial:
    def test_extract_feature_rows_mapped_back(self):
        official = FakeDHVR(FakeFCGFExtractor(), seeded(HoughRefiner))
        adapter = DHVRAdapter(official)
        pts = adapter.preprocess(cloud())
        feats = adapter.encode(pts)
        assert torch.allclose(feats, pts * 10.0, atol=1e-5)  # row i describes pts[i] despite the reordering
        assert adapter.adaptable_modules()["encoder"] is official.feature_extractor.model

    def test_reads_config_from_object_and_registers(self):
        official = FakeDHVR(FakeFCGFExtractor(), seeded(HoughRefiner))
        adapter = DHVRAdapter(official)
        assert adapter.model.config.num_trial == 3000 and adapter.model.config.r_binsize == 0.04
        src = cloud()
        res = adapter(src, src.clone())
        assert res.extras["solver"] == "hough" and official.calls == 0
        assert adapter.adaptable_modules()["refiner"] is official.refine_model

    def test_official_register_accepts_tuple(self):
        official = FakeDHVR(FakeFCGFExtractor(), HoughRefiner())
        T = DHVRAdapter(official).official_register(np.zeros((4, 3)), np.zeros((4, 3)))
        assert T.dtype == torch.float64 and torch.equal(T, torch.eye(4, dtype=torch.float64)) and official.calls == 1

    def test_voxel_mismatch_is_reported(self):
        adapter = DHVRAdapter(FakeDHVR(FakeFCGFExtractor(voxel_size=0.2), HoughRefiner()), voxel_size=0.05)
        with pytest.raises(ValueError, match="dropped"):
            adapter.encode(adapter.preprocess(cloud()))

    def test_bad_parts(self):
        with pytest.raises(TypeError, match="feature_extractor"):
            DHVRAdapter(FakeDHVR(object(), HoughRefiner()))
        with pytest.raises(TypeError, match="refine_model"):
            DHVRAdapter(FakeDHVR(FakeFCGFExtractor(), lambda c, n: n))

    @pytest.mark.skipif(HAS_ME, reason="MinkowskiEngine is installed")
    def test_minkowski_refiner_needs_me_only_when_called(self):
        adapter = DHVRAdapter(FakeDHVR(CoordEncoder(), FakeMinkowskiRefiner()))
        src = cloud()
        assert adapter.encode(adapter.preprocess(src)).shape[1] == 3
        with pytest.raises(ImportError, match="MinkowskiEngine is not installed.*refiner"):
            adapter(src, src.clone())


class TestDHVRAdapterFromCheckpoint:
    def test_lightning_round_trip(self, tmp_path):
        refiner = seeded(lambda: HoughRefiner(channels=8, num_layers=3))
        nn.init.normal_(refiner.head.weight)
        adapter = DHVRAdapter(DHVRModel(CoordEncoder(), refiner))
        ckpt = adapter.checkpoint_dict()
        assert all(k.startswith("model.") for k in ckpt["state_dict"])
        path = tmp_path / "dhvr.ckpt"
        torch.save(ckpt, path)
        loaded = DHVRAdapter.from_checkpoint(path, encoder=CoordEncoder(), config=DHVRConfig(num_trial=500))
        coords = torch.randint(0, 4, (20, 6), generator=torch.Generator().manual_seed(0))
        counts = torch.arange(1.0, 21.0)
        refiner.eval()
        loaded.eval()
        assert torch.allclose(loaded.model.refiner(coords, counts), refiner(coords, counts), atol=1e-6)

    def test_needs_encoder(self, tmp_path):
        with pytest.raises(ValueError, match="encoder=.*fcgf_checkpoint="):
            DHVRAdapter.from_checkpoint(tmp_path / "x.ckpt")

    def test_corrupt_official_refiner_refused(self, tmp_path):
        path = tmp_path / "official.ckpt"
        torch.save({"state_dict": {"model.conv1.kernel": torch.zeros(729, 1, 32)}}, path)
        with pytest.raises(CheckpointError, match="not DHVR's SimpleNetBN: missing or malformed 'conv2.kernel'"):
            DHVRAdapter.from_checkpoint(path, encoder=CoordEncoder())

    def test_no_model_prefix(self, tmp_path):
        path = tmp_path / "plain.ckpt"
        torch.save({"state_dict": {"stem.weight": torch.zeros(8, 9)}}, path)
        with pytest.raises(CheckpointError, match="model."):
            DHVRAdapter.from_checkpoint(path, encoder=CoordEncoder())


# ------------------------------------------------------------------------------------------- official files
class TestOfficialDHVRCheckpoint:
    def test_loads_strictly_with_upstream_settings_and_registers(self, tmp_path, official_dhvr_files):
        ckpt, fcgf_file, refiner, fcgf = official_dhvr_files(tmp_path)
        adapter = DHVRAdapter.from_checkpoint(ckpt, fcgf_checkpoint=fcgf_file, trusted=True)
        assert adapter.model.config == DHVRConfig.upstream()
        loaded = adapter.model.refiner
        assert isinstance(loaded, DHVRSparseRefiner)
        for name, value in refiner.state_dict().items():
            assert torch.equal(loaded.state_dict()[name], value), name
        for name, value in fcgf.state_dict().items():
            assert torch.equal(adapter.model.encoder.net.state_dict()[name], value), name

        fast = DHVRAdapter.from_checkpoint(ckpt, fcgf_checkpoint=fcgf_file, trusted=True,
                                           config=DHVRConfig.upstream(num_trial=2000))
        fast.eval()
        src = cloud(300)
        with torch.no_grad():
            res = fast(src, src.clone())
            votes = res.extras["votes"]
            torch.testing.assert_close(res.extras["bin_logits"], refiner.eval()(votes.coords, votes.counts))
        assert torch.equal(res.transform, res.extras["peak_transform"])

    def test_fcgf_file_needs_trust_for_its_easydict(self, tmp_path, official_dhvr_files):
        ckpt, fcgf_file, _, _ = official_dhvr_files(tmp_path)
        with pytest.raises(CheckpointError, match="trusted=True"):
            DHVRAdapter.from_checkpoint(ckpt, fcgf_checkpoint=fcgf_file)

    def test_wrong_shape_is_refused(self, tmp_path, official_dhvr_files):
        ckpt, _, _, _ = official_dhvr_files(tmp_path)
        data = torch.load(ckpt, weights_only=False)
        data["state_dict"]["model.norm2_tr.bn.weight"] = torch.ones(5)
        torch.save(data, ckpt)
        with pytest.raises(CheckpointError, match=r"wrong shapes \['norm2_tr.bn.weight: \(5,\) != \(4,\)'\]"):
            DHVRAdapter.from_checkpoint(ckpt, encoder=CoordEncoder())

    def test_checkpoint_dict_round_trips(self, tmp_path, official_dhvr_files):
        ckpt, _, refiner, _ = official_dhvr_files(tmp_path)
        adapter = DHVRAdapter.from_checkpoint(ckpt, encoder=CoordEncoder())
        out = tmp_path / "again.ckpt"
        torch.save(adapter.checkpoint_dict(), out)
        again = DHVRAdapter.from_checkpoint(out, encoder=CoordEncoder())
        for (n, a), b in zip(refiner.state_dict().items(), again.model.refiner.state_dict().values()):
            assert torch.equal(a, b), n
