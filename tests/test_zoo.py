"""pcr_tta.zoo (pcr_tta.pretrained): export a trained run, load it back in one call, refuse corrupt files; the shipped models."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from pcr_tta import TTAWrapper
from pcr_tta.data.synthetic import SyntheticPairs, valid_pairs
from pcr_tta.methods import available_methods, build_method
from pcr_tta.metrics import PRESETS, rotation_error, translation_error
from pcr_tta.zoo import (
    PretrainedIntegrityError,
    available,
    export_pretrained,
    model_card,
    pretrained,
    weights_dir,
    with_settings,
)
from pcr_tta.training import load_trained, run_recipe

SHIPPED = available()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    run_recipe("smoke", run, progress=False)
    out = tmp_path_factory.mktemp("weights")
    export_pretrained(run, "tiny", out, threads=1)
    return run, out


class TestExportAndLoad:
    def test_round_trip_is_the_trained_wrapper_in_float16_storage(self, exported):
        run, out = exported
        trained, recipe = load_trained(run / "final.pt")
        loaded = pretrained("tiny", directory=out)
        assert isinstance(loaded, TTAWrapper) and not loaded.training
        assert loaded.recipe == recipe
        ref, got = trained.state_dict(), loaded.state_dict()
        assert ref.keys() == got.keys()
        for k, v in ref.items():
            assert got[k].dtype == v.dtype, k  # float16 storage is restored to the model's dtype
            expected = v.half().to(v.dtype) if v.is_floating_point() else v
            assert torch.equal(got[k], expected), k

    def test_loaded_model_keeps_the_meta_trained_settings(self, exported):
        _, out = exported
        loaded = pretrained("tiny", directory=out)
        recipe = loaded.recipe
        assert (loaded.config.steps, loaded.config.lr) == (recipe.tta.steps, recipe.tta.lr)
        assert loaded.aux_points == recipe.tta.aux_points

    def test_card_describes_data_recipe_cost_and_file(self, exported):
        _, out = exported
        card = model_card("tiny", directory=out)
        assert card["name"] == "tiny" and card["recipe"]["name"] == "smoke"
        assert set(card["training"]["stages"]) == {"primary", "joint", "meta"}
        assert all(s["seconds"] > 0 for s in card["training"]["stages"].values())
        assert card["bytes"] == (out / "tiny.pt").stat().st_size
        assert len(card["sha256"]) == 64

    def test_a_stage_end_exports_that_stages_weights_and_cost(self, exported, tmp_path):
        run, _ = exported
        export_pretrained(run, "tiny-joint", tmp_path, threads=1, stage="joint")
        trained, _ = load_trained(run / "joint-end.pt")
        final, _ = load_trained(run / "final.pt")
        loaded = pretrained("tiny-joint", directory=tmp_path)
        ref, got = trained.state_dict(), loaded.state_dict()
        for k, v in ref.items():
            expected = v.half().to(v.dtype) if v.is_floating_point() else v
            assert torch.equal(got[k], expected), k
        # The meta stage moved the weights after the joint stage, so the export is not final.pt in disguise.
        assert any(not torch.equal(v, final.state_dict()[k]) for k, v in ref.items() if v.is_floating_point())
        card = model_card("tiny-joint", directory=tmp_path)
        assert card["stage"] == "joint"
        assert set(card["training"]["stages"]) == {"primary", "joint"}
        assert {v["stage"] for v in card["training"]["validation"]} <= {"primary", "joint"}
        assert model_card("tiny", directory=exported[1])["stage"] == "final"

    def test_a_run_started_from_other_weights_names_them_on_its_card(self, exported, tmp_path):
        from pcr_tta.recipes import StageSpec
        from pcr_tta.training import FINAL
        from pcr_tta.zoo import file_sha256

        run, out = exported
        assert model_card("tiny", directory=out)["training"]["init"] is None
        _, smoke = load_trained(run / FINAL)
        none = StageSpec(steps=0, lr=1e-3, batch_size=1, val_every=0, checkpoint_every=1, cpu_budget_hours=0.0)
        on = smoke.replace(init=str(run / FINAL), primary=none, joint=smoke.joint, meta=none)
        run_recipe(on, tmp_path / "on", progress=False)
        export_pretrained(tmp_path / "on", "tiny-on", tmp_path, threads=1)
        init = model_card("tiny-on", directory=tmp_path)["training"]["init"]
        assert init == {"path": str(run / FINAL), "sha256": file_sha256(run / FINAL), "modules": ["all"]}

    def test_an_unknown_or_unfinished_stage_is_refused(self, exported, tmp_path):
        run, _ = exported
        with pytest.raises(ValueError, match="stage must be one of"):
            export_pretrained(run, "x", tmp_path, stage="warmup")
        (tmp_path / "run").mkdir()
        for f in ("metrics.csv", "final.pt"):
            (tmp_path / "run" / f).write_bytes((run / f).read_bytes())
        with pytest.raises(ValueError, match="no primary-end.pt"):
            export_pretrained(tmp_path / "run", "x", tmp_path, stage="primary")

    def test_overrides_change_the_test_time_settings(self, exported):
        _, out = exported
        assert pretrained("tiny", directory=out, steps=0).config.steps == 0
        with pytest.raises(ValueError, match="unknown test-time setting.*bogus"):
            pretrained("tiny", directory=out, bogus=1)

    def test_norm_accept_and_divergence_guard_are_settings_too(self, exported):
        _, out = exported
        loaded = pretrained("tiny", directory=out, norm="batch", accept="inlier_ratio", divergence_ratio=10.0)
        assert (loaded.norm, loaded.accept, loaded.divergence_ratio) == ("batch", "inlier_ratio", 10.0)
        with pytest.raises(ValueError, match="norm must be 'frozen' or 'batch'"):
            pretrained("tiny", directory=out, norm="instance")
        with pytest.raises(ValueError, match="accept must be"):
            pretrained("tiny", directory=out, accept="always")
        with pytest.raises(ValueError, match="divergence_ratio"):
            pretrained("tiny", directory=out, divergence_ratio=0.5)
        assert pretrained("tiny", directory=out, early_exit=0.4).early_exit == 0.4
        with pytest.raises(ValueError, match="early_exit"):
            pretrained("tiny", directory=out, early_exit=2.0)

    def test_rotation_search_is_a_validated_setting(self, exported):
        _, out = exported
        assert pretrained("tiny", directory=out).rotation_search is None
        search = pretrained("tiny", directory=out, rotation_search="yaw:4").rotation_search
        assert search is not None and len(search) == 4 and search.spec == "yaw:4:z"
        with pytest.raises(ValueError, match="bad rotation search spec 'yaw:0'"):
            pretrained("tiny", directory=out, rotation_search="yaw:0")
        with pytest.raises(TypeError, match="rotation_search must be"):
            pretrained("tiny", directory=out, rotation_search=4)

    def test_max_correspondences_is_a_validated_model_setting(self, exported):
        _, out = exported
        default = pretrained("tiny", directory=out)
        assert default.model.max_correspondences == default.recipe.model.max_correspondences
        assert pretrained("tiny", directory=out, max_correspondences=50).model.max_correspondences == 50
        assert pretrained("tiny", directory=out, max_correspondences=None).model.max_correspondences is None
        for bad in (2, 1.5, True, "100"):
            with pytest.raises(ValueError, match="max_correspondences must be an integer >= 3"):
                pretrained("tiny", directory=out, max_correspondences=bad)

    def test_max_bins_is_a_validated_setting_of_models_with_a_hough_refiner(self, exported):
        _, out = exported
        with pytest.raises(ValueError, match="no Hough refiner"):
            pretrained("tiny", directory=out, max_bins=4096)
        shipped = model_card("dhvr-indoor")["test_time"]["settings"]["max_bins"]  # chosen on validation pairs
        assert pretrained("dhvr-indoor", steps=0).model.refiner.max_bins == shipped
        assert pretrained("dhvr-indoor", steps=0, max_bins=20_000).model.refiner.max_bins == 20_000
        for bad in (1, 2.5, True, "4096"):
            with pytest.raises(ValueError, match="max_bins must be an integer >= 2"):
                pretrained("dhvr-indoor", max_bins=bad)

    def test_dgr_refinements_are_validated_settings_of_dgr_models(self, exported):
        _, out = exported
        for name in ("global_refine", "icp_refine"):
            with pytest.raises(ValueError, match=f"no {name} setting"):
                pretrained("tiny", directory=out, **{name: True})
        from pcr_tta.recipes import RECIPES
        from pcr_tta.training import build_wrapper

        smoke = RECIPES["smoke"]
        wrapper = build_wrapper(smoke.replace(model=dataclasses.replace(smoke.model, backbone="dgr", head={})))
        before = wrapper.model.config
        assert not before.global_refine and not before.icp_refine  # DGR's training settings
        config = with_settings(wrapper, {"global_refine": True}, "x").model.config
        assert config.global_refine and not config.icp_refine
        assert with_settings(wrapper, {"icp_refine": True}, "x").model.config.icp_refine
        assert not before.global_refine  # a new config, the old one untouched
        for bad in (1, "true", None):
            with pytest.raises(ValueError, match="icp_refine must be True or False"):
                with_settings(wrapper, {"icp_refine": bad}, "x")

    def test_a_refused_setting_changes_nothing(self, exported):
        _, out = exported
        wrapper = pretrained("tiny", directory=out)
        from pcr_tta.zoo import with_settings

        with pytest.raises(ValueError):
            with_settings(wrapper, {"max_correspondences": 50, "lr": -1.0}, "test")
        assert wrapper.model.max_correspondences == wrapper.recipe.model.max_correspondences
        assert wrapper.config.lr == wrapper.recipe.tta.lr

    def test_the_cards_test_time_settings_replace_the_recipes_and_the_caller_has_the_last_word(
            self, exported, tmp_path):
        import shutil

        run, out = exported
        for f in out.iterdir():
            shutil.copy(f, tmp_path / f.name)
        card = json.loads((tmp_path / "tiny.json").read_text())
        card["test_time"] = {"settings": {"norm": "batch", "lr": 1e-3, "optimizer": "adam"}, "chosen_by": "test"}
        (tmp_path / "tiny.json").write_text(json.dumps(card))
        loaded = pretrained("tiny", directory=tmp_path)
        assert (loaded.norm, loaded.config.lr, loaded.config.optimizer) == ("batch", 1e-3, "adam")
        assert pretrained("tiny", directory=tmp_path, lr=5e-4, norm="frozen").config.lr == 5e-4
        # A re-export keeps the chosen settings (the weights changed, the choice is still on record).
        export_pretrained(run, "tiny", tmp_path, threads=1)
        assert model_card("tiny", directory=tmp_path)["test_time"]["settings"]["norm"] == "batch"

    def test_unknown_name_lists_what_exists(self, exported):
        _, out = exported
        with pytest.raises(ValueError, match=r"no pretrained model 'nope'; available: \['tiny'\]"):
            pretrained("nope", directory=out)

    def test_a_corrupt_weight_file_is_refused_by_its_sha256(self, exported, tmp_path):
        _, out = exported
        for f in out.iterdir():
            (tmp_path / f.name).write_bytes(f.read_bytes())
        data = bytearray((tmp_path / "tiny.pt").read_bytes())
        data[len(data) // 2] ^= 0xFF
        (tmp_path / "tiny.pt").write_bytes(bytes(data))
        with pytest.raises(PretrainedIntegrityError, match="sha256"):
            pretrained("tiny", directory=tmp_path)

    def test_missing_weights_next_to_a_card(self, exported, tmp_path):
        _, out = exported
        (tmp_path / "tiny.json").write_text((out / "tiny.json").read_text())
        with pytest.raises(PretrainedIntegrityError, match="missing"):
            pretrained("tiny", directory=tmp_path)

    def test_method_trained_runs_a_final_pt(self, exported):
        run, _ = exported
        method = build_method("trained", checkpoint=run / "final.pt", tta=False)
        pair = SyntheticPairs("object", 1, seed=5)[0]
        result = method(pair.without_ground_truth())
        assert result.transform.shape == (4, 4)
        with pytest.raises(ValueError, match="needs checkpoint"):
            build_method("trained")


def test_the_indoor_model_ships():
    # The wheel's promise (README): a checkout without it fails here instead of skipping the tests below.
    assert "pointdsc-indoor" in SHIPPED


def test_shipped_models_are_methods():
    from pcr_tta.zoo import SHIPPED_MODELS

    assert {*SHIPPED_MODELS, "trained"} <= set(available_methods())


@pytest.mark.skipif(not SHIPPED, reason="no shipped weights in this checkout")
def test_the_list_of_shipped_models_is_the_weights_folder():
    """The registry names the models from a constant (so a checkout without weights still lists them); it must
    name exactly the weights the wheel holds (pointdsc-outdoor-yaw shipped once without being a CLI method)."""
    from pcr_tta.zoo import SHIPPED_MODELS

    assert sorted(SHIPPED_MODELS) == available()


@pytest.mark.skipif(not SHIPPED, reason="no shipped weights in this checkout")
class TestShipped:
    def test_all_weights_fit_the_wheel_budget(self):
        total = sum(p.stat().st_size for p in weights_dir().iterdir())
        assert total <= 30 * 2**20, f"{total / 2**20:.1f} MiB of shipped weights (budget 30 MiB)"

    @pytest.mark.parametrize("name", SHIPPED)
    def test_card_matches_the_file_and_names_its_evaluation(self, name):
        card = model_card(name)
        assert card["bytes"] == (weights_dir() / f"{name}.pt").stat().st_size
        assert card["evaluation"] is not None, "run experiments/pretrained_eval.py to fill the card"
        assert card["evaluation"]["weights_sha256"] == card["sha256"]  # the numbers belong to these weights
        json.dumps(card)

    @pytest.mark.parametrize("name", SHIPPED)
    def test_registers_held_out_pairs_of_its_domain(self, name):
        # Six pairs of the evaluation split (seed 2: scenes never seen in training): a broken export, a wrong voxel
        # size or wrong thresholds register none. Not an accuracy check (experiments/pretrained_eval.py is, on 200
        # pairs): the first pairs are hard indoors (pointdsc-indoor registers 3 of these 6), and with three pairs a
        # model at 75 % recall would fail "2 of 3" one time in six.
        wrapper = pretrained(name)
        recipe = wrapper.recipe
        thr = PRESETS[recipe.domain.thresholds]
        ok = 0
        for pair in valid_pairs(recipe.domain.config(), 6, seed=2)[0]:
            T = wrapper.register(pair.without_ground_truth()).transform.double()
            ok += bool(rotation_error(T, pair.T_target_source) < thr.rotation_deg
                       and translation_error(T, pair.T_target_source) < thr.translation_m)
        assert ok >= 2, f"{name} registered {ok} of 6 held-out {recipe.domain.name} pairs"

    @pytest.mark.parametrize("name", SHIPPED)
    def test_confidences_are_calibrated_under_the_default_norm_policy(self, name):
        # Trained one pair per batch, the PointDSC head's BatchNorm needs per-pair statistics: with running
        # averages its logits come out offset by hundreds (sigmoid saturates, every loss on them explodes).
        wrapper = pretrained(name)
        if wrapper.recipe.model.backbone == "dhvr":
            pytest.skip("DHVR's inlier logits are pseudo logits from residuals (no network, no BatchNorm)")
        pair = valid_pairs(wrapper.recipe.domain.config(), 1, seed=2)[0][0]
        logits = wrapper.register(pair).inlier_logits
        assert float(logits.abs().median()) < 50.0, (wrapper.norm, float(logits.abs().median()))

    def test_method_refuses_a_checkpoint(self):
        with pytest.raises(ValueError, match="takes no checkpoint"):
            build_method(SHIPPED[0], checkpoint="x.pt")
