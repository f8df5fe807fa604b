"""A user-written `higher` meta-learning loop over a TTAWrapper works and agrees with pcr_tta's own inner loop."""

import higher
import pytest
import torch

from helpers import surface_pair, tiny_wrapper
from pcr_tta.auxiliary import AuxContext, AuxiliaryTask
from pcr_tta.functional import InnerLoopConfig, call_method, inner_loop

LR = 1e-3


def _ctx(w):
    live = dict(w.named_parameters())
    return AuxContext(torch.Generator().manual_seed(3), {n: p.detach() for n, p in live.items()}, w.module_prefixes())


def test_higher_inner_step_equals_inner_loop_and_meta_gradient_reaches_the_encoder():
    pair = surface_pair(0, n=120)
    # Reference: one SGD step through pcr_tta.functional.inner_loop (what MetaAuxTrainer does).
    w_ref = tiny_wrapper(120)
    live, bufs = dict(w_ref.named_parameters()), dict(w_ref.named_buffers())
    with w_ref.norm_mode():
        src, tgt = w_ref.model.preprocess(pair.source), w_ref.model.preprocess(pair.target)
        ctx = _ctx(w_ref)
        res = inner_loop(
            lambda p: call_method(w_ref, {**live, **bufs, **p}, "aux_objective", src, tgt, ctx),
            {n: live[n] for n in w_ref.adapt_names},
            InnerLoopConfig(steps=1, lr=LR, create_graph=True),
        )

    # The same algorithm written by a user with higher. It used to raise "Cannot create a consistent method
    # resolution order" because AuxiliaryTask derived from abc.ABC.
    w = tiny_wrapper(120)
    params = dict(w.named_parameters())
    inner_opt = torch.optim.SGD([params[n] for n in w.adapt_names], lr=LR)
    with w.norm_mode(), higher.innerloop_ctx(w, inner_opt, copy_initial_weights=False) as (fw, diffopt):
        loss, _ = fw.aux_objective(src, tgt, _ctx(w))
        assert float(loss) == pytest.approx(res.losses[0], abs=1e-6)
        diffopt.step(loss)
        fast = dict(zip(params, fw.parameters()))
        for n in w.adapt_names:
            assert torch.allclose(fast[n], res.params[n], atol=1e-7), n
        pri, _ = fw.primary_objective(pair.source, pair.target, pair.T_target_source)
        pri.backward()
    enc = [params[n].grad for n in params if n.startswith("model.encoder.") and params[n].grad is not None]
    assert enc and all(bool(torch.isfinite(g).all()) for g in enc)
    assert sum(float(g.abs().sum()) for g in enc) > 0


def test_monkeypatch_builds_a_functional_wrapper():
    w = tiny_wrapper(120)
    fw = higher.monkeypatch(w, copy_initial_weights=True)
    assert isinstance(fw, type(w))


def test_task_without_loss_still_refused():
    class NoLoss(AuxiliaryTask):
        name = "noloss"

    with pytest.raises(TypeError, match="must implement loss"):
        NoLoss()

    class WithLoss(AuxiliaryTask):
        name = "withloss"

        def loss(self, model, source, target, ctx=None):
            return source.sum() * 0

    assert isinstance(WithLoss(), AuxiliaryTask)
