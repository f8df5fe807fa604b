"""Specification of the shared inner loop: SGD/Adam steps, first- and second-order MAML gradients."""

import higher
import pytest
import torch
from torch import nn

from pcr_tta.functional import InnerLoopConfig, call_method, inner_loop


class Tiny(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.a = nn.Linear(3, 4)
        self.b = nn.Linear(4, 1)

    def forward(self, x):
        return self.b(torch.tanh(self.a(x)))

    def half(self, x):
        return torch.tanh(self.a(x))


X = torch.randn(16, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)


def aux_loss(out):
    return (out**2).mean()


def pri_loss(out):
    return ((out - 1.0) ** 2).mean()


class TestCallMethod:
    def test_substitutes_parameters_for_any_method(self):
        net = Tiny().double()
        params = {n: p.detach() * 2 for n, p in net.named_parameters()}
        ref = Tiny().double()
        with torch.no_grad():
            for n, p in ref.named_parameters():
                p.copy_(params[n])
        assert torch.allclose(call_method(net, params, "half", X), ref.half(X))
        assert torch.allclose(call_method(net, params, "forward", X), ref(X))
        # the module itself is untouched
        assert torch.allclose(net.half(X), Tiny().double().half(X))


class TestInnerLoopConfig:
    @pytest.mark.parametrize("kwargs", [dict(steps=-1), dict(lr=float("nan")), dict(optimizer="rmsprop"), dict(grad_clip=0.0)])
    def test_validation(self, kwargs):
        with pytest.raises(ValueError):
            InnerLoopConfig(**kwargs)

    @pytest.mark.parametrize(
        "kwargs, exc, name",
        [
            (dict(steps=2.5), TypeError, "steps"),
            (dict(steps="5"), TypeError, "steps"),
            (dict(steps=True), TypeError, "steps"),
            (dict(lr=None), TypeError, "lr"),
            (dict(lr="1e-3"), TypeError, "lr"),
            (dict(lr=float("inf")), ValueError, "lr"),
            (dict(lr=-1.0), ValueError, "lr"),
            (dict(grad_clip=float("nan")), ValueError, "grad_clip"),
            (dict(grad_clip=float("inf")), ValueError, "grad_clip"),
            (dict(betas=(0.9, 1.0)), ValueError, "betas"),
            (dict(betas=0.9), TypeError, "betas"),
            (dict(adam_eps=0.0), ValueError, "adam_eps"),
            (dict(create_graph="no"), TypeError, "create_graph"),
        ],
    )
    def test_types_and_finiteness_name_the_argument(self, kwargs, exc, name):
        with pytest.raises(exc, match=name):
            InnerLoopConfig(**kwargs)

    def test_numpy_scalars_normalised(self):
        import numpy as np

        cfg = InnerLoopConfig(steps=np.int64(3), lr=np.float32(0.5))
        assert type(cfg.steps) is int and type(cfg.lr) is float and cfg.steps == 3


class TestInnerLoop:
    def _loss_fn(self, net):
        def fn(params):
            return aux_loss(call_method(net, params, "forward", X)), {}

        return fn

    def test_sgd_matches_manual_steps(self):
        net = Tiny().double()
        start = {n: p.detach().clone().requires_grad_() for n, p in net.named_parameters()}
        res = inner_loop(self._loss_fn(net), start, InnerLoopConfig(steps=3, lr=0.1))
        manual = Tiny().double()
        opt = torch.optim.SGD(manual.parameters(), lr=0.1)
        for _ in range(3):
            opt.zero_grad()
            aux_loss(manual(X)).backward()
            opt.step()
        for n, p in manual.named_parameters():
            assert torch.allclose(res.params[n], p, atol=1e-12)
        assert len(res.losses) == 3 and res.losses[0] > res.losses[-1]

    def test_adam_matches_torch_optim(self):
        net = Tiny().double()
        start = {n: p.detach().clone().requires_grad_() for n, p in net.named_parameters()}
        res = inner_loop(self._loss_fn(net), start, InnerLoopConfig(steps=4, lr=0.01, optimizer="adam"))
        manual = Tiny().double()
        opt = torch.optim.Adam(manual.parameters(), lr=0.01)
        for _ in range(4):
            opt.zero_grad()
            aux_loss(manual(X)).backward()
            opt.step()
        for n, p in manual.named_parameters():
            assert torch.allclose(res.params[n], p, atol=1e-10)

    def test_zero_steps_returns_inputs(self):
        net = Tiny().double()
        start = {n: p.detach().clone().requires_grad_() for n, p in net.named_parameters()}
        res = inner_loop(self._loss_fn(net), start, InnerLoopConfig(steps=0))
        assert all(res.params[n] is start[n] for n in start) and res.losses == []

    def test_non_finite_stops_and_keeps_last_finite(self):
        net = Tiny().double()
        start = {n: p.detach().clone().requires_grad_() for n, p in net.named_parameters()}
        calls = []

        def fn(params):
            calls.append(1)
            out = aux_loss(call_method(net, params, "forward", X))
            return (out if len(calls) < 2 else out * float("inf")), {}

        res = inner_loop(fn, start, InnerLoopConfig(steps=5, lr=0.1))
        assert not res.finite and len(res.losses) == 2
        assert all(torch.isfinite(t).all() for t in res.params.values())

    def _meta_grad(self, first_order: bool):
        net = Tiny().double()
        theta = dict(net.named_parameters())
        res = inner_loop(self._loss_fn(net), theta, InnerLoopConfig(steps=2, lr=0.3, create_graph=not first_order))
        outer = pri_loss(call_method(net, res.params, "forward", X))
        return torch.autograd.grad(outer, list(theta.values()))

    def test_second_order_meta_gradient_matches_higher(self):
        ours = self._meta_grad(first_order=False)
        net = Tiny().double()
        opt = torch.optim.SGD(net.parameters(), lr=0.3)
        with higher.innerloop_ctx(net, opt, copy_initial_weights=False) as (fnet, diffopt):
            for _ in range(2):
                diffopt.step(aux_loss(fnet(X)))
            ref = torch.autograd.grad(pri_loss(fnet(X)), list(net.parameters()))
        for a, b in zip(ours, ref):
            assert torch.allclose(a, b, atol=1e-10)

    def test_first_order_gradient_matches_hand_built_reference(self):
        ours = self._meta_grad(first_order=True)
        # First-order MAML: adapt with detached gradients, then take the outer gradient at the adapted point.
        net = Tiny().double()
        with torch.no_grad():
            for _ in range(2):
                params = list(net.parameters())
                with torch.enable_grad():
                    grads = torch.autograd.grad(aux_loss(net(X)), params)
                for p, g in zip(params, grads):
                    p -= 0.3 * g
        ref = torch.autograd.grad(pri_loss(net(X)), list(net.parameters()))
        for a, b in zip(ours, ref):
            assert torch.allclose(a, b, atol=1e-12)
        second = self._meta_grad(first_order=False)
        assert any(not torch.allclose(a, b, atol=1e-6) for a, b in zip(ours, second))  # the Hessian term matters
