"""Specification of LossBalancer: λ = softmax(1 / (2 c²)), c initialised to 1, or fixed weights."""

import pytest
import torch

from pcr_tta.auxiliary import LossBalancer


class TestLossBalancer:
    def test_initial_weights_are_uniform(self):
        b = LossBalancer(["a", "b", "c"])
        assert torch.allclose(b.weights(), torch.full((3,), 1 / 3))
        assert torch.equal(b.c.detach(), torch.ones(3))

    def test_formula(self):
        b = LossBalancer(["a", "b"])
        with torch.no_grad():
            b.c.copy_(torch.tensor([0.5, 2.0]))
        expected = torch.softmax(torch.tensor([1 / (2 * 0.25), 1 / (2 * 4.0)]), 0)
        assert torch.allclose(b.weights(), expected)
        total = b({"a": torch.tensor(1.0), "b": torch.tensor(3.0)})
        assert torch.allclose(total, expected[0] + 3 * expected[1])

    def test_learnable_c_receives_gradient(self):
        b = LossBalancer(["a", "b"])
        b({"a": torch.tensor(1.0), "b": torch.tensor(3.0)}).backward()
        assert b.c.grad is not None and b.c.grad.abs().sum() > 0

    def test_fixed_weights(self):
        b = LossBalancer(["a", "b"], weights={"a": 1.0, "b": 0.5})
        assert not b.learnable and list(b.parameters()) == []
        assert float(b({"a": torch.tensor(2.0), "b": torch.tensor(2.0)})) == 3.0

    def test_exceptions(self):
        with pytest.raises(ValueError, match="unique"):
            LossBalancer(["a", "a"])
        with pytest.raises(ValueError, match="missing"):
            LossBalancer(["a", "b"], weights={"a": 1.0})
        with pytest.raises(KeyError):
            LossBalancer(["a", "b"])({"a": torch.tensor(1.0)})
