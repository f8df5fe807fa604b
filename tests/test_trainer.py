"""Specification of MetaAuxTrainer: joint and meta-auxiliary steps, checkpoints, distributed equivalence."""

import copy
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from helpers import seeded, surface_pair, tiny_model, tiny_wrapper
from pcr_tta import MetaAuxTrainer, TrainerConfig, TTAWrapper
from pcr_tta.functional import InnerLoopConfig, NonFiniteLossError, call_method, inner_loop
from pcr_tta.trainer import CheckpointConfigMismatch

REPO = Path(__file__).resolve().parents[1]


def make_trainer(**kw) -> MetaAuxTrainer:
    w = tiny_wrapper(120)
    return MetaAuxTrainer(w, **{"inner_steps": 1, "inner_lr": 1e-3, "outer_lr": 1e-3, **kw})


BATCH = [surface_pair(i, n=120) for i in range(2)]


class TestJoint:
    def test_loss_decreases_on_a_fixed_batch(self):
        tr = make_trainer(joint_lr=5e-3)
        first = tr.joint_step(BATCH)
        for _ in range(12):
            last = tr.joint_step(BATCH)
        assert last["primary_loss"] < first["primary_loss"]
        assert len(tr.history) == 13 and tr.history[-1]["phase"] == "joint"
        lam = [tr.history[-1][k] for k in ("lambda_reconstruction", "lambda_correspondence")]
        assert abs(sum(lam) - 1.0) < 1e-6

    def test_requires_ground_truth(self):
        tr = make_trainer()
        no_gt = [surface_pair(0, n=120)]
        no_gt[0].T_target_source = None
        with pytest.raises(ValueError, match="ground truth"):
            tr.joint_step(no_gt)


    def test_aux_weight_zero_is_a_primary_step_that_never_computes_the_auxiliary_loss(self, monkeypatch):
        """The control of the training-time task ablation: joint steps at ``aux_weight = 0`` are ``L_pri`` steps."""
        w = tiny_wrapper(120)
        settings = {"inner_steps": 1, "inner_lr": 1e-3, "outer_optimizer": "sgd", "joint_lr": 1e-2}
        primary = MetaAuxTrainer(copy.deepcopy(w), **settings)
        control = MetaAuxTrainer(w, aux_weight=0.0, **settings)

        def refuse(*args, **kwargs):
            raise AssertionError("L_aux computed at weight 0")

        monkeypatch.setattr(control.wrapper, "aux_objective", refuse)
        rec = control.joint_step(BATCH)
        assert rec["phase"] == "joint" and math.isnan(rec["aux_loss"]) and math.isfinite(rec["primary_loss"])
        primary.primary_step(BATCH)
        for (n, a), b in zip(control.wrapper.named_parameters(), primary.wrapper.parameters()):
            assert torch.allclose(a, b, atol=1e-7), n

    def test_requires_ground_truth_at_any_weight(self):
        with pytest.raises(ValueError, match="ground truth"):
            no_gt = [surface_pair(0, n=120)]
            no_gt[0].T_target_source = None
            make_trainer(aux_weight=0.0).joint_step(no_gt)


class TestMeta:
    def test_aux_weight_zero_without_inner_steps_updates_only_through_the_primary_loss(self, monkeypatch):
        tr = make_trainer(inner_steps=0, aux_weight=0.0)

        def refuse(*args, **kwargs):
            raise AssertionError("L_aux computed at weight 0")

        monkeypatch.setattr(tr.wrapper, "aux_objective", refuse)
        before = _params(tr)
        rec = tr.meta_step(BATCH)
        assert math.isnan(rec["aux_loss"]) and math.isfinite(rec["primary_loss"]) and rec["grad_norm"] > 0
        changed = {n for n, p in tr.wrapper.named_parameters() if not torch.equal(p, before[n])}
        assert any(n.startswith("model.encoder.") for n in changed)
        assert not any(n.startswith(("aux_tasks.", "balancer.")) for n in changed)  # no auxiliary-branch update

    def test_step_updates_parameters(self):
        tr = make_trainer()
        before = {n: p.detach().clone() for n, p in tr.wrapper.named_parameters()}
        rec = tr.meta_step(BATCH)
        assert rec["phase"] == "meta" and rec["grad_norm"] > 0
        changed = [n for n, p in tr.wrapper.named_parameters() if not torch.equal(p, before[n])]
        assert any(n.startswith("model.encoder.") for n in changed)
        assert any(n.startswith("aux_tasks.") for n in changed)  # the auxiliary-branch update

    def test_meta_gradient_matches_manual_algorithm(self):
        # The trainer's outer gradient must equal ∇θ L_pri(θ − α∇L_aux(θ)) built by hand from the same pieces.
        tr = make_trainer(grad_clip=None, outer_optimizer="sgd")
        w = tr.wrapper
        pair = BATCH[0]
        captured = {}
        step = tr._reduce_and_step

        def spy(optimizer, n):
            captured.update({k: p.grad.clone() for k, p in w.named_parameters() if p.grad is not None})
            return step(optimizer, n)

        tr._reduce_and_step = spy
        gen_seed_state = tr._generator(0).initial_seed()
        tr.meta_step([pair])

        w2 = tiny_wrapper(120)
        live, bufs = dict(w2.named_parameters()), dict(w2.named_buffers())
        from pcr_tta.auxiliary import AuxContext

        ctx = AuxContext(torch.Generator().manual_seed(gen_seed_state), {n: p.detach() for n, p in live.items()}, w2.module_prefixes())
        with w2.norm_mode():
            src_p, tgt_p = w2.model.preprocess(pair.source), w2.model.preprocess(pair.target)
            res = inner_loop(
                lambda p: call_method(w2, {**live, **bufs, **p}, "aux_objective", src_p, tgt_p, ctx),
                {n: live[n] for n in w2.adapt_names},
                InnerLoopConfig(steps=1, lr=1e-3, create_graph=True),
            )
            pri, _ = call_method(w2, {**live, **bufs, **res.params}, "primary_objective", pair.source, pair.target, pair.T_target_source)
            enc = [n for n in live if n.startswith("model.encoder.")]
            ref = torch.autograd.grad(pri, [live[n] for n in enc], allow_unused=True)
        for n, g in zip(enc, ref):
            expected = torch.zeros_like(live[n]) if g is None else g
            assert torch.allclose(captured[n], expected, atol=1e-6, rtol=1e-4), n

    def test_first_order_option_runs_and_differs(self):
        a, b = make_trainer(first_order=True), make_trainer(first_order=False)
        ra, rb = a.meta_step(BATCH), b.meta_step(BATCH)
        assert ra["grad_norm"] != rb["grad_norm"]


class TestCheckpoint:
    def test_resume_continues_identically(self, tmp_path):
        tr = make_trainer()
        tr.joint_step(BATCH)
        tr.meta_step(BATCH)
        path = tmp_path / "ckpt.pt"
        tr.save_checkpoint(path)
        tr.meta_step(BATCH)
        expected = {n: p.detach().clone() for n, p in tr.wrapper.named_parameters()}

        resumed = make_trainer()
        resumed.load_checkpoint(path)
        assert resumed.step == 2 and len(resumed.history) == 2
        resumed.meta_step(BATCH)
        for n, p in resumed.wrapper.named_parameters():
            assert torch.allclose(p, expected[n], atol=1e-6), n

    def test_bad_checkpoint(self, tmp_path):
        bad = tmp_path / "bad.pt"
        bad.write_bytes(b"not a checkpoint")
        with pytest.raises(ValueError, match="bad.pt"):
            make_trainer().load_checkpoint(bad)
        other = tmp_path / "other.pt"
        torch.save({"state_dict": {}}, other)
        with pytest.raises(ValueError, match="not a pcr_tta"):
            make_trainer().load_checkpoint(other)


@pytest.mark.slow
class TestDistributed:
    def test_two_processes_equal_one_process(self, tmp_path):
        worker = REPO / "tests" / "distributed_worker.py"
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "tests")}
        single = tmp_path / "single.pt"
        subprocess.run([sys.executable, str(worker), str(single)], check=True, env=env, timeout=300)
        multi = tmp_path / "multi.pt"
        subprocess.run(
            [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533",
             str(worker), str(multi)],
            check=True, env=env, timeout=300,
        )
        a, b = torch.load(single), torch.load(multi)
        assert a.keys() == b.keys()
        for k in a:
            assert torch.allclose(a[k], b[k], atol=1e-5, rtol=1e-4), k


# ------------------------------------------------------------------------------------------ hardening (issue 10)


def _params(tr):
    return {n: p.detach().clone() for n, p in tr.wrapper.named_parameters()}


def _fixed_generators(tr):
    # Every item draws the same task randomness, so a repeated pair contributes exactly the same gradient.
    tr._generator = lambda item: torch.Generator().manual_seed(7)
    return tr


def _update(tr, step, batch):
    before = _params(tr)
    getattr(tr, step)(batch)
    return {n: p.detach() - before[n] for n, p in tr.wrapper.named_parameters()}


class TestConfigValidation:
    @pytest.mark.parametrize(
        "kwargs, exc, name",
        [
            (dict(inner_steps=2.5), TypeError, "inner_steps"),
            (dict(inner_steps="5"), TypeError, "inner_steps"),
            (dict(inner_steps=-1), ValueError, "inner_steps"),
            (dict(inner_lr=None), TypeError, "inner_lr"),
            (dict(inner_lr=float("nan")), ValueError, "inner_lr"),
            (dict(outer_lr=-1e-3), ValueError, "outer_lr"),
            (dict(joint_lr=float("inf")), ValueError, "joint_lr"),
            (dict(aux_weight=-1.0), ValueError, "aux_weight"),
            (dict(grad_clip=0.0), ValueError, "grad_clip"),
            (dict(grad_clip=float("nan")), ValueError, "grad_clip"),
            (dict(outer_optimizer="rmsprop"), ValueError, "outer_optimizer"),
            (dict(first_order="yes"), TypeError, "first_order"),
            (dict(seed=-1), ValueError, "seed"),
            (dict(seed=1.5), TypeError, "seed"),
        ],
    )
    def test_bad_settings_name_the_argument(self, kwargs, exc, name):
        with pytest.raises(exc, match=name):
            TrainerConfig(**kwargs)
        with pytest.raises(exc, match=name):
            make_trainer(**kwargs)

    def test_wrapper_without_trainable_parameters(self):
        w = tiny_wrapper(120)
        w.requires_grad_(False)
        with pytest.raises(ValueError, match="no trainable parameter"):
            MetaAuxTrainer(w)

    def test_unknown_keyword_and_bad_config(self):
        with pytest.raises(TypeError, match="inner_step"):
            make_trainer(inner_step=3)
        with pytest.raises(TypeError, match="TrainerConfig"):
            MetaAuxTrainer(tiny_wrapper(120), config={"inner_steps": 1})

    def test_numpy_scalars_are_normalised(self, tmp_path):
        import numpy as np

        cfg = TrainerConfig(inner_steps=np.int64(2), inner_lr=np.float32(1e-3), seed=np.int32(3))
        assert type(cfg.inner_steps) is int and type(cfg.inner_lr) is float and type(cfg.seed) is int
        tr = MetaAuxTrainer(tiny_wrapper(120), config=cfg)
        tr.save_checkpoint(tmp_path / "c.pt")  # weights_only=True refuses numpy scalars
        MetaAuxTrainer(tiny_wrapper(120), config=cfg).load_checkpoint(tmp_path / "c.pt")

    @pytest.mark.parametrize("epochs, exc", [(-1, ValueError), (2.5, TypeError), ("1", TypeError)])
    def test_fit_epochs(self, epochs, exc):
        with pytest.raises(exc, match="epochs"):
            make_trainer().fit_joint([BATCH], epochs=epochs, progress=False)

    def test_fit_loader_and_batch_shapes(self):
        tr = make_trainer()
        with pytest.raises(ValueError, match="one-shot iterator"):
            tr.fit_joint(iter([BATCH]), epochs=2, progress=False)
        with pytest.raises(TypeError, match="list of RegistrationPair"):
            tr.fit_joint(BATCH, progress=False)  # a list of pairs is one batch, not a loader
        with pytest.raises(ValueError, match="no batch"):
            tr.fit_joint([], progress=False)
        with pytest.raises(TypeError, match=r"batch\[1\]"):
            tr.joint_step([BATCH[0], "pair"])
        assert tr.step == 0 and tr.history == []

    def test_non_rigid_ground_truth_refused(self):
        bad = surface_pair(0, n=120)
        bad.T_target_source = bad.T_target_source.clone()
        bad.T_target_source[:3, :3] *= 1.1  # scaled
        with pytest.raises(ValueError, match="not a rigid transform"):
            make_trainer().meta_step([bad])
        bad.T_target_source[:3, :3] = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
        with pytest.raises(ValueError, match="reflection"):
            make_trainer().joint_step([bad])


class TestFailedStepLeavesNoTrace:
    """Item 10: a step that raises midway leaves no gradients (and no other state) behind."""

    @pytest.mark.parametrize("step", ["joint_step", "meta_step"])
    def test_failure_midway_then_next_step_is_clean(self, step):
        tr = make_trainer(outer_optimizer="sgd", grad_clip=None)
        w = tr.wrapper
        before, buffers = _params(tr), {n: b.clone() for n, b in w.named_buffers()}
        real = w.aux_objective_from_plans  # every auxiliary loss goes through it
        calls = {"n": 0}
        per_pair = 1 if step == "joint_step" else 2  # the meta step also calls it in the inner loop

        def failing(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] > per_pair:  # the first pair has been through backward by now
                raise RuntimeError("boom")
            return real(*args, **kwargs)

        w.aux_objective_from_plans = failing
        with pytest.raises(RuntimeError, match="boom"):
            getattr(tr, step)(BATCH)
        del w.aux_objective_from_plans
        assert all(p.grad is None for p in w.parameters())
        assert all(torch.equal(p, before[n]) for n, p in w.named_parameters())
        assert all(torch.equal(b, buffers[n]) for n, b in w.named_buffers())  # BatchNorm statistics restored
        assert tr.step == 0 and tr.history == []
        # The next step equals the same step of a trainer that never failed.
        getattr(tr, step)(BATCH)
        fresh = make_trainer(outer_optimizer="sgd", grad_clip=None)
        getattr(fresh, step)(BATCH)
        for n, p in fresh.wrapper.named_parameters():
            assert torch.allclose(w.get_parameter(n), p, atol=1e-7), n

    def test_stale_user_gradients_are_ignored(self):
        tr, ref = make_trainer(outer_optimizer="sgd"), make_trainer(outer_optimizer="sgd")
        for p in tr.wrapper.parameters():
            p.grad = torch.full_like(p, 1e3)
        tr.joint_step(BATCH)
        ref.joint_step(BATCH)
        for n, p in ref.wrapper.named_parameters():
            assert torch.allclose(tr.wrapper.get_parameter(n), p, atol=1e-7), n

    def test_non_finite_gradient_refused_without_update(self):
        tr = make_trainer()
        before = _params(tr)
        real = tr.wrapper.primary_objective
        tr.wrapper.primary_objective = lambda *a: (lambda pri, res: (pri * float("nan"), res))(*real(*a))
        with pytest.raises(NonFiniteLossError, match="non-finite gradient"):
            tr.joint_step(BATCH)
        assert all(torch.equal(p, before[n]) for n, p in tr.wrapper.named_parameters())
        assert all(p.grad is None for p in tr.wrapper.parameters()) and tr.step == 0


class TestBatchMean:
    """Item 11: the outer (and joint) step uses the mean over the batch's contributing pairs."""

    @pytest.mark.parametrize("step", ["joint_step", "meta_step"])
    def test_update_is_the_batch_mean(self, step):
        kw = dict(outer_optimizer="sgd", grad_clip=None, joint_lr=1e-2, outer_lr=1e-2)
        p, q = BATCH
        single_p = _update(_fixed_generators(make_trainer(**kw)), step, [p])
        single_q = _update(_fixed_generators(make_trainer(**kw)), step, [q])
        doubled = _update(_fixed_generators(make_trainer(**kw)), step, [p, p])
        mixed = _update(_fixed_generators(make_trainer(**kw)), step, [p, q])
        moved = [n for n in single_p if single_p[n].abs().max() > 1e-6]
        assert moved
        for n in moved:
            # A sum would double the update for [p, p].
            assert torch.allclose(doubled[n], single_p[n], atol=1e-7, rtol=1e-4), n
            assert torch.allclose(mixed[n], (single_p[n] + single_q[n]) / 2, atol=1e-7, rtol=1e-4), n


def _collapsing_trainer(**kw):
    # A 1 m voxel grid turns the 0.4 m test patches into one point: nothing is left to register.
    w = seeded(lambda: TTAWrapper(tiny_model(voxel_size=1.0), aux_tasks=["reconstruction"], steps=1, lr=1e-3))
    return MetaAuxTrainer(w, inner_steps=1, **kw)


class TestPreprocessingCollapse:
    @pytest.mark.parametrize("step", ["joint_step", "meta_step"])
    def test_all_skipped_batch_takes_no_step(self, step):
        tr = _collapsing_trainer()
        before = _params(tr)
        rec = getattr(tr, step)(BATCH)
        assert tr.skipped == 2 and rec["pairs"] == 0
        assert math.isnan(rec["grad_norm"]) and math.isnan(rec["primary_loss"])
        assert all(torch.equal(p, before[n]) for n, p in tr.wrapper.named_parameters())
        assert all(p.grad is None for p in tr.wrapper.parameters())


class TestCheckpointSettings:
    """Item 9: the saved settings are checked, and a failed load changes nothing."""

    def _saved(self, tmp_path, **kw):
        tr = make_trainer(**kw)
        tr.joint_step(BATCH)
        tr.meta_step(BATCH)
        path = tmp_path / "ckpt.pt"
        tr.save_checkpoint(path)
        return tr, path

    def test_different_config_is_refused_with_the_fields(self, tmp_path):
        _, path = self._saved(tmp_path)
        other = make_trainer(outer_lr=5e-4, first_order=True)
        before = _params(other)
        with pytest.raises(CheckpointConfigMismatch, match="outer_lr") as info:
            other.load_checkpoint(path)
        assert set(info.value.differences) == {"config.outer_lr", "config.first_order"}
        assert "first_order" in str(info.value) and "use_checkpoint" in str(info.value)
        assert other.step == 0 and other.optimizer is None
        assert all(torch.equal(p, before[n]) for n, p in other.wrapper.named_parameters())

    def test_use_checkpoint_resumes_identically(self, tmp_path):
        tr, path = self._saved(tmp_path)
        tr.meta_step(BATCH)
        expected = _params(tr)
        other = make_trainer(outer_lr=5e-4, first_order=True)
        other.load_checkpoint(path, on_config_mismatch="use_checkpoint")
        assert other.config == tr.config and other.inner_config == tr.inner_config
        other.meta_step(BATCH)
        for n, p in other.wrapper.named_parameters():
            assert torch.allclose(p, expected[n], atol=1e-6), n

    def test_keep_current_applies_the_current_learning_rate(self, tmp_path):
        _, path = self._saved(tmp_path)
        other = make_trainer(outer_lr=5e-4)
        other.load_checkpoint(path, on_config_mismatch="keep_current")
        assert other.config.outer_lr == 5e-4 and other.step == 2
        assert all(g["lr"] == 5e-4 for g in other.optimizer.param_groups)  # not the saved 1e-3

    def test_wrapper_settings_cannot_be_adopted(self, tmp_path):
        _, path = self._saved(tmp_path)
        w = seeded(lambda: TTAWrapper(tiny_model(max_points=120), aux_tasks=["reconstruction", "correspondence"],
                                      steps=1, lr=1e-3, norm="batch"))
        other = MetaAuxTrainer(w, inner_steps=1, inner_lr=1e-3, outer_lr=1e-3)
        with pytest.raises(CheckpointConfigMismatch, match="tta.norm"):
            other.load_checkpoint(path, on_config_mismatch="use_checkpoint")
        with pytest.raises(ValueError, match="on_config_mismatch"):
            other.load_checkpoint(path, on_config_mismatch="ignore")

    @pytest.mark.parametrize("corrupt", ["ema_nan", "optimizer_shape", "wrapper_nan", "history"])
    def test_failed_load_is_all_or_nothing(self, tmp_path, corrupt):
        _, path = self._saved(tmp_path)
        state = torch.load(path, weights_only=True)
        first = next(iter(state["ema"]))
        if corrupt == "ema_nan":
            state["ema"][first] = torch.full_like(state["ema"][first], float("nan"))
        elif corrupt == "optimizer_shape":
            slot = state["optimizer"]["state"][0]
            slot["exp_avg"] = slot["exp_avg"].reshape(-1)[:1].clone()
        elif corrupt == "wrapper_nan":
            state["wrapper"][first] = torch.full_like(state["wrapper"][first], float("nan"))
        else:
            state["history"] = "garbage"
        torch.save(state, path)
        target = make_trainer()
        target.joint_step(BATCH)  # some state of its own that must survive the failed load
        before, step, history, opt = _params(target), target.step, list(target.history), target.optimizer
        with pytest.raises(ValueError, match="ckpt.pt"):
            target.load_checkpoint(path)
        assert target.step == step and target.history == history and target.optimizer is opt
        assert all(torch.equal(p, before[n]) for n, p in target.wrapper.named_parameters())
