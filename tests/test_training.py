"""Specification of the training runner (run_recipe), the primary trainer phase and the ``train`` command."""

import argparse
import csv
import dataclasses
import math

import pytest
import torch

from helpers import surface_pair, tiny_wrapper
from pcr_tta import MetaAuxTrainer
from pcr_tta.geometry import InsufficientPointsError, apply_transform
from pcr_tta.recipes import RECIPES, STAGES, TrainingRecipe
from pcr_tta.train_cli import EXIT_STOPPED, add_train_parser, run_train
from pcr_tta.training import augment_pair, load_trained, run_recipe, training_batch, validate
from pcr_tta.types import RegistrationResult

SMOKE = RECIPES["smoke"]


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    return run_recipe(SMOKE, out, progress=False)


class TestPrimaryPhase:
    def test_primary_step_trains_the_model_not_the_aux_heads(self):
        tr = MetaAuxTrainer(tiny_wrapper(120), joint_lr=1e-2)
        before = {n: p.detach().clone() for n, p in tr.wrapper.named_parameters()}
        rec = tr.primary_step([surface_pair(i, n=120) for i in range(2)])
        assert rec["phase"] == "primary" and rec["pairs"] == 2 and math.isnan(rec["aux_loss"])
        changed = {n for n, p in tr.wrapper.named_parameters() if not torch.equal(p, before[n])}
        assert any(n.startswith("model.") for n in changed)
        assert not any(n.startswith(("aux_tasks.", "balancer.")) for n in changed)

    def test_primary_checkpoint_resumes(self, tmp_path):
        # Before the primary phase existed, load_checkpoint refused phase "primary".
        batch = [surface_pair(0, n=120)]
        tr = MetaAuxTrainer(tiny_wrapper(120))
        tr.primary_step(batch)
        tr.save_checkpoint(tmp_path / "c.pt")
        other = MetaAuxTrainer(tiny_wrapper(120))
        other.load_checkpoint(tmp_path / "c.pt")
        assert other.phase == "primary" and other.step == 1
        tr.primary_step(batch)
        other.primary_step(batch)
        for (n, a), (_, b) in zip(tr.wrapper.named_parameters(), other.wrapper.named_parameters()):
            assert torch.equal(a, b), n


class TestRun:
    def test_smoke_recipe_runs_all_three_stages(self, full_run):
        assert full_run.finished and full_run.stopped_by is None and full_run.stage == "meta"
        rows = read_csv(full_run.out_dir / "metrics.csv")
        assert [r["stage"] for r in rows] == [s for s in STAGES for _ in range(SMOKE.stage(s).steps)]
        assert [int(r["global_step"]) for r in rows] == list(range(1, len(rows) + 1))
        assert all(math.isfinite(float(r["primary_loss"])) for r in rows)
        assert all(math.isfinite(float(r["aux_loss"])) for r in rows if r["stage"] != "primary")
        assert {"lambda_reconstruction", "lambda_correspondence"} <= set(rows[0])

    def test_loss_curve_png_is_written(self, full_run):
        data = (full_run.out_dir / "loss_curve.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000

    def test_validation_recall_every_n_steps_and_after_each_stage(self, full_run):
        val = read_csv(full_run.out_dir / "validation.csv")
        # primary: val_every=2 with 3 steps -> steps 2 and 3; joint and meta: after their last step.
        assert [(v["stage"], int(v["step"])) for v in val] == [("primary", 2), ("primary", 3), ("joint", 2), ("meta", 2)]
        for v in val:
            assert 0.0 <= float(v["recall"]) <= 1.0 and int(v["pairs"]) == SMOKE.domain.val_pairs

    def test_final_weights_load_into_a_ready_wrapper(self, full_run):
        wrapper, recipe = load_trained(full_run.out_dir / "final.pt")
        assert recipe == SMOKE
        trained = full_run.wrapper.state_dict()
        assert all(torch.equal(v, trained[k]) for k, v in wrapper.state_dict().items())
        assert wrapper.config.steps == SMOKE.tta.steps

    def test_each_stage_keeps_its_own_end_weights(self, full_run):
        from pcr_tta.training import STAGE_END

        ends = {stage: load_trained(full_run.out_dir / STAGE_END.format(stage=stage))[0].state_dict()
                for stage in ("primary", "joint", "meta")}
        final = full_run.wrapper.state_dict()
        assert all(torch.equal(v, final[k]) for k, v in ends["meta"].items())
        # A later stage's steps changed the weights; the earlier snapshot still holds that stage's result.
        assert any(not torch.equal(v, final[k]) for k, v in ends["primary"].items())
        state = torch.load(full_run.out_dir / STAGE_END.format(stage="primary"), weights_only=True)
        assert state["validation"]["stage"] == "primary"

    def test_joint_and_meta_end_with_norm_statistics_of_full_clouds(self, full_run):
        # The final running statistics are those re-estimated on the fixed recalibration pairs, whatever the
        # auxiliary passes did to them during the stage.
        from pcr_tta.data.synthetic import SyntheticPairs
        from pcr_tta.training import recalibrate_norm, recalibration_pairs

        wrapper, recipe = load_trained(full_run.out_dir / "final.pt")
        bns = [m for m in wrapper.model.encoder.modules() if isinstance(m, torch.nn.BatchNorm1d)]
        before = [m.running_mean.clone() for m in bns]
        pool = SyntheticPairs(recipe.domain.config(), recipe.domain.train_pairs, seed=recipe.domain.train_seed)
        for m in bns:
            m.running_mean.fill_(100.0)  # whatever the stage left
        assert recalibrate_norm(wrapper, recalibration_pairs(recipe, pool)) == len(bns) > 0
        assert all(torch.allclose(m.running_mean, b, atol=1e-5) for m, b in zip(bns, before))

    def test_recipe_json_is_stored_next_to_the_checkpoint(self, full_run):
        assert TrainingRecipe.load(full_run.out_dir / "recipe.json") == SMOKE
        state = torch.load(full_run.out_dir / "checkpoint.pt", weights_only=True)
        assert TrainingRecipe.from_dict(state["recipe"]) == SMOKE
        assert state["cursor"] == {"stage": "meta", "step": SMOKE.meta.steps}

    def test_stop_and_resume_equals_an_uninterrupted_run(self, full_run, tmp_path):
        first = run_recipe(SMOKE, tmp_path, progress=False, max_steps=4)
        assert not first.finished and first.stopped_by == "max_steps"
        assert (first.stage, first.step, first.steps_this_sitting) == ("joint", 1, 4)
        second = run_recipe(SMOKE, tmp_path, progress=False)
        assert second.finished and second.steps_this_sitting == 3
        expected = full_run.wrapper.state_dict()
        for k, v in second.wrapper.state_dict().items():
            assert torch.equal(v, expected[k]), k
        # One row per step, no duplicates from the stopped sitting, and the same losses (timings aside).
        untimed = lambda path: [{k: v for k, v in r.items() if k != "seconds"} for r in read_csv(path)]  # noqa: E731
        assert untimed(tmp_path / "metrics.csv") == untimed(full_run.out_dir / "metrics.csv")

    def test_a_finished_stage_extended_equals_an_uninterrupted_longer_run(self, tmp_path):
        import dataclasses
        import importlib.util
        from pathlib import Path

        spec = importlib.util.spec_from_file_location(
            "extend_run", Path(__file__).resolve().parents[1] / "tools" / "extend_run.py")
        tool = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(tool)
        short = SMOKE.replace(joint=dataclasses.replace(SMOKE.joint, steps=0),
                              meta=dataclasses.replace(SMOKE.meta, steps=0))
        longer = short.replace(primary=dataclasses.replace(short.primary, steps=5))
        longer.save(tmp_path / "longer.json")
        run_recipe(short, tmp_path / "run", progress=False)
        assert tool.main([str(tmp_path / "run"), str(tmp_path / "longer.json")]) == 0
        expected = run_recipe(longer, tmp_path / "reference", progress=False).wrapper.state_dict()
        extended, recipe = load_trained(tmp_path / "run" / "final.pt")
        assert recipe == longer
        for k, v in extended.state_dict().items():
            assert torch.equal(v, expected[k]), k
        final = torch.load(tmp_path / "run" / "final.pt", weights_only=True)
        assert final["extensions"] == [{"stage": "primary", "from_step": 3, "to_step": 5, "optimizer": "kept"}]
        # A stage the run left empty can be added too, and equals the uninterrupted run of the longer recipe.
        with_joint = longer.replace(joint=dataclasses.replace(SMOKE.joint, steps=2))
        with_joint.save(tmp_path / "with_joint.json")
        assert tool.main([str(tmp_path / "run"), str(tmp_path / "with_joint.json")]) == 0
        expected = run_recipe(with_joint, tmp_path / "reference-joint", progress=False).wrapper.state_dict()
        for k, v in load_trained(tmp_path / "run" / "final.pt")[0].state_dict().items():
            assert torch.equal(v, expected[k]), k
        # What the run has done cannot change (here: the seed), nor can steps be taken back.
        longer.replace(seed=1).save(tmp_path / "other_seed.json")
        with pytest.raises(SystemExit, match="refused"):
            tool.main([str(tmp_path / "reference"), str(tmp_path / "other_seed.json")])
        with pytest.raises(SystemExit, match="cannot undo"):
            tool.main([str(tmp_path / "reference"), "smoke"])

    def test_max_seconds_stops_after_the_step_that_crosses_it(self, tmp_path):
        recipe = SMOKE.replace(domain={**SMOKE.to_dict()["domain"], "val_pairs": 0})
        result = run_recipe(recipe, tmp_path, progress=False, max_seconds=1e-9)
        assert result.stopped_by == "max_seconds" and result.steps_this_sitting == 1
        state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
        assert state["cursor"] == {"stage": "primary", "step": 1}

    def test_existing_checkpoint_is_never_overwritten_without_resume(self, full_run):
        with pytest.raises(FileExistsError, match="resume"):
            run_recipe(SMOKE, full_run.out_dir, resume=False, progress=False)

    def test_checkpoint_of_another_recipe_is_refused(self, full_run):
        with pytest.raises(ValueError, match="another recipe.*primary"):
            run_recipe(SMOKE.replace(primary={"steps": 5}), full_run.out_dir, progress=False)

    @pytest.mark.parametrize("kwargs, match", [({"max_seconds": 0}, "max_seconds"), ({"max_steps": 0}, "max_steps"),
                                               ({"device": "tpu"}, "device")])
    def test_bad_arguments(self, tmp_path, kwargs, match):
        with pytest.raises(ValueError, match=match):
            run_recipe(SMOKE, tmp_path, progress=False, **kwargs)

    def test_init_starts_from_trained_weights_instead_of_the_seeded_initialisation(self, full_run, tmp_path):
        trained, _ = load_trained(full_run.out_dir / "final.pt")
        nothing = {"steps": 0, "val_every": 0}
        recipe = SMOKE.replace(init=str(full_run.out_dir / "final.pt"), primary=nothing, joint=nothing, meta=nothing)
        assert recipe.to_dict()["init"] == recipe.init and "init" not in SMOKE.to_dict()
        result = run_recipe(recipe, tmp_path / "a", progress=False)
        assert result.finished
        loaded, saved = load_trained(tmp_path / "a" / "final.pt")
        assert saved.init == recipe.init
        for k, v in trained.state_dict().items():
            assert torch.equal(loaded.state_dict()[k], v), k
        # Training on from there moves the weights away from them (the init is a start, not a freeze).
        moved = run_recipe(recipe.replace(joint={"steps": 1, "val_every": 0}), tmp_path / "b", progress=False)
        assert any(not torch.equal(moved.wrapper.state_dict()[k].cpu(), v) for k, v in trained.state_dict().items()
                   if v.is_floating_point())

    def test_init_with_another_model_or_nothing_there_is_refused(self, full_run, tmp_path):
        other = SMOKE.replace(init=str(full_run.out_dir / "final.pt"), model={**SMOKE.model.__dict__, "feature_dim": 16})
        with pytest.raises(ValueError, match="another model section.*feature_dim"):
            run_recipe(other, tmp_path / "a", progress=False)
        with pytest.raises(ValueError, match="neither a shipped model"):
            run_recipe(SMOKE.replace(init="no-such-model"), tmp_path / "b", progress=False)
        with pytest.raises(TypeError, match="init must be"):
            SMOKE.replace(init=3)

    def test_init_modules_load_only_the_named_parts(self, full_run, tmp_path):
        """A new head on a trained encoder: the encoder and auxiliary heads come from init, the head keeps the
        seeded initialisation (here of another head size, which only a partial init allows)."""
        trained, _ = load_trained(full_run.out_dir / "final.pt")
        nothing = {"steps": 0, "val_every": 0}
        head = {**SMOKE.model.head, "num_channels": 16}
        recipe = SMOKE.replace(init=str(full_run.out_dir / "final.pt"), init_modules=("model.encoder", "aux_tasks"),
                               model={**SMOKE.model.__dict__, "head": head}, primary=nothing, joint=nothing,
                               meta=nothing)
        from pcr_tta.training import build_wrapper

        seeded = build_wrapper(recipe).state_dict()
        loaded, saved = load_trained(run_recipe(recipe, tmp_path / "a", progress=False).out_dir / "final.pt")
        assert saved.init_modules == recipe.init_modules
        state, before = loaded.state_dict(), trained.state_dict()
        for k, v in state.items():
            source = before if k.startswith(("model.encoder.", "aux_tasks.")) else seeded
            assert torch.equal(v, source[k]), k
        assert any(k.startswith("model.pointdsc.") for k in state)

    def test_init_modules_refuse_other_encoders_and_missing_parts(self, full_run, tmp_path):
        init = str(full_run.out_dir / "final.pt")
        wider = SMOKE.replace(init=init, init_modules=("model.encoder",),
                              model={**SMOKE.model.__dict__, "feature_dim": 16})
        with pytest.raises(ValueError, match="another model section.*feature_dim"):
            run_recipe(wider, tmp_path / "a", progress=False)
        with pytest.raises(ValueError, match="init_modules part 'model.nothing'"):
            run_recipe(SMOKE.replace(init=init, init_modules=("model.nothing",)), tmp_path / "b", progress=False)
        # Another head's weights are not this head's: a DGR model has no model.pointdsc to take.
        dgr = SMOKE.replace(init=init, init_modules=("model.pointdsc",),
                            model={**SMOKE.model.__dict__, "backbone": "dgr", "head": {}})
        with pytest.raises(ValueError, match="init_modules part 'model.pointdsc'"):
            run_recipe(dgr, tmp_path / "c", progress=False)

    def test_a_task_subset_takes_the_model_and_its_tasks_from_init_and_a_fresh_balancer(self, full_run, tmp_path):
        """``with_aux_tasks``: the correspondence task has no weights of its own (it scores with the head), so its
        part loads nothing; the reconstruction decoder is not in the model at all."""
        from pcr_tta.recipes import with_aux_tasks

        trained, _ = load_trained(full_run.out_dir / "final.pt")
        nothing = {"steps": 0, "val_every": 0}
        recipe = with_aux_tasks(SMOKE.replace(init=str(full_run.out_dir / "final.pt"), primary=nothing,
                                              joint=nothing, meta=nothing), ["correspondence"])
        assert recipe.init_modules == ("model", "aux_tasks.correspondence")
        loaded, saved = load_trained(run_recipe(recipe, tmp_path / "a", progress=False).out_dir / "final.pt")
        assert saved.model.aux_tasks == ("correspondence",) and list(loaded.aux_tasks) == ["correspondence"]
        state, before = loaded.state_dict(), trained.state_dict()
        assert not any(k.startswith("aux_tasks.reconstruction") for k in state)
        for k, v in state.items():
            if k.startswith("model."):
                assert torch.equal(v, before[k]), k
        assert torch.equal(state["balancer.c"], torch.ones(1)) and before["balancer.c"].shape == (2,)

    @pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present")
    def test_a_stage_descriptor_weight_replaces_the_models_in_that_stage_only(self, tmp_path, monkeypatch):
        import pcr_tta.training as training

        seen = []

        class Recording(MetaAuxTrainer):
            def __init__(self, wrapper, **kwargs):
                seen.append(wrapper.model.descriptor_weight)
                super().__init__(wrapper, **kwargs)

        monkeypatch.setattr(training, "MetaAuxTrainer", Recording)
        recipe = SMOKE.replace(joint=dataclasses.replace(SMOKE.joint, descriptor_weight=0.0),
                               meta=dataclasses.replace(SMOKE.meta, descriptor_weight=0.5))
        assert training.stage_descriptor_weight(recipe, "primary") == SMOKE.model.descriptor_weight == 1.0
        run_recipe(recipe, tmp_path, progress=False)
        assert seen == [1.0, 0.0, 0.5]

    def test_cuda_request_without_cuda_is_a_clear_error(self, tmp_path):
        with pytest.raises(ValueError, match="CUDA is not available"):
            run_recipe(SMOKE, tmp_path, device="cuda", progress=False)


class TestData:
    def test_augmentation_keeps_the_ground_truth(self):
        pair = surface_pair(3, n=100, noise=0.0)
        aug = augment_pair(pair, torch.Generator().manual_seed(0), rotation_deg=180.0, jitter_m=0.0)
        assert not torch.allclose(aug.source, pair.source, atol=1e-3)
        assert not torch.allclose(aug.target, pair.target, atol=1e-3)  # both clouds turn, independently
        # Point i of the source still lands where it did relative to the target: residuals are unchanged.
        def residual(p):
            return (apply_transform(p.T_target_source, p.source.double())[:, None] - p.target.double()[None]
                    ).norm(dim=-1).min(dim=1).values
        assert torch.allclose(residual(aug), residual(pair), atol=1e-5)

    def test_a_pool_item_that_cannot_be_generated_is_replaced_by_the_next(self):
        from pcr_tta.data.synthetic import PairGenerationError
        from pcr_tta.training import _pool_item

        class Pool:
            def __len__(self):
                return 4

            def __getitem__(self, i):
                if i in (1, 2):
                    raise PairGenerationError(f"seed {i}")
                return i

        assert [_pool_item(Pool(), i) for i in range(5)] == [0, 3, 3, 3, 0]

    def test_validation_leaves_out_items_that_cannot_be_generated(self):
        from pcr_tta.data.synthetic import PairGenerationError, SyntheticPairs

        good = SyntheticPairs(SMOKE.domain.config(), 2, seed=1)

        class Split:
            def __len__(self):
                return 3

            def __getitem__(self, i):
                if i == 1:
                    raise PairGenerationError("no viewpoint")
                return good[min(i, 1)]

        from pcr_tta.training import build_wrapper

        assert validate(build_wrapper(SMOKE), Split(), "indoor")["pairs"] == 2

    def test_batches_are_a_pure_function_of_stage_and_step(self):
        from pcr_tta.data.synthetic import SyntheticPairs

        pool = SyntheticPairs(SMOKE.domain.config(), SMOKE.domain.train_pairs, seed=SMOKE.domain.train_seed)
        a = training_batch(SMOKE, pool, "joint", 1)
        b = training_batch(SMOKE, pool, "joint", 1)
        c = training_batch(SMOKE, pool, "meta", 1)
        assert len(a) == SMOKE.joint.batch_size
        assert all(torch.equal(x.source, y.source) and torch.equal(x.T_target_source, y.T_target_source)
                   for x, y in zip(a, b))
        assert not torch.equal(a[0].source, c[0].source)  # another stage draws another augmentation


class _Oracle:
    """A stand-in wrapper: returns the ground truth, the identity, or fails, per pair name."""

    def __init__(self, pairs, mode):
        self.gt = {id(p.source): p.T_target_source for p in pairs}
        self.mode = mode

    def register(self, source, target):
        if self.mode == "fail":
            raise InsufficientPointsError("too few")
        T = self.gt[id(source)] if self.mode == "gt" else torch.eye(4, dtype=torch.float64)
        return RegistrationResult(T, torch.zeros(0, 2, dtype=torch.int64), torch.zeros(0))


class TestValidate:
    PAIRS = [surface_pair(i, n=50, max_angle_deg=60.0) for i in range(3)]

    def test_recall_of_the_ground_truth_is_one(self):
        out = validate(_Oracle(self.PAIRS, "gt"), self.PAIRS)
        assert out["recall"] == 1.0 and out["median_re_deg"] < 1e-3 and out["pairs"] == 3

    def test_identity_fails_large_motions(self):
        out = validate(_Oracle(self.PAIRS, "identity"), self.PAIRS)
        assert out["recall"] < 1.0 and out["median_re_deg"] > 1.0

    def test_unregistrable_pairs_count_as_failures(self):
        out = validate(_Oracle(self.PAIRS, "fail"), self.PAIRS)
        assert out["recall"] == 0.0 and out["failed"] == 3


class TestCommand:
    def parse(self, *argv):
        parser = argparse.ArgumentParser(prog="pcr-tta")
        add_train_parser(parser.add_subparsers(dest="command", required=True))
        return parser.parse_args(["train", *argv])

    def test_train_stop_resume_and_refuse(self, tmp_path, capsys):
        tiny = SMOKE.replace(name="tiny", primary={"steps": 1, "checkpoint_every": 1},
                             joint={"steps": 1, "checkpoint_every": 1},
                             meta={"steps": 1, "inner_steps": 1, "inner_lr": 1e-3, "first_order": True,
                                   "checkpoint_every": 1},
                             domain={**SMOKE.to_dict()["domain"], "val_pairs": 0})
        recipe = tmp_path / "tiny.json"
        tiny.save(recipe)
        out = tmp_path / "run"
        args = self.parse(str(recipe), "--out", str(out), "--max-steps", "1", "--no-progress")
        assert args.func(None, args) == EXIT_STOPPED  # how pcr_tta.cli.main dispatches: func(parser, args)
        assert "--resume" in capsys.readouterr().out
        assert run_train(self.parse(str(recipe), "--out", str(out), "--no-progress")) == 2
        assert "exists" in capsys.readouterr().err
        assert run_train(self.parse(str(recipe), "--out", str(out), "--resume", "--no-progress")) == 0
        assert "finished" in capsys.readouterr().out and (out / "final.pt").exists()

    def test_unknown_recipe_is_one_line_and_exit_2(self, tmp_path, capsys):
        assert run_train(self.parse("nope", "--out", str(tmp_path))) == 2
        assert "unknown recipe" in capsys.readouterr().err

    def test_print_recipe(self, tmp_path, capsys):
        assert run_train(self.parse("pointdsc-outdoor", "--out", str(tmp_path), "--print-recipe")) == 0
        assert TrainingRecipe.from_json(capsys.readouterr().out) == RECIPES["pointdsc-outdoor"]

    def test_bad_numbers_are_rejected_by_the_parser(self, tmp_path):
        with pytest.raises(SystemExit):
            self.parse("smoke", "--out", str(tmp_path), "--max-seconds", "-1")
