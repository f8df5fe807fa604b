"""``experiments/results.py``, the script behind docs/results.md: its conditions are well formed, a run writes
per-pair records that resume, and the page is rendered from the records alone (numbers recomputed, not stored).

The script is imported from ``experiments/``; runs here use two small pairs and a classical method so they take
seconds. The real runs (300 pairs per condition) take hours and are recorded in ``docs/results/records``.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.fixture
def results(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(EXPERIMENTS))
    mod = importlib.import_module("results")
    monkeypatch.setattr(mod, "RECORDS", tmp_path / "records")
    monkeypatch.setattr(mod, "FIGURES", tmp_path)
    monkeypatch.setattr(mod, "PAGE", tmp_path / "results.md")
    return mod


def test_every_condition_is_well_formed(results):
    import train_seeds

    from pcr_tta.metrics import PRESETS
    from pcr_tta.recipes import STAGES
    from pcr_tta.zoo import available

    for name, c in results.CONDITIONS.items():
        assert c.name == name and c.thresholds in PRESETS and c.methods[0] == "plain"
        if c.directory is None:
            assert c.model in available()
        else:  # a retrained stage: the name experiments/train_seeds.py exports it under, in the folder it uses
            assert c.stage in STAGES and c.recipe in train_seeds.RECIPES
            assert c.model == train_seeds.model_name(c.training_seed, c.stage, c.recipe)
            assert c.directory == train_seeds.WEIGHTS
            if c.family == "dgr-tasks":  # the task ablation retrains seed 0 too; its rows' other conditions
                assert c.recipe in train_seeds.ABLATIONS and c.training_seed in results.TASK_SEEDS
                assert name in results.TASK_ROWS[c.recipe.removeprefix("dgr-outdoor-aux-")][1].values()
                others = [n for _, row in results.TASK_ROWS.values() for n in row.values()]
            elif c.family == "indoor-width":  # a width variant's rows compare with the recipe's own seeds
                assert c.recipe in train_seeds.WIDTHS and c.stage == "primary" and c.training_seed != 0
                assert name in results.WIDTH_ROWS[c.recipe.removeprefix("pointdsc-indoor-")][1].values()
                others = results.WIDTH_ROWS["recipe"][1].values()
            elif c.family == "indoor-lo":  # not shipped, seed 0 trained here; compared with the shipped model
                assert c.recipe in train_seeds.OVERLAPS and c.recipe in train_seeds.SEED_ZERO
                assert c.versus is not None and results.CONDITIONS[c.versus].directory is None
                others = [c.versus]
            else:  # seed 0 is the shipped model; only a stage it does not keep is retrained
                assert c.family in results.SEED_FAMILIES and c.training_seed is not None
                if c.training_seed == 0:
                    assert c.recipe in train_seeds.SEED_ZERO and c.stage not in results.SEED_FAMILIES[c.family]["shipped"]
                others = results.SEED_FAMILIES[c.family]["shipped"].values()
            # the family's seed-0 conditions test the same pairs with the shipped models
            for shipped in others:
                o = results.CONDITIONS[shipped]
                assert (o.domain, o.knobs, o.scale, o.thresholds, o.seed) == \
                    (c.domain, c.knobs, c.scale, c.thresholds, c.seed), name
        if not c.real:
            c.domain_config()  # the shift validates its knobs
        if c.versus is not None:  # compared pair by pair: the other condition must score the very same pairs
            o = results.CONDITIONS[c.versus]
            assert (o.domain, o.knobs, o.scale, o.thresholds) == (c.domain, c.knobs, c.scale, c.thresholds), name
            assert o.model != c.model, name
        for spec in c.methods:
            kind, options = results.parse_method(spec)
            assert kind in ("plain", "tta", "random", "fpfh-ransac", "fgr"), spec


def test_parse_method(results):
    assert results.parse_method("tta") == ("tta", {})
    assert results.parse_method("tta[steps=10,lr=2.5e-4,optimizer=adam]") == (
        "tta", {"steps": 10, "lr": 2.5e-4, "optimizer": "adam"})


def _tiny(results, **kw):
    base = dict(name="tiny", title="tiny", model="pointdsc-indoor", domain="object", thresholds="indoor",
                methods=("plain", "fgr"))
    return results.Condition(**{**base, **kw})


def test_run_writes_records_resumes_and_renders(results, monkeypatch):
    cond = _tiny(results)
    monkeypatch.setitem(results.CONDITIONS, "tiny", cond)
    path = results.run_condition(cond, 1, progress=False)
    state = json.loads(path.read_text())
    assert [len(state["records"][m]) for m in cond.methods] == [1, 1]
    rec = state["records"]["plain"][0]
    assert set(rec) >= {"index", "pair", "re", "te", "success", "seconds", "fallback", "error"}
    # Resuming with more pairs keeps the first pair's records and adds only the new one.
    results.run_condition(cond, 2, progress=False)
    state2 = json.loads(path.read_text())
    assert state2["records"]["plain"][0] == rec and len(state2["records"]["fgr"]) == 2
    assert len(state2["runs"]) == 2
    page = results.render()
    assert "## tiny" in page and "| plain | 2 |" in page and "| fgr | 2 |" in page
    ok = np.array([r["success"] for r in state2["records"]["fgr"]], float)
    base = np.array([r["success"] for r in state2["records"]["plain"]], float)
    assert f"{100 * (ok.mean() - base.mean()):+.1f} [" in page  # the paired difference, recomputed
    assert (results.FIGURES / "tiny.png").is_file() and (results.FIGURES / "recall.png").is_file()
    # Records of other settings are refused instead of being mixed in.
    with pytest.raises(SystemExit, match="--fresh"):
        results.run_condition(dataclasses.replace(cond, methods=("plain", "tta")), 2, progress=False)


def test_fresh_run_for_new_weights_keeps_only_the_classical_records_of_the_same_pairs(results, monkeypatch):
    cond = _tiny(results)
    monkeypatch.setitem(results.CONDITIONS, "tiny", cond)
    path = results.run_condition(cond, 1, progress=False)
    old = json.loads(path.read_text())
    # New weights (another model) and a new method: plain is scored again, fgr (model-independent) is kept.
    new = dataclasses.replace(cond, model="pointdsc-outdoor", methods=("plain", "plain[norm=frozen]", "fgr"))
    monkeypatch.setitem(results.CONDITIONS, "tiny", new)
    state = json.loads(results.run_condition(new, 1, fresh=True, progress=False).read_text())
    assert state["records"]["fgr"] == old["records"]["fgr"]
    assert state["records"]["plain"] != old["records"]["plain"]  # scored by the new model (its own seconds)
    assert len(state["records"]["plain[norm=frozen]"]) == 1 and state["sha256"] != old["sha256"]
    assert state["carried"]["methods"] == ["fgr"] and state["carried"]["run"] == old["runs"][-1]
    assert "were kept from the run" in results.render()
    # Other pairs (another test domain) keep nothing.
    other = dataclasses.replace(new, domain="indoor-varied", knobs={"noise_std": 0.001})
    monkeypatch.setitem(results.CONDITIONS, "tiny", other)
    assert results._carry_classical(state, {**results._identity(other, 1), "records": {}}).get("carried") is None


def test_versus_compares_two_models_plain_recall_on_the_pairs_both_scored(results, monkeypatch):
    first = _tiny(results, name="first", methods=("plain",))
    second = _tiny(results, name="second", model="pointdsc-outdoor", methods=("plain",), versus="first")
    monkeypatch.setitem(results.CONDITIONS, "first", first)
    monkeypatch.setitem(results.CONDITIONS, "second", second)
    results.run_condition(first, 2, progress=False)
    state = json.loads(results.run_condition(second, 1, progress=False).read_text())
    a = json.loads((results.RECORDS / "first.json").read_text())["records"]["plain"][0]["success"]
    b = state["records"]["plain"][0]["success"]
    page = results.render()
    line = next(x for x in page.splitlines() if x.startswith("Plain `pointdsc-outdoor` against"))
    assert "on the same 1 pairs" in line  # only the pair both finished
    assert f"{100 * (float(b) - float(a)):+.1f} [" in line


def test_scaled_method_reports_translation_in_the_pairs_units(results, monkeypatch):
    """Cross-domain conditions rescale the clouds for the model and must scale its translation back."""
    import torch

    from pcr_tta.data.synthetic import make_pair
    from pcr_tta.types import RegistrationResult

    class CentroidModel:  # translation = centroid difference: scales with the clouds, like a real estimate
        config = type("C", (), {"steps": 0})()

        def register(self, pair):
            T = torch.eye(4, dtype=torch.float64)
            T[:3, 3] = (pair.target.mean(0) - pair.source.mean(0)).double()
            return RegistrationResult(transform=T, correspondences=torch.zeros(0, 2, dtype=torch.long),
                                      inlier_logits=torch.zeros(0))

    monkeypatch.setattr(results, "pretrained", lambda *a, **k: CentroidModel())
    pair = make_pair("object", 3).without_ground_truth()
    one = results.build(_tiny(results), "plain")(pair).transform
    scaled = results.build(_tiny(results, scale=6.0), "plain")(pair).transform
    assert float(one[:3, 3].norm()) > 1e-3
    assert torch.allclose(scaled, one, atol=1e-5)


def test_task_subset_keeps_the_learned_weights_and_adapts_only_what_is_left(results):
    full = results.build(_tiny(results), "tta").wrapper
    lam = dict(zip(full.balancer.names, full.balancer.weights().tolist()))
    w = results.build(_tiny(results), "tta[tasks=reconstruction]").wrapper
    assert list(w.aux_tasks) == ["reconstruction"] and not w.balancer.learnable
    assert w.balancer.weights().tolist() == pytest.approx([lam["reconstruction"]])
    assert not any(n.startswith(("aux_tasks.byol", "aux_tasks.correspondence")) for n in w.adapt_names)
    assert any(n.startswith("aux_tasks.reconstruction") for n in w.adapt_names)
    uniform = results.build(_tiny(results), "tta[lambda=uniform]").wrapper
    assert uniform.balancer.weights().tolist() == pytest.approx([1 / 3] * 3) and not uniform.balancer.learnable
    norm = results.build(_tiny(results), "tta[adapt=norm]").wrapper
    assert norm.adapt_names == norm.parameter_groups()["norm"]
    with pytest.raises(SystemExit, match="unknown task"):
        results.build(_tiny(results), "tta[tasks=colour]")


def test_multiway_records_and_render(results, monkeypatch):
    cond = results.MultiwayCondition("mw", "tiny multiway", "pointdsc-indoor", "indoor-varied", "indoor",
                                     ("plain", "fgr"), trajectories=1, fragments=3)
    monkeypatch.setitem(results.MULTIWAY, "mw", cond)
    path = results.run_multiway(cond, 1, progress=False)
    state = json.loads(path.read_text())
    (traj,) = state["trajectories"]
    for m in ("plain", "fgr"):
        rec = traj["methods"][m]
        assert rec["error"] == "" and rec["ate_m"] >= 0 and len(rec["edges"]) == 3  # 3 fragments: all 3 pairs
    page = results.render()
    assert "## mw" in page and "| plain | 1 |" in page and "| fgr | 1 |" in page
    ate = 100 * (traj["methods"]["fgr"]["ate_m"] - traj["methods"]["plain"]["ate_m"])
    assert f"{ate:+.1f} [" in page  # the paired difference of one trajectory, recomputed


def test_unrun_conditions_are_listed_with_their_command(results):
    page = results.render()
    assert "## Not run yet" in page
    for name in [*results.CONDITIONS, *results.MULTIWAY]:
        assert f"python experiments/results.py run {name}" in page


def _records(successes, seconds=1.0, fallback=""):
    return [{"index": i, "success": bool(s), "re": 1.0, "te": 0.01, "seconds": seconds, "fallback": fallback}
            for i, s in enumerate(successes)]


def test_findings_count_conditions_by_the_paired_interval_and_compare_variants_with_the_default(results):
    """The sentences under the headline are computed: a condition 'helps' only when the paired interval excludes
    0, real pairs are reported apart, variants are compared with ``tta`` on the same pairs."""
    n = 200
    plain = [1] * 100 + [0] * 100
    gains = plain[:100] + [1] * 40 + [0] * 60  # +20 points, never loses a pair: interval above 0
    same = list(plain)
    recs = {"indoor": {"plain": _records(plain), "tta": _records(gains, 5.0),
                       "tta[steps=1]": _records(same, 2.0)},
            "indoor-noisy": {"plain": _records(plain), "tta": _records(same, 4.0, fallback="diverged")},
            "real-3dmatch": {"plain": _records([1, 1, 0]), "tta": _records([1, 1, 1])}}
    summ = {c: {m: results._summary(r, None if m == "plain" else v["plain"]) for m, r in v.items()}
            for c, v in recs.items()}
    text = "\n".join(results.findings(summ, recs))
    assert "2 synthetic condition(s) (ablations and controls, which re-test other conditions' pairs, apart): helps in 1 (indoor), hurts in 0, " \
        "no measurable effect in 1 (indoor-noisy)" in text
    assert "+20.0 points" in text and f"of {2 * n}" in text
    assert "4.5x plain's (4.0x to 5.0x" in text
    assert f"kept the unadapted weights on {n} of {2 * n} pairs" in text
    assert "real-3dmatch" in text and "1 gained / 0 lost of 3" in text
    # steps=1 matches plain, so it is 20 points below the default on these pairs, beyond noise
    assert "none beats it beyond noise; 1 are worse beyond noise (`tta[steps=1]` in indoor)" in text
    assert "| [indoor](#indoor) | `tta[steps=1]` | 200 | 50.0 | -20.0 [" in text and "| 0 / 40 | 2.00 (2.00) / 5.00 (5.00) | 0 |" in text
    # an ablation condition re-tests indoor's pairs: not counted again
    recs["indoor-steps"] = recs["indoor"]
    summ["indoor-steps"] = summ["indoor"]
    assert "2 synthetic condition(s)" in "\n".join(results.findings(summ, recs))
    assert results.findings({"outdoor": {"plain": summ["indoor"]["plain"]}}, {}) == []


def test_seeds_section_compares_seeds_and_components_on_the_pairs_all_of_them_finished(results):
    """Seed 0 is the shipped model (``indoor``); retrained seeds add rows; across seeds and components the
    outcomes are averaged per pair over seeds, on the pairs every row finished (here pair 4 is missing once)."""
    recs = {"indoor": {"plain": _records([1, 1, 0, 0, 1]), "tta": _records([1, 1, 1, 0, 1])},
            "indoor-seed1": {"plain": _records([1, 0, 0, 0, 1]), "tta": _records([1, 0, 0, 0, 1])},
            "indoor-seed1-joint": {"plain": _records([1, 1, 1, 0, 1]), "tta": _records([1, 1, 1, 1, 1])},
            "indoor-seed1-primary": {"plain": _records([0, 0, 0, 0])},
            "indoor-seed2": {"plain": _records([1, 1, 1, 1, 0]), "tta": _records([1, 1, 1, 1, 0])}}
    text = "\n".join(results.seeds_section(recs))
    # each row on its own pairs
    assert "| 0 (shipped) | meta | 5 | 60.0 [" in text and "| 80.0 | +20.0 [" in text and "| 1 / 0 | [indoor](#indoor) |" in text
    assert "| 1 | primary | 4 | 0.0 [0.0, 0.0] | — | — | — | [indoor-seed1-primary](#indoor-seed1-primary) |" in text
    # across seeds: the 5 pairs all meta rows finished
    assert "**Across 3 training seeds** (0, 1, 2; the meta-trained models, the 5 pairs all of them finished)" in text
    assert "(seeds 60.0, 40.0, 80.0), TTA − plain per seed +20.0, +0.0, +0.0 points; averaged over the seeds +6.7 [" in text
    assert "spread of plain RR between seeds, 40.0 points" in text
    # components: only seed 1 has every stage; 4 pairs (the primary row lacks pair 4)
    assert "averaged over training seed(s) 1 (those with every stage), per pair, then over the 4 pairs" in text
    assert "| primary (no auxiliary training) | 0.0 | — | — |" in text
    assert "| joint, no TTA | 75.0 | +75.0 [" in text and "| joint + TTA | 100.0 | +100.0 [+100.0, +100.0] | helps |" in text
    assert "| meta-auxiliary + TTA | 25.0 | +25.0 [" in text
    # nothing retrained yet: no section
    assert results.seeds_section({"indoor": recs["indoor"]}) == []
    assert "### Outdoor" not in text


def test_seeds_section_outdoor_family_pairs_the_primary_and_the_aux_model_with_their_seeds(results):
    """Outdoor's seed 0 is two shipped models: ``outdoor`` (primary only, no TTA) and ``outdoor-aux`` (meta, TTA);
    the across-seeds line is plain-only at the primary stage and paired at the meta stage."""
    recs = {"outdoor": {"plain": _records([1, 1, 1, 0])},
            "outdoor-aux": {"plain": _records([1, 1, 1, 1]), "tta": _records([1, 1, 1, 1])},
            "outdoor-seed1-primary": {"plain": _records([1, 1, 0, 0])},
            "outdoor-seed1": {"plain": _records([1, 1, 0, 1]), "tta": _records([1, 1, 1, 1])},
            "outdoor-seed2-primary": {"plain": _records([1, 1, 1, 1])}}
    text = "\n".join(results.seeds_section(recs))
    assert "### Outdoor" in text and "### Indoor" not in text
    assert ("`python experiments/train_seeds.py --recipe pointdsc-outdoor --seeds 1 2`, then "
            "`python experiments/train_seeds.py --recipe pointdsc-outdoor-aux --seeds 1 2`") in text
    assert "| 0 (shipped) | primary | 4 | 75.0 [" in text and "[outdoor](#outdoor) |" in text
    assert "| 0 (shipped) | meta | 4 | 100.0 [100.0, 100.0] | 100.0 | +0.0 [+0.0, +0.0] | 0 / 0 | [outdoor-aux](#outdoor-aux) |" in text
    assert "| 1 | meta | 4 | 75.0 [" in text and "| 1 / 0 | [outdoor-seed1](#outdoor-seed1) |" in text
    assert ("**Across 3 training seeds** (0, 1, 2; the primary-trained models, the 4 pairs all of them finished): "
            "plain RR 75.0 % on average (seeds 75.0, 50.0, 100.0); the spread between seeds, 50.0 points") in text
    assert ("**Across 2 training seeds** (0, 1; the meta-trained models, the 4 pairs all of them finished): plain RR "
            "87.5 % on average (seeds 100.0, 75.0), TTA − plain per seed +0.0, +25.0 points") in text
    assert "**Components**" not in text  # no seed has every stage (seed 1 lacks joint)
    # the limits sentence names what was retrained
    limit = results._seed_limit({"outdoor-seed1": {}, "indoor-seed2": {}})
    assert "the indoor recipe was trained again with seed(s) 2, the outdoor recipes were trained again with seed(s) 1" in limit
    assert "the outdoor recipes were not" in results._seed_limit({"indoor-seed1": {}})


def test_train_command_of_a_retrained_condition_trains_what_it_continues_first(results):
    assert results._train_command(results.CONDITIONS["indoor-seed1"]) == "python experiments/train_seeds.py --seeds 1"
    assert results._train_command(results.CONDITIONS["outdoor-seed2-primary"]) == \
        "python experiments/train_seeds.py --recipe pointdsc-outdoor --seeds 2"
    assert results._train_command(results.CONDITIONS["outdoor-seed2-joint"]) == (
        "python experiments/train_seeds.py --recipe pointdsc-outdoor --seeds 2 && "
        "python experiments/train_seeds.py --recipe pointdsc-outdoor-aux --seeds 2")


def test_tasks_section_compares_each_task_set_with_no_auxiliary_training_and_with_all_three(results):
    """Each row averages its seeds per pair and compares the same seeds and pairs; rows not run say so."""
    recs = {"dgr-outdoor": {"plain": _records([0, 0, 1, 1])},
            "dgr-outdoor-seed1": {"plain": _records([0, 1, 1, 1])},
            "dgr-outdoor-aux": {"plain": _records([1, 1, 1, 1]), "tta": _records([1, 1, 1, 1])},
            "dgr-outdoor-seed1-meta": {"plain": _records([1, 1, 1, 1]), "tta": _records([1, 1, 1, 0])},
            "dgr-tasks-rec-seed0": {"plain": _records([1, 0, 1, 1]), "tta": _records([1, 1, 1, 1])},
            "dgr-tasks-rec-seed1": {"plain": _records([1, 1, 1, 1, 1]), "tta": _records([1, 1, 1, 1, 1])},
            "dgr-tasks-none-seed0": {"plain": _records([0, 0, 1, 1])}}
    text = "\n".join(results.tasks_section(recs))
    assert "python experiments/train_seeds.py --recipe dgr-outdoor-aux-rec --seeds 0 1 2" in text
    # rec: seeds 0 and 1 on the 4 pairs all of them (and both seeds of the other rows) scored
    assert "| reconstruction | 0, 1 | 4 | 87.5 (75.0, 100.0) | +25.0 [" in text
    rec = next(line for line in text.splitlines() if line.startswith("| reconstruction |"))
    assert "| -12.5 [" in rec and rec.endswith("| +12.5 [+0.0, +37.5] |")
    # the control: seed 0 only, plain only; equal to primary on every pair
    none = next(line for line in text.splitlines() if line.startswith("| none: "))
    assert "| 0 | 4 | 50.0 (50.0) | +0.0 [+0.0, +0.0] (no measurable effect) | -50.0 [" in none and none.endswith("| — |")
    assert "| reconstruction + correspondence | — | — | not run yet | — | — | — |" in text
    # the reference rows compare with each other
    assert "| 0, 1 | 4 | 62.5 (50.0, 75.0) | — | -37.5 [" in text  # primary: its "- no aux." cell is itself
    assert results.tasks_section({k: v for k, v in recs.items() if not k.startswith("dgr-tasks")}) == []


def test_width_recipes_change_only_the_encoders_widths_and_train_the_primary_stage(results):
    train_seeds = importlib.import_module("train_seeds")
    from pcr_tta.recipes import get_recipe

    full = get_recipe("pointdsc-indoor")
    for name, (channels, tr_channels) in train_seeds.WIDTHS.items():
        r = train_seeds.get_training_recipe(name)
        assert r.name == name and train_seeds.base_recipe(name) == "pointdsc-indoor"
        assert (r.model.fcgf_channels, r.model.fcgf_tr_channels) == (channels, tr_channels)
        assert dataclasses.replace(r.model, fcgf_channels=full.model.fcgf_channels,
                                   fcgf_tr_channels=full.model.fcgf_tr_channels) == full.model
        assert (r.domain, r.primary, r.seed, r.init) == (full.domain, full.primary, full.seed, full.init)
        assert train_seeds.SHIPPED_STAGE[name] == "primary"
    assert train_seeds.WIDTHS["pointdsc-indoor-fcgf"] == ((32, 64, 128, 256), (64, 64, 64, 128))  # FCGF's release
    assert results._train_command(results.CONDITIONS["indoor-width-half-seed1"]) == \
        "python experiments/train_seeds.py --recipe pointdsc-indoor-half --seeds 1"


def test_widths_section_compares_each_width_with_the_recipes_widths_of_the_same_seeds(results):
    recs = {"indoor-seed1-primary": {"plain": _records([1, 1, 0, 0])},
            "indoor-seed2-primary": {"plain": _records([1, 1, 1, 0])},
            "indoor-width-half-seed1": {"plain": _records([1, 0, 0, 0])}}
    text = "\n".join(results.widths_section(recs))
    assert "python experiments/train_seeds.py --recipe pointdsc-indoor-half --seeds 1" in text
    half = next(line for line in text.splitlines() if line.startswith("| half the recipe's |"))
    # seed 1 only, against the recipe's seed 1 (not its seed 2) on the same 4 pairs
    assert "| (8, 16, 32, 32) / (16, 16, 16, 32) |" in half and "| 1 | 4 | 25.0 (25.0) | -25.0 [" in half
    assert "(no measurable difference)" in half
    recipe = next(line for line in text.splitlines() if line.startswith("| the recipe's (shipped) |"))
    assert "| 1, 2 | 4 | 62.5 (50.0, 75.0) | — |" in recipe
    assert "| FCGF's official | (32, 64, 128, 256) / (64, 64, 64, 128) |" in text and "not run yet" in text
    assert results.widths_section({k: v for k, v in recs.items() if "width" not in k}) == []


def test_ablation_recipes_vary_the_shipped_dgr_recipe_and_train_seed_zero_too(results):
    train_seeds = importlib.import_module("train_seeds")
    from pcr_tta.recipes import get_recipe

    full = get_recipe("dgr-outdoor-aux")
    rec = train_seeds.get_training_recipe("dgr-outdoor-aux-rec")
    assert rec.name == "dgr-outdoor-aux-rec" and rec.model.aux_tasks == ("reconstruction",)
    assert (rec.joint, rec.meta) == (full.joint, full.meta) and rec.init == "dgr-outdoor"
    none = train_seeds.get_training_recipe("dgr-outdoor-aux-none")
    assert none.model == full.model and none.joint.aux_weight == none.meta.aux_weight == 0.0
    assert none.meta.inner_steps == none.tta.steps == 0 and none.joint.steps == full.joint.steps
    assert dataclasses.replace(none.meta, aux_weight=1.0, inner_steps=5) == full.meta
    assert all(train_seeds.CONTINUES[r] == "dgr-outdoor" and r in train_seeds.SHIPPED_TEST_TIME
               for r in train_seeds.ABLATIONS)
    assert train_seeds.base_recipe("dgr-outdoor-aux-rec-cc") == "dgr-outdoor-aux"
    # seed 0 continues the shipped dgr-outdoor, other seeds their own dgr-outdoor run
    assert results._train_command(results.CONDITIONS["dgr-tasks-rec-seed0"]) == \
        "python experiments/train_seeds.py --recipe dgr-outdoor-aux-rec --seeds 0"
    assert results._train_command(results.CONDITIONS["dgr-tasks-none-seed1"]) == (
        "python experiments/train_seeds.py --recipe dgr-outdoor --seeds 1 && "
        "python experiments/train_seeds.py --recipe dgr-outdoor-aux-none --seeds 1")


def test_train_seeds_refuses_a_continuation_whose_first_run_has_not_finished(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(EXPERIMENTS))
    train_seeds = importlib.import_module("train_seeds")
    monkeypatch.setattr(train_seeds, "RUNS", tmp_path)
    with pytest.raises(SystemExit, match="continues pointdsc-outdoor's run, which has not finished"):
        train_seeds.main(["--recipe", "pointdsc-outdoor-aux", "--seeds", "1"])
    with pytest.raises(SystemExit, match="seed 0 is the shipped model"):
        train_seeds.main(["--recipe", "pointdsc-outdoor", "--seeds", "0"])
    assert train_seeds.run_dir(3) == tmp_path / "seed3"  # the indoor runs keep their folder name
    assert train_seeds.run_dir(3, "pointdsc-outdoor") == tmp_path / "pointdsc-outdoor-seed3"


def test_train_seeds_trains_a_shipped_stage_only_and_gives_it_the_shipped_test_time_settings(monkeypatch, tmp_path):
    """dgr-outdoor ships its primary stage: its seeds train that stage alone, and their exports take the shipped
    card's test-time settings (GlobalRegistration + ICP), marked as chosen on seed 0."""
    monkeypatch.syspath_prepend(str(EXPERIMENTS))
    train_seeds = importlib.import_module("train_seeds")
    from pcr_tta.recipes import get_recipe
    from pcr_tta.zoo import model_card

    assert train_seeds.SHIPPED_STAGE["dgr-outdoor"] == "primary"
    recipe = train_seeds.up_to(get_recipe("dgr-outdoor").replace(seed=1), "primary")
    assert recipe.primary == get_recipe("dgr-outdoor").primary and recipe.joint.steps == recipe.meta.steps == 0
    card = tmp_path / "dgr-outdoor-s1-primary.json"
    card.write_text(json.dumps({"name": "dgr-outdoor-s1-primary", "test_time": None}))
    train_seeds.shipped_test_time(card, "dgr-outdoor")
    shipped = model_card("dgr-outdoor")["test_time"]
    written = json.loads(card.read_text())
    assert written["name"] == "dgr-outdoor-s1-primary"
    assert written["test_time"]["settings"] == shipped["settings"] == {"global_refine": True, "icp_refine": True}
    assert "training seed 0" in written["test_time"]["chosen_by"]


def test_records_keep_the_solver_a_model_names_and_the_page_counts_them(results, monkeypatch):
    """A model that says which solver gave its transform (DGR: weighted Procrustes or its safeguard RANSAC) has it
    recorded per pair, and the condition's section counts them per method; a model that says nothing adds no key."""
    from pcr_tta.data.synthetic import valid_pairs
    from pcr_tta.metrics import PRESETS
    from pcr_tta.types import RegistrationResult

    pair = valid_pairs("object", 1, seed=0)[0][0]
    empty = torch.zeros(0, 2, dtype=torch.long)

    def model(solver):
        def fn(p):
            extras = {"solver": solver} if solver is not None else {}
            return RegistrationResult(torch.eye(4), empty, torch.zeros(0), extras=extras)
        return fn

    thr = PRESETS["indoor"]
    assert results._score(model("safeguard_ransac"), pair, thr)["solver"] == "safeguard_ransac"
    assert "solver" not in results._score(model(None), pair, thr)
    assert "solver" not in results._score(model(torch.tensor(1.0)), pair, thr)  # only names are kept

    cond = _tiny(results)
    monkeypatch.setitem(results.CONDITIONS, "tiny", cond)
    path = results.run_condition(cond, 2, progress=False)
    state = json.loads(path.read_text())
    state["records"]["plain"][0]["solver"] = "safeguard_ransac"
    state["records"]["plain"][1]["solver"] = "procrustes"
    path.write_text(json.dumps(state))
    page = results.render()
    assert "Solver per pair (the model's `extras['solver']`): plain: `procrustes` 1, `safeguard_ransac` 1." in page


def test_seed_zero_trained_again_is_compared_with_the_shipped_weights_and_the_page_says_so(results, tmp_path):
    """``train_seeds.py --recipe dgr-outdoor-aux --seeds 0`` runs the shipped run again (for its joint stage); it
    counts the exported tensors equal to the shipped model's, the condition keeps that with its records, and the
    seeds section reports it."""
    import shutil

    import train_seeds

    from pcr_tta.zoo import weights_dir

    for name in ("dgr-outdoor", "dgr-outdoor-aux"):
        for ext in (".pt", ".json"):
            shutil.copy(weights_dir() / f"{name}{ext}", tmp_path / f"{name}{ext}")
    same = train_seeds.compare_with_shipped(tmp_path / "dgr-outdoor-aux.json", "dgr-outdoor-aux")
    assert same == {"model": "dgr-outdoor-aux", "tensors": 188, "equal": 188}
    other = train_seeds.compare_with_shipped(tmp_path / "dgr-outdoor.json", "dgr-outdoor-aux")
    assert other["tensors"] == 188 and other["equal"] < 188
    assert json.loads((tmp_path / "dgr-outdoor.json").read_text())["reproduces"] == other

    (tmp_path / "dgr-outdoor-aux-s0-meta.json").write_text(json.dumps({"reproduces": same}))
    cond = dataclasses.replace(results.CONDITIONS["dgr-outdoor-seed0-joint"], weights=str(tmp_path))
    assert results._reproduces(cond) == [{**same, "stage": "meta"}]
    assert results._reproduces(results.CONDITIONS["dgr-outdoor-seed1-joint"]) == []
    recs = {"dgr-outdoor": {"plain": _records([1, 0]), "tta": _records([1, 0])},
            "dgr-outdoor-seed0-joint": {"plain": _records([1, 1]), "tta": _records([1, 1])}}
    text = "\n".join(results.seeds_section(recs, {"dgr-outdoor-seed0-joint": {"reproduces": results._reproduces(cond)}}))
    assert ("**Seed 0 trained again** (`python experiments/train_seeds.py --recipe dgr-outdoor-aux --seeds 0`, for its "
            "joint stage): its meta export equals the shipped `dgr-outdoor-aux` in 188 of 188 tensors, bit for bit, so "
            "that run is the shipped one.") in text
    assert "| 0 | joint | 2 |" in text and "| 0 (shipped) | primary | 2 |" in text  # the joint row is not shipped


def test_randomised_update_keeps_each_tensors_update_size_and_draws_a_new_direction(results):
    g = torch.Generator().manual_seed(0)
    live = {"a": torch.randn(4, 5, generator=g), "b": torch.randn(3, generator=g), "c": torch.randn(2, generator=g)}
    adapted = {"a": live["a"] + 0.01 * torch.randn(4, 5, generator=g), "b": live["b"] + 0.5, "c": live["c"].clone()}
    before = {k: v.clone() for k, v in {**live, **{f"x{k}": v for k, v in adapted.items()}}.items()}
    out = results.randomised_update(live, adapted, torch.Generator().manual_seed(1))
    again = results.randomised_update(live, adapted, torch.Generator().manual_seed(1))
    other = results.randomised_update(live, adapted, torch.Generator().manual_seed(2))
    for k in ("a", "b"):
        step, rnd = adapted[k] - live[k], out[k] - live[k]
        assert float(rnd.norm()) == pytest.approx(float(step.norm()), rel=1e-5)
        assert float(torch.nn.functional.cosine_similarity(rnd.flatten(), step.flatten(), dim=0)) < 0.9
        assert torch.equal(out[k], again[k]) and not torch.equal(out[k], other[k])
        assert out[k].data_ptr() not in (live[k].data_ptr(), adapted[k].data_ptr())
    assert torch.equal(out["c"], live["c"])  # not moved by TTA, not moved here
    for k, v in {**live, **{f"x{k}": v for k, v in adapted.items()}}.items():
        assert torch.equal(v, before[k])


def test_random_control_adapts_then_registers_with_a_random_update_and_the_page_compares_it_with_tta(
        results, monkeypatch):
    from pcr_tta.data.synthetic import valid_pairs

    cond = _tiny(results, methods=("plain", "tta", "random"))
    run = results.build(cond, "random")
    pair = valid_pairs("object", 1, seed=0)[0][0].without_ground_truth()
    wrapper = run.wrapper
    seen = {}
    register = wrapper.register

    def spy(p, target=None, params=None):
        seen["params"] = params
        return register(p, target, params)

    monkeypatch.setattr(wrapper, "register", spy)
    result = run(pair)
    adapted = wrapper.adapt(pair).params
    live = dict(wrapper.named_parameters())
    assert seen["params"] is not None and set(seen["params"]) == set(adapted)
    # Exactly randomised_update of TTA's own adaptation, with noise seeded by the pair's name.
    import zlib

    g = torch.Generator().manual_seed(zlib.crc32(pair.meta["name"].encode()))
    expected = results.randomised_update(live, adapted, g)
    assert all(torch.equal(seen["params"][n], expected[n]) for n in expected)
    assert any(not torch.equal(seen["params"][n], adapted[n]) for n in expected)
    assert result.extras["tta"].accepted and torch.isfinite(result.transform).all()

    monkeypatch.setitem(results.CONDITIONS, "tiny", cond)
    results.run_condition(cond, 2, progress=False)
    page = results.render()
    assert "TTA against `random` on the same 2 pairs:" in page and "| random | 2 |" in page
    assert "independent choices would share" in page

    # A rounding control on the same pairs is compared with that condition's TTA records.
    rounding = _tiny(results, name="tiny-threads", methods=("plain", "plain[threads=2]"))
    monkeypatch.setitem(results.CONDITIONS, "tiny-threads", rounding)
    results.run_condition(rounding, 2, progress=False)
    page = results.render()
    assert "`plain[threads=2]` against TTA on the same 2 pairs ([tiny](#tiny)): Pairs whose outcome differs from " \
           "plain: `plain[threads=2]` " in page


def test_moved_sentence_counts_pairs_each_perturbation_moves_and_their_chance_overlap(results):
    line = results._moved_sentence("A", {1, 2, 3, 4}, "B", {3, 4, 5}, 20)
    assert line == ("Pairs whose outcome differs from plain: A 4, B 3, both 2 (independent choices would share 0.6 "
                    "on average).")


def test_threads_option_runs_the_model_on_that_many_threads_and_restores_the_count(results, monkeypatch):
    from pcr_tta.data.synthetic import valid_pairs

    run = results.build(_tiny(results), "plain[threads=2]")
    seen = []
    register = run.wrapper.register
    monkeypatch.setattr(run.wrapper, "register", lambda p: seen.append(torch.get_num_threads()) or register(p))
    before = torch.get_num_threads()
    run(valid_pairs("object", 1, seed=0)[0][0].without_ground_truth())
    assert seen == [2] and torch.get_num_threads() == before
    for bad in ("0", "1.5", "true"):
        with pytest.raises(SystemExit, match="threads"):
            results.build(_tiny(results), f"plain[threads={bad}]")


def test_overlap_section_compares_the_low_overlap_model_with_the_shipped_one_on_the_same_pairs(results):
    recs = {"indoor-lowoverlap": {"plain": _records([1, 0, 0, 0, 0, 1])},
            "indoor-lo-lowoverlap": {"plain": _records([1, 1, 1, 0, 0]), "tta": _records([1, 1, 1, 1, 0])}}
    text = "\n".join(results.overlap_section(recs))
    assert "python experiments/train_seeds.py --recipe pointdsc-indoor-lo --seeds 0" in text
    row = next(line for line in text.splitlines() if "[indoor-lo-lowoverlap](#indoor-lo-lowoverlap)" in line)
    # only the 5 pairs both finished: shipped 1 of 5, retrained 3 of 5, two gained, none lost
    assert "| meta | 0 | 5 | 20.0 | 60.0 | +40.0 [" in row and "| 2 / 0 |" in row and "| +20.0 [" in row
    assert "averaged per pair" not in text  # one seed: no across-seeds row
    assert results.overlap_section({"indoor-lo-lowoverlap": recs["indoor-lo-lowoverlap"]}) == []
    # a second seed on pairs 0-3 only: the across-seeds row averages the two seeds on the 4 pairs both finished
    recs["indoor-lo-lowoverlap-seed1"] = {"plain": _records([0, 1, 0, 0])}
    text = "\n".join(results.overlap_section(recs))
    both = next(line for line in text.splitlines() if "averaged per pair" in line)
    assert "| meta | 0, 1, averaged per pair | 4 | 25.0 | 50.0 | +25.0 [" in both


def test_low_overlap_recipe_changes_only_the_overlap_and_fine_tunes_the_shipped_model(results):
    train_seeds = importlib.import_module("train_seeds")
    from pcr_tta.recipes import get_recipe

    base = get_recipe("pointdsc-indoor")
    lo = train_seeds.get_training_recipe("pointdsc-indoor-lo")
    assert lo.init == "pointdsc-indoor" and lo.init_modules == ()
    assert lo.domain.config().overlap_range == (0.1, 0.9) and base.domain.config().overlap_range == (0.3, 0.9)
    assert dataclasses.replace(lo.domain, overrides=base.domain.overrides) == base.domain
    assert (lo.model, lo.joint, lo.meta, lo.tta) == (base.model, base.joint, base.meta, base.tta)
    assert lo.primary.steps == 300 and lo.primary.lr < base.primary.lr
    assert "pointdsc-indoor-lo" in train_seeds.SEED_ZERO
