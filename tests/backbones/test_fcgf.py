"""Specification of the FCGF ResUNetBN2C re-implementation and the per-point FCGFEncoder."""

from __future__ import annotations

import time

import pytest
import torch

from pcr_tta.backbones.fcgf import (
    FCGFConfig,
    FCGFEncoder,
    ResUNetBN2C,
    from_official_state_dict,
    load_official_checkpoint,
    official_state_dict_shapes,
)
from pcr_tta.backbones.sparse import SparseTensor, voxelize


@pytest.fixture(autouse=True)
def seeded_init():
    """Parameter initialisation draws from torch's global generator: fork and seed it so every test is
    deterministic without leaking state to other tests."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        yield


def fake_official_state_dict(conv1_k: int = 7, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors with exactly the names/shapes of an official MinkowskiEngine ResUNetBN2C checkpoint.

    Written out from the upstream layout (not from this package's model) so the test checks the model.
    """
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}

    def bn(name, c):
        sd[f"{name}.bn.weight"] = torch.rand(c, generator=g) + 0.5
        sd[f"{name}.bn.bias"] = torch.randn(c, generator=g)
        sd[f"{name}.bn.running_mean"] = torch.randn(c, generator=g)
        sd[f"{name}.bn.running_var"] = torch.rand(c, generator=g) + 0.5
        sd[f"{name}.bn.num_batches_tracked"] = torch.tensor(1000)

    def block(name, c):
        sd[f"{name}.conv1.kernel"] = torch.randn(27, c, c, generator=g) * 0.05
        bn(f"{name}.norm1", c)
        sd[f"{name}.conv2.kernel"] = torch.randn(27, c, c, generator=g) * 0.05
        bn(f"{name}.norm2", c)

    CH = [None, 32, 64, 128, 256]
    TR = [None, 64, 64, 64, 128]
    sd["conv1.kernel"] = torch.randn(conv1_k**3, 1, 32, generator=g)
    bn("norm1", 32)
    block("block1", 32)
    for i in (2, 3, 4):
        sd[f"conv{i}.kernel"] = torch.randn(27, CH[i - 1], CH[i], generator=g) * 0.05
        bn(f"norm{i}", CH[i])
        block(f"block{i}", CH[i])
    sd["conv4_tr.kernel"] = torch.randn(27, CH[4], TR[4], generator=g) * 0.05
    bn("norm4_tr", TR[4])
    block("block4_tr", TR[4])
    sd["conv3_tr.kernel"] = torch.randn(27, CH[3] + TR[4], TR[3], generator=g) * 0.05
    bn("norm3_tr", TR[3])
    block("block3_tr", TR[3])
    sd["conv2_tr.kernel"] = torch.randn(27, CH[2] + TR[3], TR[2], generator=g) * 0.05
    bn("norm2_tr", TR[2])
    block("block2_tr", TR[2])
    sd["conv1_tr.kernel"] = torch.randn(CH[1] + TR[2], TR[1], generator=g) * 0.05
    sd["final.kernel"] = torch.randn(TR[1], 32, generator=g) * 0.05
    sd["final.bias"] = torch.randn(1, 32, generator=g)
    return sd


def slab(n: int, seed: int, size: float = 1.0, thickness: float = 0.05) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * torch.tensor([size, size, thickness])


# ----------------------------------------------------------------------------------------------- official layout
class TestOfficialStateDict:
    def test_strict_load_into_default_model(self):
        sd = fake_official_state_dict()
        net = ResUNetBN2C(1, 32, 0.05, True, 7, 3)
        net.load_state_dict(sd, strict=True)  # raises on any name or shape difference
        torch.testing.assert_close(net.block3_tr.conv2.kernel, sd["block3_tr.conv2.kernel"])
        torch.testing.assert_close(net.norm2.bn.running_var, sd["norm2.bn.running_var"])

    def test_layout_helper_agrees_with_upstream_list(self):
        sd = fake_official_state_dict(conv1_k=5)
        shapes = official_state_dict_shapes(conv1_kernel_size=5)
        assert shapes == {k: tuple(v.shape) for k, v in sd.items()}
        assert len(shapes) == 129

    def test_from_official_checkpoint_dict(self):
        sd = fake_official_state_dict(conv1_k=5)
        ckpt = {"state_dict": {"module." + k: v for k, v in sd.items()}, "config": {"normalize_feature": False},
                "epoch": 3}
        net = from_official_state_dict(ckpt)
        assert net.conv1_kernel_size == 5 and net.normalize_feature is False
        torch.testing.assert_close(net.final.bias, sd["final.bias"])

    def test_rejects_wrong_shape_and_missing_key(self):
        sd = fake_official_state_dict()
        bad = dict(sd)
        bad["block2.conv1.kernel"] = bad["block2.conv1.kernel"][:, :, :10]
        with pytest.raises(ValueError, match="block2.conv1.kernel"):
            from_official_state_dict(bad)
        missing = dict(sd)
        del missing["norm3.bn.running_mean"]
        with pytest.raises(ValueError, match="norm3.bn.running_mean"):
            from_official_state_dict(missing)
        with pytest.raises(ValueError, match="not an FCGF"):
            from_official_state_dict({"weight": torch.zeros(3)})

    def test_loaded_weights_run(self):
        net = from_official_state_dict(fake_official_state_dict()).eval()
        cache_pts = slab(600, 0)
        vox = voxelize(cache_pts, 0.05)
        out = net(SparseTensor.from_cache(torch.ones(vox.num_voxels, 1), vox.cache))
        assert out.feats.shape == (vox.num_voxels, 32)
        torch.testing.assert_close(out.feats.norm(dim=1), torch.ones(vox.num_voxels))

    def test_load_checkpoint_file(self, tmp_path):
        path = tmp_path / "fcgf.pth"
        torch.save({"state_dict": fake_official_state_dict(), "config": {"conv1_kernel_size": 7}}, path)
        net = load_official_checkpoint(path)
        assert not net.training and net.conv1_kernel_size == 7
        (tmp_path / "broken.pth").write_bytes(b"not a checkpoint")
        with pytest.raises(ValueError, match="broken.pth"):
            load_official_checkpoint(tmp_path / "broken.pth")


# ----------------------------------------------------------------------------------------------- network
class TestResUNetBN2C:
    def test_tiny_forward_shapes_and_norm(self):
        cfg = FCGFConfig.tiny()
        net = ResUNetBN2C.from_config(cfg)
        vox = voxelize(slab(500, 1), cfg.voxel_size)
        out = net(SparseTensor.from_cache(torch.ones(vox.num_voxels, 1), vox.cache))
        assert out.stride == 1 and torch.equal(out.coords, vox.coords)
        assert out.feats.shape == (vox.num_voxels, 8)
        torch.testing.assert_close(out.feats.norm(dim=1), torch.ones(vox.num_voxels))
        assert vox.cache.num_maps() > 0

    def test_translation_by_coarsest_stride_is_equivariant(self):
        # Shifting every voxel by a multiple of the coarsest stride (8) leaves all strided grids aligned, so the
        # descriptors must be identical; this catches floor/offset mistakes in the down/up maps.
        cfg = FCGFConfig.tiny(voxel_size=1.0)
        net = ResUNetBN2C.from_config(cfg).double().eval()
        pts = slab(400, 2, size=12.0, thickness=3.0).double()
        a = FCGFEncoder(cfg, net)(pts)
        b = FCGFEncoder(cfg, net)(pts + torch.tensor([8.0, -16.0, 24.0], dtype=torch.float64))
        torch.testing.assert_close(a, b)

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="coordinate dimension"):
            ResUNetBN2C(D=0)
        net = ResUNetBN2C.from_config(FCGFConfig.tiny())
        x = SparseTensor(torch.tensor([[0, 0, 0], [1, 0, 0]]), torch.ones(2, 1))
        with pytest.raises(ValueError, match="stride-1"):
            net(SparseTensor.from_cache(torch.ones(x.cache.coords(2).shape[0], 1), x.cache, 2))

    def test_second_order_gradients_flow(self):
        # MAML differentiates an inner gradient step: d/dθ of ||∇θ L||² must exist and be non-zero.
        cfg = FCGFConfig.tiny()
        enc = FCGFEncoder(cfg).double()
        pts = slab(300, 3).double()
        params = [p for p in enc.parameters()]
        loss = enc(pts).pow(3).sum()
        grads = torch.autograd.grad(loss, params, create_graph=True)
        meta = sum(g.pow(2).sum() for g in grads)
        second = torch.autograd.grad(meta, enc.net.block2.conv1.kernel)[0]
        assert torch.isfinite(second).all() and second.abs().sum() > 0


    def test_maml_step_through_functional_call(self):
        # One inner SGD step with torch.func.functional_call, then the outer gradient through it.
        enc = FCGFEncoder(FCGFConfig.tiny()).double()
        pts = slab(300, 4).double()
        vox = enc.voxelize(pts)
        params = dict(enc.named_parameters())
        inner = torch.func.functional_call(enc, params, (pts,), {"voxelization": vox}).pow(3).sum()
        grads = torch.autograd.grad(inner, list(params.values()), create_graph=True)
        fast = {k: p - 0.1 * g for (k, p), g in zip(params.items(), grads)}
        outer = torch.func.functional_call(enc, fast, (pts,), {"voxelization": vox})[:, 0].sum()
        meta = torch.autograd.grad(outer, enc.net.conv1.kernel)[0]
        assert torch.isfinite(meta).all() and meta.abs().sum() > 0


class TestFCGFConfig:
    def test_scaled_and_validation(self):
        cfg = FCGFConfig().scaled(0.25)
        assert cfg.channels == (8, 16, 32, 64) and cfg.tr_channels == (16, 16, 16, 32)
        with pytest.raises(ValueError, match="voxel_size"):
            FCGFConfig(voxel_size=0.0)
        with pytest.raises(ValueError, match="channels"):
            FCGFConfig(channels=(1, 2, 3))


# ----------------------------------------------------------------------------------------------- encoder
class TestFCGFEncoder:
    def test_per_point_features_follow_voxels(self):
        enc = FCGFEncoder(FCGFConfig.tiny(voxel_size=0.1))
        pts = slab(400, 4)
        feats = enc(pts)
        vox = enc.voxelize(pts)
        assert feats.shape == (400, 8)
        same = vox.point_to_voxel == vox.point_to_voxel[0]
        assert int(same.sum()) > 1  # several points share voxel 0 at this density
        torch.testing.assert_close(feats[same], feats[0].expand(int(same.sum()), 8))
        torch.testing.assert_close(feats.norm(dim=1), torch.ones(400))

    def test_downsampled_input_is_one_voxel_per_point(self):
        from pcr_tta.data.preprocessing import voxel_downsample

        enc = FCGFEncoder(FCGFConfig.tiny(voxel_size=0.1))
        pts = voxel_downsample(slab(2000, 5), 0.1)
        vox = enc.voxelize(pts)
        assert vox.num_voxels == pts.shape[0]
        assert torch.equal(torch.sort(vox.point_to_voxel).values, torch.arange(pts.shape[0]))

    def test_repeated_forward_reuses_maps(self):
        enc = FCGFEncoder(FCGFConfig.tiny(voxel_size=0.1)).eval()
        pts = slab(500, 6)
        a = enc(pts)
        vox = enc.voxelize(pts)
        n_maps = vox.cache.num_maps()
        b = enc(pts)
        assert enc.voxelize(pts) is vox and vox.cache.num_maps() == n_maps
        torch.testing.assert_close(a, b)

    def test_float64_points_with_float32_net(self):
        enc = FCGFEncoder(FCGFConfig.tiny(voxel_size=0.1))
        feats = enc(slab(300, 7).double())
        assert feats.dtype == torch.float32

    def test_bad_input(self):
        enc = FCGFEncoder(FCGFConfig.tiny(voxel_size=0.1))
        with pytest.raises(ValueError, match="shape"):
            enc(torch.zeros(10, 2))
        with pytest.raises(ValueError, match="NaN"):
            enc(torch.full((10, 3), float("nan")))
        pts = slab(300, 8)
        with pytest.raises(ValueError, match="covers"):
            enc(pts[:100], voxelization=voxelize(pts, 0.1))
        with pytest.raises(ValueError, match="voxel_size"):
            enc(pts, voxelization=voxelize(pts, 0.2))

    @pytest.mark.slow
    def test_full_size_20k_points_forward_backward_on_cpu(self):
        enc = FCGFEncoder(FCGFConfig(voxel_size=0.025))
        pts = slab(20000, 9, size=3.0)
        start = time.perf_counter()
        feats = enc(pts)
        feats.sum().backward()
        elapsed = time.perf_counter() - start
        assert feats.shape == (20000, 32)
        assert enc.net.conv1.kernel.grad is not None and torch.isfinite(enc.net.conv1.kernel.grad).all()
        assert elapsed < 30.0  # ~1-2 s on one core; a generous bound for a shared machine
