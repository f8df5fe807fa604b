"""Specification of training recipes: validation, JSON round trip, built-ins, model building."""

import dataclasses
import json

import pytest
import torch

from pcr_tta.recipes import (RECIPES, STAGES, DomainSpec, ModelSpec, StageSpec, TrainingRecipe, get_recipe,
                              with_aux_tasks)
from pcr_tta.training import build_wrapper
from pcr_tta.zoo import model_card


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_builtin_recipes_round_trip_through_json(name):
    recipe = RECIPES[name]
    again = TrainingRecipe.from_json(recipe.to_json())
    assert again == recipe
    assert again.fingerprint() == recipe.fingerprint()
    assert json.loads(recipe.to_json())["format"] == "pcr_tta.TrainingRecipe/1"


def test_save_load_and_get_recipe_by_path(tmp_path):
    path = tmp_path / "r.json"
    RECIPES["smoke"].save(path)
    assert TrainingRecipe.load(path) == RECIPES["smoke"]
    assert get_recipe(str(path)) == RECIPES["smoke"]
    assert get_recipe("pointdsc-indoor") is RECIPES["pointdsc-indoor"]


def test_required_builtins_and_stage_order():
    assert {"pointdsc-indoor", "pointdsc-outdoor", "smoke"} <= set(RECIPES)
    assert STAGES == ("primary", "joint", "meta")
    indoor, outdoor = RECIPES["pointdsc-indoor"], RECIPES["pointdsc-outdoor"]
    assert indoor.model.voxel_size == 0.05 and outdoor.model.voxel_size == 0.30
    assert indoor.domain.thresholds == "indoor" and outdoor.domain.thresholds == "outdoor"
    assert all(r.stage(s).cpu_budget_hours > 0 for r in (indoor, outdoor) for s in STAGES if r.stage(s).steps)


def test_sections_accept_dicts_and_convert_lists():
    recipe = TrainingRecipe(name="x", model={"fcgf_channels": [8, 8, 8, 8], "aux_tasks": ["byol"]},
                            primary={"steps": 3})
    assert isinstance(recipe.model, ModelSpec) and recipe.model.fcgf_channels == (8, 8, 8, 8)
    assert recipe.model.aux_tasks == ("byol",)
    assert recipe.primary == StageSpec(steps=3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"primary": {"lr": -1.0}}, "'primary'.*lr"),
        ({"joint": {"steps": 1.5}}, "'joint'.*steps must be an int"),
        ({"meta": {"stepz": 3}}, "unknown setting.*stepz"),
        ({"model": {"backbone": "rpmnet"}}, "model.backbone"),
        ({"domain": {"name": "mars"}}, "domain.name"),
        ({"domain": {"val_seed": 0, "train_seed": 0}}, "val_seed must differ"),
        ({"tta": {"norm": "group"}}, "tta.norm"),
        ({"seed": -1}, "seed must be >= 0"),
        ({"meta": {"inner_steps": 2}, "tta": {"steps": 5}}, "must equal tta.steps"),
    ],
)
def test_bad_settings_are_named(kwargs, match):
    with pytest.raises((TypeError, ValueError), match=match):
        TrainingRecipe(name="bad", **kwargs)


def test_from_dict_refuses_other_formats_and_unknown_fields():
    data = RECIPES["smoke"].to_dict()
    with pytest.raises(ValueError, match="unknown field"):
        TrainingRecipe.from_dict({**data, "epochs": 3})
    with pytest.raises(ValueError, match="not a training recipe"):
        TrainingRecipe.from_dict({**data, "format": "something/9"})
    with pytest.raises(ValueError, match="not valid JSON"):
        TrainingRecipe.from_json("{")


def test_unknown_recipe_name_lists_builtins(tmp_path):
    with pytest.raises(ValueError, match="pointdsc-indoor"):
        get_recipe("pointdsc-mars")
    with pytest.raises(ValueError, match="cannot read recipe file"):
        get_recipe(str(tmp_path / "missing.json"))


def test_fingerprint_ignores_description_only():
    smoke = RECIPES["smoke"]
    assert smoke.replace(description="other words").fingerprint() == smoke.fingerprint()
    assert smoke.replace(seed=1).fingerprint() != smoke.fingerprint()


def test_domain_spec_builds_the_shifted_domain():
    cfg = DomainSpec(name="object", overrides={"num_points": 300}, val_seed=1).config()
    assert cfg.num_points == 300 and cfg.scene == "object"
    with pytest.raises(ValueError, match="num_points"):
        DomainSpec(name="object", overrides={"num_points": -3}).config()


@pytest.mark.parametrize("backbone", ["pointdsc", "dgr", "dhvr"])
def test_build_wrapper_is_seeded_and_follows_the_spec(backbone):
    smoke = RECIPES["smoke"]
    head = smoke.model.head if backbone == "pointdsc" else {}
    recipe = smoke.replace(model={**smoke.to_dict()["model"], "backbone": backbone, "head": head})
    a, b = build_wrapper(recipe), build_wrapper(recipe)
    assert a.model.descriptor_weight == recipe.model.descriptor_weight
    assert list(a.aux_tasks) == list(recipe.model.aux_tasks)
    assert a.model.encoder.out_channels == recipe.model.feature_dim
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    other = build_wrapper(recipe.replace(seed=5)).state_dict()
    assert any(not torch.equal(sa[k], other[k]) for k in sa if sa[k].is_floating_point() and sa[k].numel() > 1)


def test_bad_head_settings_name_the_head():
    smoke = RECIPES["smoke"]
    recipe = smoke.replace(model={**smoke.to_dict()["model"], "head": {"num_leyers": 2}})
    with pytest.raises(ValueError, match="pointdsc head"):
        build_wrapper(recipe)


@pytest.mark.parametrize("kind, cls", [("knn", "KNNGraphInlierNet"), ("sparse", "DGRSparseInlierNet")])
def test_dgr_head_builds_the_inlier_network_it_names(kind, cls):
    smoke = RECIPES["smoke"]
    net = {"type": kind, "channels": [4, 4, 4, 4], "tr_channels": [4, 4, 4, 4]} if kind == "sparse" else \
        {"type": kind, "channels": 8, "k": 4}
    recipe = smoke.replace(model={**smoke.to_dict()["model"], "backbone": "dgr", "head": {"inlier_net": net}})
    recipe = TrainingRecipe.from_json(recipe.to_json())  # the widths come back as JSON lists
    inlier_net = build_wrapper(recipe).model.inlier_net
    assert type(inlier_net).__name__ == cls
    if kind == "sparse":
        assert inlier_net.net.conv1.kernel.shape[-1] == 4  # the recipe's width, not upstream's 32
    else:
        assert inlier_net.k == 4


@pytest.mark.parametrize("net, match", [
    ({"type": "mlp"}, "type 'knn' or 'sparse'"),
    ("sparse", "type 'knn' or 'sparse'"),
    ({"type": "knn", "chanels": 8}, r"\['chanels'\] do not fit the knn inlier network"),
])
def test_bad_dgr_inlier_net_is_named(net, match):
    smoke = RECIPES["smoke"]
    recipe = smoke.replace(model={**smoke.to_dict()["model"], "backbone": "dgr", "head": {"inlier_net": net}})
    with pytest.raises(ValueError, match=match):
        build_wrapper(recipe)


def test_builtin_inits_name_shipped_models_with_the_same_model_section():
    """A built-in recipe that starts from a shipped model can load it: the same model section (or, when it loads
    only some parts, the same encoder settings), weights present."""
    from pcr_tta.recipes import ENCODER_SETTINGS
    from pcr_tta.zoo import available, model_card

    inits = {name: r.init for name, r in RECIPES.items() if r.init}
    assert {"pointdsc-outdoor-aux", "dgr-indoor", "dhvr-indoor", "dgr-outdoor", "dhvr-outdoor"} <= set(inits)
    for name, init in inits.items():
        assert init in available(), (name, init)
        theirs, ours = TrainingRecipe.from_dict(model_card(init)["recipe"]).model, RECIPES[name].model
        if RECIPES[name].init_modules:
            assert all(getattr(theirs, k) == getattr(ours, k) for k in ENCODER_SETTINGS), name
        else:
            assert theirs == ours, name
            # The shipped model's primary training is not redone on its own data; a fine-tune on other data is.
            same_data = TrainingRecipe.from_dict(model_card(init)["recipe"]).domain == RECIPES[name].domain
            assert RECIPES[name].primary.steps == 0 or not same_data, name


def test_heads_on_the_shared_encoder_train_the_head_alone_first():
    """dgr-* / dhvr-*: a shipped PointDSC model's encoder and auxiliary heads (pointdsc-indoor, or the outdoor model
    with trained auxiliary heads), a fresh head, and no descriptor loss in the primary stage (upstream DGR and DHVR
    train on a fixed FCGF)."""
    for name, init in [("dgr-indoor", "pointdsc-indoor"), ("dgr6d-indoor", "pointdsc-indoor"),
                       ("dhvr-indoor", "pointdsc-indoor"), ("dgr-outdoor", "pointdsc-outdoor-aux"),
                       ("dhvr-outdoor", "pointdsc-outdoor-aux")]:
        recipe = RECIPES[name]
        assert recipe.init == init and recipe.init_modules == ("model.encoder", "aux_tasks"), name
        assert recipe.model.descriptor_weight == 0.0 and recipe.primary.steps > 0, name
        assert recipe.tta.steps > 0 and recipe.joint.steps > 0 and recipe.meta.steps > 0, name  # aux heads come trained


def test_outdoor_heads_use_the_outdoor_domain_and_dhvr_bins_scaled_to_the_voxel():
    """The outdoor heads train on the outdoor model's data and voxel; DHVR's translation bin is the same fraction
    of a voxel (0.4) in both domains, its rotation bin the same."""
    indoor, outdoor = RECIPES["dhvr-indoor"], RECIPES["dhvr-outdoor"]
    assert outdoor.domain == RECIPES["pointdsc-outdoor"].domain and outdoor.domain.thresholds == "outdoor"
    assert RECIPES["dgr-outdoor"].model.voxel_size == outdoor.model.voxel_size == 0.30
    assert "t_binsize" not in indoor.model.head  # upstream's 0.02 m
    from pcr_tta.backbones.dhvr import DHVRConfig

    default = DHVRConfig()
    ratio = outdoor.model.head["t_binsize"] / outdoor.model.voxel_size
    assert ratio == pytest.approx(default.t_binsize / indoor.model.voxel_size)
    assert outdoor.model.head["r_binsize"] == default.r_binsize


def test_init_modules_are_validated_and_kept_out_of_json_when_unset():
    smoke = RECIPES["smoke"]
    assert "init_modules" not in smoke.to_dict()
    parts = smoke.replace(init="x.pt", init_modules=["model.encoder"])
    assert parts.init_modules == ("model.encoder",) and TrainingRecipe.from_json(parts.to_json()) == parts
    with pytest.raises(ValueError, match="init is not set"):
        smoke.replace(init_modules=("model.encoder",))
    for bad in ("model.encoder", ("model.",), ("",), (3,)):
        with pytest.raises(TypeError, match="init_modules must be"):
            smoke.replace(init="x.pt", init_modules=bad)


def test_a_stage_descriptor_weight_is_validated_and_kept_out_of_json_when_unset():
    """``StageSpec.descriptor_weight`` overrides the model's for one stage; unset (None), the recipe's JSON and
    fingerprint stay as they were before the setting existed (shipped cards and checkpoints still match)."""
    smoke = RECIPES["smoke"]
    assert all("descriptor_weight" not in smoke.to_dict()[s] for s in STAGES)
    joint = smoke.replace(joint=dataclasses.replace(smoke.joint, descriptor_weight=0.5))
    assert joint.to_dict()["joint"]["descriptor_weight"] == 0.5 and joint.fingerprint() != smoke.fingerprint()
    assert TrainingRecipe.from_json(joint.to_json()) == joint
    for bad, err in ((-1.0, ValueError), (float("nan"), ValueError), (True, TypeError), ("1", TypeError)):
        with pytest.raises(err, match="descriptor_weight"):
            StageSpec(descriptor_weight=bad)
    assert RECIPES["dgr-outdoor"].fingerprint() == model_card("dgr-outdoor")["recipe_fingerprint"]


def test_dgr_outdoor_aux_continues_the_shipped_dgr_model_with_the_descriptor_loss_back():
    """Joint and meta stages on the whole shipped ``dgr-outdoor`` (its model section unchanged), FCGF's descriptor
    loss weighted 1 in both (the primary stage, head only, had it at 0)."""
    aux, dgr = RECIPES["dgr-outdoor-aux"], RECIPES["dgr-outdoor"]
    assert aux.init == "dgr-outdoor" and not aux.init_modules and aux.model == dgr.model
    assert aux.primary.steps == 0 and aux.joint.steps == dgr.joint.steps and aux.meta.steps == dgr.meta.steps
    assert dgr.joint.descriptor_weight is None and dgr.model.descriptor_weight == 0.0
    assert aux.joint.descriptor_weight == aux.meta.descriptor_weight == 1.0


def test_with_aux_tasks_keeps_a_subset_in_the_recipes_order_and_loads_only_what_both_models_hold():
    """The training-time task ablation: the model section trains fewer tasks; from a trained ``init`` the model and
    the kept tasks' modules are loaded, not the balancer (one weight per task, so it starts afresh)."""
    full = RECIPES["dgr-outdoor-aux"]  # init: the whole shipped dgr-outdoor
    rec_cc = with_aux_tasks(full, ["correspondence", "reconstruction"])
    assert rec_cc.model.aux_tasks == ("reconstruction", "correspondence")
    assert rec_cc.name == "dgr-outdoor-aux-reconstruction-correspondence"
    assert rec_cc.init == full.init and rec_cc.init_modules == ("model", "aux_tasks.reconstruction",
                                                                "aux_tasks.correspondence")
    assert dataclasses.replace(rec_cc.model, aux_tasks=full.model.aux_tasks) == full.model  # nothing else changed
    assert (rec_cc.joint, rec_cc.meta, rec_cc.tta) == (full.joint, full.meta, full.tta)
    # Named parts are narrowed to the kept tasks.
    parts = RECIPES["dgr-outdoor"]  # init_modules ("model.encoder", "aux_tasks")
    assert with_aux_tasks(parts, "byol", name="b").init_modules == ("model.encoder", "aux_tasks.byol")
    assert with_aux_tasks(RECIPES["smoke"], ["correspondence"]).init_modules == ()  # no init: nothing to load
    for bad in ((), ("reconstruction", "reconstruction"), ("entropy",)):
        with pytest.raises(ValueError, match="non-empty subset"):
            with_aux_tasks(full, bad)
