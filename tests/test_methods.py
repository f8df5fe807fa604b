"""Specification of pcr_tta.methods: one names API for classical and learned methods."""

from __future__ import annotations

import pytest
import torch

from pcr_tta.data.synthetic import make_pair
from pcr_tta import methods
from pcr_tta.methods import available_methods, build_method, register_method


@pytest.fixture(scope="module")
def obj():
    return make_pair("object", 0)


class TestAvailableMethods:
    def test_names(self):
        names = available_methods()
        for n in ("fpfh-ransac", "fpfh-ransac-4m", "fgr", "fpfh-ransac-icp", "reference"):
            assert n in names
        assert names == sorted(names)


class TestRegisterMethod:
    def test_duplicate_rejected(self):
        with pytest.raises(ValueError, match="already registered"):
            register_method("fgr")(lambda **kw: None)

    def test_new_method_is_buildable(self):
        @register_method("test-identity")
        def _build(*, preset, checkpoint, tta):
            return lambda pair: torch.eye(4)

        try:
            assert "test-identity" in available_methods()
            assert torch.equal(build_method("test-identity")(None), torch.eye(4))
        finally:
            methods._REGISTRY.pop("test-identity")


class TestBuildMethod:
    def test_unknown_name_lists_known(self):
        with pytest.raises(ValueError, match="fpfh-ransac"):
            build_method("nope")

    def test_unknown_preset(self):
        with pytest.raises(ValueError, match="preset"):
            build_method("fgr", preset="underwater")

    def test_classical_rejects_tta_and_checkpoint(self):
        with pytest.raises(ValueError, match="tta"):
            build_method("fpfh-ransac", tta=True)
        with pytest.raises(ValueError, match="checkpoint"):
            build_method("fpfh-ransac", checkpoint="x.pt")

    def test_preset_voxel_sizes(self):
        assert build_method("fpfh-ransac", preset="outdoor").voxel_size == pytest.approx(0.30)
        assert build_method("fpfh-ransac").voxel_size == pytest.approx(0.05)
        assert build_method("fpfh-ransac-4m").max_iterations == 4_000_000

    def test_icp_variant_refines(self, obj):
        fn = build_method("fpfh-ransac-icp", voxel_size=0.005, max_iterations=50_000)
        result = fn(obj.without_ground_truth())
        from pcr_tta.metrics import rotation_error

        assert float(rotation_error(result.transform, obj.T_target_source)) < 3.0
        assert "coarse_transform" in result.extras

    def test_reference_untrained_warns(self):
        with pytest.warns(RuntimeWarning, match="UNTRAINED"):
            build_method("reference")

    def test_reference_tta_returns_diagnostics(self, obj, tmp_path):
        with pytest.warns(RuntimeWarning):
            fn = build_method("reference", tta=True, steps=1)
        small = make_pair("object-sparse", 0).without_ground_truth()
        result = fn(small)
        assert "tta" in result.extras and result.transform.shape == (4, 4)

    def test_reference_loads_checkpoint(self, tmp_path):
        with pytest.warns(RuntimeWarning):
            fn = build_method("reference")
        state = {k: v + 1.0 if v.is_floating_point() else v for k, v in fn.wrapper.state_dict().items()}
        path = tmp_path / "ckpt.pt"
        torch.save({"format": "pcr_tta.MetaAuxTrainer/1", "wrapper": state}, path)
        loaded = build_method("reference", checkpoint=path)
        name = next(k for k, v in state.items() if v.is_floating_point())
        assert torch.equal(loaded.wrapper.state_dict()[name], state[name])

    def test_reference_bad_checkpoint(self, tmp_path):
        with pytest.raises(ValueError, match="does not exist"):
            build_method("reference", checkpoint=tmp_path / "missing.pt")
        path = tmp_path / "x.pt"
        torch.save({"something": 1}, path)
        with pytest.raises(ValueError, match="wrapper"):
            build_method("reference", checkpoint=path)


class TestClassicalProtocolOptions:
    def test_confidence_distance_and_voxelisation_reach_the_config(self):
        fn = build_method("fpfh-ransac", voxel_size=0.01, confidence=0.9, ransac_distance_mult=2.5, voxelize=False)
        assert fn.confidence == 0.9
        assert fn.config.ransac_distance_mult == 2.5 and fn.config.voxelize is False
        assert build_method("fpfh-ransac", preset="outdoor").config.ransac_distance_mult == 1.0

    @pytest.mark.parametrize("kwargs, match", [({"confidence": 0.0}, "confidence"),
                                               ({"ransac_distance_mult": -1.0}, "ransac_distance_mult"),
                                               ({"ransac_distance_mult": float("nan")}, "ransac_distance_mult")])
    def test_bad_options_are_named(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            build_method("fgr", **kwargs)

    def test_per_pair_seed_depends_on_seed_and_name_only(self):
        a, b = build_method("fgr", seed=3), build_method("fgr", seed=3)
        assert a.pair_seed("x/1") == b.pair_seed("x/1") != a.pair_seed("x/2")
        assert build_method("fgr", seed=4).pair_seed("x/1") != a.pair_seed("x/1")
        assert build_method("fgr", seed=None).pair_seed("x/1") is None
