"""Specification of MetaAuxTrainer: joint and meta-auxiliary steps, checkpoints, distributed equivalence."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from helpers import surface_pair, tiny_wrapper
from pcr_tta import MetaAuxTrainer
from pcr_tta.functional import InnerLoopConfig, call_method, inner_loop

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


class TestMeta:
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
