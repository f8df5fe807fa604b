"""Contract tests for pcr_tta.adapters.dgr.DGRAdapter (fake objects following DGR's official interface; no ME)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pytest
import torch
from helpers import seeded
from pcr_tta.adapters._checkpoint import CheckpointError
from pcr_tta.adapters.dgr import DGRAdapter, is_minkowski_module
from torch import nn

from pcr_tta.backbones.dgr import DGRConfig, DGRInlierNet, DGRModel, DGRSparseInlierNet
from pcr_tta.geometry import apply_transform, random_transform

HAS_ME = importlib.util.find_spec("MinkowskiEngine") is not None




class PointMLP(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(3, 8)

    def forward(self, x):
        return self.lin(x)


class FakeMinkowskiNet(nn.Module):
    """Stands in for a MinkowskiEngine network (its class is reported as living in MinkowskiEngine)."""

    def forward(self, x):  # pragma: no cover - never reached without ME
        raise AssertionError("must not be called with a non-SparseTensor")


FakeMinkowskiNet.__module__ = "MinkowskiEngine.MinkowskiNetwork"


class FakeDeepGlobalRegistration:
    """Follows the official interface: plain object with fcgf_model, inlier_model, voxel_size, register."""

    def __init__(self, fcgf_model, inlier_model, voxel_size=0.05):
        self.fcgf_model, self.inlier_model, self.voxel_size = fcgf_model, inlier_model, voxel_size
        self.calls = 0

    def register(self, xyz0, xyz1, inlier_thr=0.0):
        self.calls += 1
        T = np.eye(4)
        T[:3, 3] = np.asarray(xyz1).mean(0) - np.asarray(xyz0).mean(0)
        return T


def pair(n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(n, 3, generator=g)
    T = random_transform(g, max_angle_deg=20, max_translation=0.2)
    return src, apply_transform(T, src), T


class TestDGRAdapterNative:
    def test_delegates_to_native_model(self):
        model = seeded(lambda: DGRModel(PointMLP(), config=DGRConfig(min_weight_sum=0)))
        adapter = DGRAdapter(model)
        src, tgt, T = pair()
        a, b = adapter(src, tgt), model(src, tgt)
        assert torch.allclose(a.transform, b.transform) and torch.equal(a.correspondences, b.correspondences)
        assert adapter.inlier_threshold == pytest.approx(0.2) and adapter.voxel_size == 0.05
        loss = adapter.primary_loss(src, tgt, a, T.double())
        assert torch.isfinite(loss)

    def test_parameter_groups_and_adaptable_modules(self):
        model = DGRModel(PointMLP())
        adapter = DGRAdapter(model)
        groups = adapter.parameter_groups()
        assert groups["shared"] == ["model.encoder.lin.weight", "model.encoder.lin.bias"]
        assert all(n.startswith("model.inlier_net.") for n in groups["primary"])
        mods = adapter.adaptable_modules()
        assert mods["encoder"] is model.encoder and mods["inlier"] is model.inlier_net

    def test_rewrapping_unwraps(self):
        model = DGRModel(PointMLP())
        assert DGRAdapter(DGRAdapter(model)).model is model

    def test_rejects_other_objects(self):
        with pytest.raises(TypeError, match="DeepGlobalRegistration interface"):
            DGRAdapter(object())


class TestDGRAdapterOfficial:
    def test_runs_protocol_on_official_networks(self):
        fcgf, inlier = PointMLP(), DGRInlierNet(channels=8, num_layers=1)
        official = FakeDeepGlobalRegistration(fcgf, inlier, voxel_size=0.05)
        adapter = DGRAdapter(official, config=DGRConfig(min_weight_sum=0))
        src, tgt, _ = pair()
        res = adapter(src, tgt)
        assert res.transform.shape == (4, 4) and res.inlier_logits.shape[0] == res.correspondences.shape[0]
        mods = adapter.adaptable_modules()
        assert mods["encoder"] is fcgf and mods["inlier"] is inlier  # adapted in place
        assert official.calls == 0  # the official register is opt-in

    def test_official_register(self):
        official = FakeDeepGlobalRegistration(PointMLP(), DGRInlierNet())
        T = DGRAdapter(official).official_register(np.zeros((5, 3)), np.ones((5, 3)))
        assert T.dtype == torch.float64 and T.shape == (4, 4) and torch.allclose(T[:3, 3], torch.ones(3, dtype=torch.float64))
        assert official.calls == 1

    def test_voxel_size_override(self):
        official = FakeDeepGlobalRegistration(PointMLP(), DGRInlierNet(), voxel_size=0.3)
        assert DGRAdapter(official).voxel_size == 0.3
        assert DGRAdapter(official, voxel_size=0.1).voxel_size == 0.1

    def test_non_module_networks_rejected(self):
        with pytest.raises(TypeError, match="fcgf_model"):
            DGRAdapter(FakeDeepGlobalRegistration(lambda x: x, DGRInlierNet()))

    def test_detects_minkowski_modules(self):
        assert is_minkowski_module(FakeMinkowskiNet()) and not is_minkowski_module(PointMLP())

    @pytest.mark.skipif(HAS_ME, reason="MinkowskiEngine is installed")
    def test_minkowski_inlier_net_needs_me_only_when_called(self):
        adapter = DGRAdapter(FakeDeepGlobalRegistration(PointMLP(), FakeMinkowskiNet()), config=DGRConfig(min_weight_sum=0))
        src, tgt, _ = pair()
        feats = adapter.encode(adapter.preprocess(src))  # the plain FCGF stand-in works without ME
        assert feats.shape[1] == 8
        with pytest.raises(ImportError, match="MinkowskiEngine is not installed.*inlier ConvNet"):
            adapter(src, tgt)

    @pytest.mark.skipif(HAS_ME, reason="MinkowskiEngine is installed")
    def test_minkowski_fcgf_error_names_fcgf(self):
        adapter = DGRAdapter(FakeDeepGlobalRegistration(FakeMinkowskiNet(), DGRInlierNet()))
        with pytest.raises(ImportError, match="FCGF model"):
            adapter.encode(torch.rand(10, 3))

    def test_import_does_not_load_minkowski_or_faiss(self):
        code = "import pcr_tta.adapters.dgr, sys; print('MinkowskiEngine' in sys.modules, 'faiss' in sys.modules)"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        assert out.stdout.strip() == "False False"


class TestDGRAdapterFromCheckpoint:
    def test_round_trip_with_native_fcgf(self, tmp_path):
        from pcr_tta.backbones.fcgf import FCGFConfig, FCGFEncoder

        model = seeded(lambda: DGRModel(FCGFEncoder(FCGFConfig.tiny(0.05)), DGRInlierNet(channels=8, num_layers=2, k=6),
                                        voxel_size=0.05, config=DGRConfig(min_weight_sum=0)))
        path = tmp_path / "dgr.pth"
        torch.save(DGRAdapter(model).checkpoint_dict(), path)
        loaded = DGRAdapter.from_checkpoint(path, config=DGRConfig(min_weight_sum=0))
        model.eval()
        loaded.eval()
        src, tgt, _ = pair(300)
        a, b = model(src, tgt), loaded(src, tgt)
        assert torch.allclose(a.inlier_logits, b.inlier_logits, atol=1e-5)
        assert loaded.model.inlier_net.k == 6

    def test_corrupt_official_inlier_weights_are_refused(self, tmp_path):
        path = tmp_path / "official.pth"
        torch.save({"state_dict": {}, "state_dict_inlier": {"conv1.kernel": torch.zeros(729, 1, 32)},
                    "config": {"voxel_size": 0.05}}, path)
        with pytest.raises(CheckpointError, match="not DGR's 6-D ResUNetBN2C.*missing or malformed 'conv2.kernel'"):
            DGRAdapter.from_checkpoint(path)

    def test_own_inlier_net_with_official_layout(self, tmp_path):
        path = tmp_path / "official.pth"
        torch.save({"state_dict": {"x": torch.zeros(1)}, "state_dict_inlier": {"conv1.kernel": torch.zeros(27, 1, 32)},
                    "config": {"voxel_size": 0.3}}, path)
        enc = PointMLP()
        adapter = DGRAdapter.from_checkpoint(path, encoder=enc, inlier_net=DGRInlierNet())
        assert adapter.voxel_size == 0.3 and adapter.adaptable_modules()["encoder"] is enc

    def test_not_dgr_layout(self, tmp_path):
        path = tmp_path / "bare.pth"
        torch.save({"weight": torch.zeros(2)}, path)
        with pytest.raises(CheckpointError, match="state_dict_inlier"):
            DGRAdapter.from_checkpoint(path)

    def test_missing_voxel_size(self, tmp_path):
        path = tmp_path / "novox.pth"
        torch.save({"state_dict": {}, "state_dict_inlier": {}, "config": {}}, path)
        with pytest.raises(CheckpointError, match="voxel_size"):
            DGRAdapter.from_checkpoint(path)

    def test_sha256_checked(self, tmp_path):
        path = tmp_path / "dgr.pth"
        torch.save({"state_dict": {}, "state_dict_inlier": {}, "config": {"voxel_size": 0.05}}, path)
        with pytest.raises(CheckpointError, match="sha256"):
            DGRAdapter.from_checkpoint(path, sha256="0" * 64)

    def test_bad_fcgf_weights(self, tmp_path):
        sd = DGRInlierNet().state_dict()
        path = tmp_path / "badfcgf.pth"
        torch.save({"state_dict": {"foo": torch.zeros(1)}, "state_dict_inlier": sd, "config": {"voxel_size": 0.05}}, path)
        with pytest.raises(CheckpointError, match="FCGF"):
            DGRAdapter.from_checkpoint(path)


# ------------------------------------------------------------------------------------------- official files
class TestOfficialDGRCheckpoint:
    def test_loads_strictly_with_upstream_settings_and_registers(self, tmp_path, official_dgr_file):
        path = tmp_path / "ResUNetBN2C-feat32-3dmatch-v0.05.pth"
        fcgf, inlier = official_dgr_file(path)
        with pytest.raises(CheckpointError, match="trusted=True"):
            DGRAdapter.from_checkpoint(path)
        adapter = DGRAdapter.from_checkpoint(path, trusted=True)
        assert adapter.voxel_size == 0.05 and adapter.model.config == DGRConfig.upstream()
        net = adapter.model.inlier_net
        assert isinstance(net, DGRSparseInlierNet) and net.feature_type == "ones"
        for name, value in inlier.official_state_dict().items():
            assert torch.equal(net.official_state_dict()[name], value), name
        for name, value in fcgf.state_dict().items():
            assert torch.equal(adapter.model.encoder.net.state_dict()[name], value), name

        # The pipeline end to end (a smaller RANSAC budget keeps a possible safeguard call quick).
        fast = DGRAdapter.from_checkpoint(path, trusted=True,
                                          config=DGRConfig.upstream(ransac_max_iteration=2000, min_weight_sum=0))
        fast.eval()
        src, tgt, _ = pair(400)
        with torch.no_grad():
            res = fast(src, tgt)
            s, t = fast.preprocess(src), fast.preprocess(tgt)
            corr = res.correspondences
            torch.testing.assert_close(res.inlier_logits, inlier.eval()(s, t, corr, 0.05))
        assert res.extras["solver"] == "procrustes+global_refine" and res.extras["icp_refined"]
        assert torch.equal(res.correspondences[:, 0], torch.arange(s.shape[0]))  # one-way NN from every source point

    @pytest.mark.parametrize("change,match", [
        (dict(feat_model="SimpleNetBN2C"), "feat_model 'SimpleNetBN2C'"),
        (dict(inlier_model="ResUNetBNF"), "inlier_model 'ResUNetBNF'"),
        (dict(feat_conv1_kernel_size=7), "feat_conv1_kernel_size=7"),
    ])
    def test_config_contradicting_the_weights_is_refused(self, tmp_path, official_dgr_file, change, match):
        path = tmp_path / "dgr.pth"
        official_dgr_file(path, **{k: v for k, v in change.items() if k != "feat_conv1_kernel_size"})
        if "feat_conv1_kernel_size" in change:
            ckpt = torch.load(path, weights_only=False)
            ckpt["config"]["feat_conv1_kernel_size"] = 7
            torch.save(ckpt, path)
        with pytest.raises(CheckpointError, match=match):
            DGRAdapter.from_checkpoint(path, trusted=True)

    def test_unexpected_inlier_key_is_refused(self, tmp_path, official_dgr_file):
        path = tmp_path / "dgr.pth"
        official_dgr_file(path)
        ckpt = torch.load(path, weights_only=False)
        ckpt["state_dict_inlier"]["block1.conv1.bias"] = torch.zeros(1, 4)
        torch.save(ckpt, path)
        with pytest.raises(CheckpointError, match="unexpected.*block1.conv1.bias"):
            DGRAdapter.from_checkpoint(path, trusted=True)

    def test_checkpoint_dict_round_trips_in_the_official_layout(self, tmp_path, official_dgr_file):
        path = tmp_path / "dgr.pth"
        official_dgr_file(path)
        adapter = DGRAdapter.from_checkpoint(path, trusted=True)
        out = adapter.checkpoint_dict()
        assert set(out["state_dict_inlier"]) == set(torch.load(path, weights_only=False)["state_dict_inlier"])
        assert out["config"]["inlier_model"] == "ResUNetBN2C" and out["config"]["feat_model_n_out"] == 8
        again = tmp_path / "again.pth"
        torch.save(out, again)
        reloaded = DGRAdapter.from_checkpoint(again)  # plain-dict config: no trust needed
        for (n, a), b in zip(adapter.state_dict().items(), reloaded.state_dict().values()):
            assert torch.equal(a, b), n
