"""Specification of the TENT-style objective: the entropy of the rejector's inlier confidences on the pair."""

import math

import pytest
import torch

from helpers import assert_bit_identical, snapshot, surface_pair, tiny_model
from pcr_tta.auxiliary import InlierEntropy, available_tasks, binary_entropy_with_logits, build_task


class TestBinaryEntropy:
    def test_equals_the_definition(self):
        x = torch.linspace(-12, 12, 97, dtype=torch.float64)
        p = torch.sigmoid(x)
        assert torch.allclose(binary_entropy_with_logits(x), -(p * p.log() + (1 - p) * (1 - p).log()), atol=1e-12)

    def test_bounds_and_saturation(self):
        assert binary_entropy_with_logits(torch.zeros(())).item() == pytest.approx(math.log(2))
        big = binary_entropy_with_logits(torch.tensor([-1e4, 1e4, -80.0, 80.0]))
        assert torch.isfinite(big).all() and (big >= 0).all() and big.max() < 1e-30

    def test_gradcheck(self):
        x = torch.randn(7, dtype=torch.float64, generator=torch.Generator().manual_seed(0), requires_grad=True)
        assert torch.autograd.gradcheck(binary_entropy_with_logits, (x,))


class TestInlierEntropy:
    def test_registered_parameter_free(self):
        assert "entropy" in available_tasks()
        task = build_task("entropy", feature_dim=8)  # feature_dim is ignored: the task has no head
        assert isinstance(task, InlierEntropy) and not list(task.parameters())

    def test_loss_in_range_and_gradient_reaches_the_rejector(self):
        model = tiny_model()
        pair = surface_pair(0, n=150)
        loss = InlierEntropy().loss(model, pair.source, pair.target)
        assert loss.dim() == 0 and 0 <= loss.item() <= math.log(2)
        params = [p for p in model.parameters() if p.requires_grad]
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        assert any(g is not None and g.abs().sum() > 0 for g in grads)

    def test_deterministic_plan(self):
        model = tiny_model()
        pair = surface_pair(1, n=150)
        a = InlierEntropy().loss(model, pair.source, pair.target)
        b = InlierEntropy().loss(model, pair.source, pair.target)
        assert torch.equal(a, b)

    def test_tent_adaptation_through_the_wrapper_never_mutates_the_model(self):
        from pcr_tta import TTAWrapper

        wrapper = TTAWrapper(tiny_model(), aux_tasks=["entropy"], adapt="all", steps=2, lr=1e-2)
        snap = snapshot(wrapper)
        result = wrapper(surface_pair(2, n=150).without_ground_truth())
        diag = result.extras["tta"]
        assert len(diag.losses) == 2 and all(math.isfinite(v) for v in diag.losses)
        assert_bit_identical(wrapper, snap)
