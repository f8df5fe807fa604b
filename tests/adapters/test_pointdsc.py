"""Contract of PointDSCAdapter: official-interface modules, native modules, official checkpoint layout."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from pcr_tta.adapters._checkpoint import CheckpointError
from pcr_tta.adapters.pointdsc import PointDSCAdapter
from pcr_tta.backbones.pointdsc import PointDSC, PointDSCModel, spectral_matching
from pcr_tta.geometry import apply_transform, random_transform, weighted_procrustes
from pcr_tta.metrics import rotation_error, translation_error
from pcr_tta.protocol import RegistrationModel
from pcr_tta.types import RegistrationResult


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def correspondences(n=200, inlier_ratio=0.5, seed=0):
    g = gen(seed)
    src = torch.rand(n, 3, generator=g) * 2.0
    T = random_transform(g, dtype=torch.float64)
    tgt = apply_transform(T.float(), src)
    n_in = int(n * inlier_ratio)
    tgt[n_in:] = torch.rand(n - n_in, 3, generator=g) * 2.0
    corr = torch.arange(n)[:, None].repeat(1, 2)
    return src, tgt, corr, T, n_in


class FakeOfficialPointDSC(nn.Module):
    """Follows the official interface only: dict in; 'testing' key present -> 0/1 labels, M None."""

    def __init__(self):
        super().__init__()
        self.head = nn.Linear(6, 1)
        self.calls: list[bool] = []
        self.inlier_threshold = 0.10

    def forward(self, data):
        testing = "testing" in data
        self.calls.append(testing)
        logits = self.head(data["corr_pos"]).squeeze(-1)
        w = spectral_matching(data["src_keypts"], data["tgt_keypts"], 0.10)  # (B, N)
        T = weighted_procrustes(data["src_keypts"], data["tgt_keypts"], w.detach()).transform
        if testing:
            res = (apply_transform(T, data["src_keypts"]) - data["tgt_keypts"]).norm(dim=-1)
            return {"final_trans": T, "final_labels": (res < 0.1).float(), "M": None}
        M = torch.sigmoid(logits[:, :, None] + logits[:, None, :])
        return {"final_trans": T, "final_labels": logits, "M": M}


class TinyEncoder(nn.Module):
    def __init__(self, k=8):
        super().__init__()
        self.k = k
        self.lin = nn.Linear(k, 8)
        with torch.no_grad():
            self.lin.weight.copy_(torch.randn(8, k, generator=gen(7)))

    def forward(self, points):
        return self.lin(torch.cdist(points, points).topk(self.k + 1, largest=False).values[:, 1:] / 0.1)


class TestOfficialInterface:
    def test_register_correspondences_maps_the_dict_interface(self):
        src, tgt, corr, T, n_in = correspondences()
        fake = FakeOfficialPointDSC()
        adapter = PointDSCAdapter(fake)
        assert isinstance(adapter, RegistrationModel) and not adapter.is_native
        result = adapter.register_correspondences(src, tgt, corr)
        assert isinstance(result, RegistrationResult)
        assert fake.calls == [False, True]  # logits pass (with grad), then testing pass for the transform
        assert rotation_error(result.transform, T).item() < 0.5
        assert result.inlier_logits.shape == (200,) and result.inlier_logits.requires_grad
        assert result.extras["final_labels"][:n_in].mean() == 1.0

    def test_stages_and_loss(self):
        src, tgt, corr, T, _ = correspondences()
        adapter = PointDSCAdapter(FakeOfficialPointDSC())
        logits = adapter.reject(src, tgt, corr)
        assert logits.shape == (200,)
        T_est = adapter.procrustes(src, tgt, corr, torch.sigmoid(logits))
        assert T_est.shape == (4, 4) and rotation_error(T_est, T).item() < 0.5
        result = adapter.register_correspondences(src, tgt, corr)
        loss = adapter.primary_loss(src, tgt, result, T)
        loss.backward()
        assert adapter.pointdsc.head.weight.grad.abs().sum() > 0

    def test_forward_with_encoder(self):
        g = gen(1)
        src = torch.rand(150, 3, generator=g) * 2.0
        T = random_transform(g, dtype=torch.float64)
        tgt = apply_transform(T.float(), src)
        adapter = PointDSCAdapter(FakeOfficialPointDSC(), TinyEncoder(), voxel_size=0.005)
        result = adapter(src, tgt)
        assert rotation_error(result.transform, T).item() < 0.5
        assert translation_error(result.transform, T).item() < 0.01
        assert set(adapter.adaptable_modules()) == {"encoder", "pointdsc.head"}
        assert adapter.parameter_groups()["shared"] == ["encoder.lin.weight", "encoder.lin.bias"]

    def test_no_encoder_is_a_clear_error(self):
        src, tgt, *_ = correspondences()
        adapter = PointDSCAdapter(FakeOfficialPointDSC())
        with pytest.raises(RuntimeError, match="no feature encoder.*register_correspondences"):
            adapter(src, tgt)
        assert "encoder" not in adapter.adaptable_modules()

    def test_bad_modules(self):
        with pytest.raises(TypeError, match="pointdsc must be an nn.Module"):
            PointDSCAdapter(lambda d: d)
        with pytest.raises(TypeError, match="encoder must be an nn.Module or None"):
            PointDSCAdapter(FakeOfficialPointDSC(), encoder="fcgf")

        class WrongOutput(nn.Module):
            def forward(self, data):
                return data["corr_pos"]

        src, tgt, corr, *_ = correspondences(20)
        with pytest.raises(TypeError, match="final_trans.*official PointDSC interface"):
            PointDSCAdapter(WrongOutput()).register_correspondences(src, tgt, corr)


class TestNativeModule:
    def test_same_result_as_pointdsc_model(self):
        src, tgt, corr, T, _ = correspondences(150)
        native = PointDSC(num_layers=2, num_channels=32, generator=gen()).eval()
        adapter = PointDSCAdapter(native)
        assert adapter.is_native
        a = adapter.register_correspondences(src, tgt, corr)
        b = PointDSCModel(TinyEncoder(), native).register_correspondences(src, tgt, corr)
        assert torch.equal(a.transform, b.transform) and torch.equal(a.inlier_logits, b.inlier_logits)
        assert set(adapter.adaptable_modules()) == {"pointdsc.encoder", "pointdsc.classification"}


class TestFromCheckpoint:
    def _trained_like(self):
        model = PointDSC(num_layers=3, num_channels=32, generator=gen(2))
        src, tgt, *_ = correspondences(120)
        model.train()
        from pcr_tta.backbones.pointdsc import make_corr_pos

        with torch.no_grad():  # move BatchNorm running stats away from their defaults
            model({"corr_pos": make_corr_pos(src, tgt)[None], "src_keypts": src[None], "tgt_keypts": tgt[None]})
        return model.eval()

    def test_strict_round_trip_identical_outputs(self, tmp_path):
        native = self._trained_like()
        path = tmp_path / "model_best.pkl"
        torch.save(native.state_dict(), path)  # the official layout: a bare state_dict
        adapter = PointDSCAdapter.from_checkpoint(path)
        assert adapter.is_native
        assert adapter.pointdsc.encoder.num_layers == 3 and adapter.pointdsc.num_channels == 32
        adapter.eval()
        src, tgt, corr, *_ = correspondences(120, seed=4)
        a = adapter.register_correspondences(src, tgt, corr)
        b = PointDSCAdapter(native).eval().register_correspondences(src, tgt, corr)
        assert torch.equal(a.inlier_logits, b.inlier_logits)
        assert torch.equal(a.transform, b.transform)

    def test_sha256_and_config(self, tmp_path):
        from pcr_tta.adapters._checkpoint import sha256sum

        native = self._trained_like()
        path = tmp_path / "model_best.pkl"
        torch.save(native.state_dict(), path)
        cfg = tmp_path / "config.json"
        cfg.write_text(json.dumps({"inlier_threshold": 0.6, "sigma_d": 1.2, "nms_radius": 0.6, "lr": 1e-4}))
        adapter = PointDSCAdapter.from_checkpoint(path, sha256=sha256sum(path), config=cfg, k=20)
        p = adapter.pointdsc
        assert (p.inlier_threshold, p.nms_radius, p.k) == (0.6, 0.6, 20)
        # sigma_spat is part of the state_dict, so the checkpoint's value wins over the config's sigma_d.
        assert p.sigma_spat.item() == pytest.approx(native.sigma_spat.item())
        assert adapter.inlier_threshold == 0.6
        with pytest.raises(CheckpointError, match="sha256 mismatch"):
            PointDSCAdapter.from_checkpoint(path, sha256="ab" * 32)

    def test_mismatched_keys_are_listed(self, tmp_path):
        sd = self._trained_like().state_dict()
        sd.pop("classification.4.bias")
        sd["extra.weight"] = torch.zeros(1)
        path = tmp_path / "bad.pkl"
        torch.save(sd, path)
        with pytest.raises(CheckpointError, match=r"missing \(1\): classification\.4\.bias; unexpected \(1\): extra\.weight"):
            PointDSCAdapter.from_checkpoint(path)

    def test_wrong_shape_is_reported(self, tmp_path):
        sd = self._trained_like().state_dict()
        path = tmp_path / "m.pkl"
        torch.save(sd, path)
        with pytest.raises(CheckpointError, match="wrong shape"):
            PointDSCAdapter.from_checkpoint(path, num_channels=64)

    def test_nested_state_dict_accepted(self, tmp_path):
        native = self._trained_like()
        path = tmp_path / "m.pth"
        torch.save({"state_dict": native.state_dict(), "epoch": 3}, path)
        assert PointDSCAdapter.from_checkpoint(path).pointdsc.encoder.num_layers == 3


class TestOfficialTestSettings:
    """The release config.json has no nms_radius or τ; from_checkpoint fills them as the official test scripts do."""

    #: The PointDSC-relevant keys of snapshot/PointDSC_KITTI_release/config.json (plus training keys it ignores).
    KITTI_CONFIG = {"in_dim": 6, "num_layers": 3, "num_channels": 32, "num_iterations": 10, "ratio": 0.1, "k": 40,
                    "inlier_threshold": 0.6, "sigma_d": 1.2, "downsample": 0.3, "lr": 1e-4, "balanced": False}
    THREEDMATCH_CONFIG = {**KITTI_CONFIG, "inlier_threshold": 0.1, "sigma_d": 0.1, "downsample": 0.05}

    def _checkpoint(self, tmp_path, sigma_d):
        model = PointDSC(num_layers=3, num_channels=32, sigma_d=sigma_d, generator=gen(2)).eval()
        path = tmp_path / "model_best.pkl"
        torch.save(model.state_dict(), path)
        return path, model

    def test_kitti_config_gives_nms_06_and_tau_12(self, tmp_path):
        path, native = self._checkpoint(tmp_path, 1.2)
        adapter = PointDSCAdapter.from_checkpoint(path, config=self.KITTI_CONFIG).eval()
        p = adapter.pointdsc
        assert (p.inlier_threshold, p.nms_radius, p.refine_threshold) == (0.6, 0.6, 1.2)
        # Same outputs as the official settings spelled out (test_KITTI.py: nms_radius = inlier_threshold = 0.6).
        official = PointDSC(num_layers=3, num_channels=32, inlier_threshold=0.6, sigma_d=1.2, nms_radius=0.6,
                            refine_threshold=1.2)
        official.load_state_dict(native.state_dict())
        src, tgt, corr, *_ = correspondences(150, inlier_ratio=0.6, seed=3)
        src, tgt = src * 10, tgt * 10  # KITTI scale
        a = adapter.register_correspondences(src, tgt, corr)
        b = PointDSCAdapter(official.eval()).register_correspondences(src, tgt, corr)
        assert torch.equal(a.transform, b.transform) and torch.equal(a.extras["seeds"], b.extras["seeds"])

    def test_3dmatch_config_gives_nms_and_tau_010(self, tmp_path):
        path, _ = self._checkpoint(tmp_path, 0.1)
        p = PointDSCAdapter.from_checkpoint(path, config=self.THREEDMATCH_CONFIG).pointdsc
        assert (p.inlier_threshold, p.nms_radius, p.refine_threshold) == (0.1, 0.1, 0.1)
        p = PointDSCAdapter.from_checkpoint(path).pointdsc  # no config: the 3DMatch defaults
        assert (p.inlier_threshold, p.nms_radius, p.refine_threshold) == (0.1, 0.1, 0.1)

    def test_explicit_settings_win(self, tmp_path):
        path, _ = self._checkpoint(tmp_path, 1.2)
        p = PointDSCAdapter.from_checkpoint(path, config=self.KITTI_CONFIG, nms_radius=0.3, refine_threshold=0.9).pointdsc
        assert (p.nms_radius, p.refine_threshold) == (0.3, 0.9)
        p = PointDSCAdapter.from_checkpoint(path, config={**self.KITTI_CONFIG, "nms_radius": 0.45}).pointdsc
        assert (p.nms_radius, p.refine_threshold) == (0.45, 1.2)
