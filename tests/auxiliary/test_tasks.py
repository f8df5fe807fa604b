"""Specification of the three auxiliary tasks: scalar losses, the right gradients, no ground truth, determinism."""

import pytest
import torch

from helpers import surface_pair, tiny_model
from pcr_tta.auxiliary import (
    BYOL,
    AuxContext,
    AuxiliaryTask,
    CorrespondenceClassification,
    Reconstruction,
    available_tasks,
    build_task,
    register_task,
)
from pcr_tta.auxiliary.byol import ViewAugmentation, normalized_mse


def grads_of(loss, module):
    names, params = zip(*[(n, p) for n, p in module.named_parameters()])
    gs = torch.autograd.grad(loss, params, allow_unused=True)
    return {n: g for n, g in zip(names, gs) if g is not None and g.abs().sum() > 0}


def clouds(n=150):
    p = surface_pair(0, n=n)
    return p.source, p.target


class TestRegistry:
    def test_builtin_names(self):
        assert {"reconstruction", "byol", "correspondence"} <= set(available_tasks())
        assert isinstance(build_task("byol", feature_dim=8), BYOL)

    def test_unknown(self):
        with pytest.raises(ValueError, match="unknown auxiliary task"):
            build_task("jigsaw")

    def test_custom_task_by_name(self):
        @register_task("feature-norm-test")
        class FeatureNorm(AuxiliaryTask):
            name = "feature-norm-test"

            def loss(self, model, source, target, ctx=None):
                return (model.encode(source).norm(dim=1) - 1).pow(2).mean()

        assert "feature-norm-test" in available_tasks()
        with pytest.raises(ValueError, match="already registered"):
            register_task("feature-norm-test")(FeatureNorm)


class TestReconstruction:
    def test_gradients_reach_encoder_and_decoder_only(self):
        model, task = tiny_model(), Reconstruction(feature_dim=8, k=4)
        src, tgt = clouds()
        loss = task.loss(model, src, tgt)
        assert loss.dim() == 0 and torch.isfinite(loss)
        g_model = grads_of(task.loss(model, src, tgt), model)
        assert g_model and all(n.startswith("encoder.") for n in g_model)
        assert grads_of(task.loss(model, src, tgt), task)

    def test_untrained_decoder_has_positive_loss(self):
        model, task = tiny_model(), Reconstruction(feature_dim=8, k=4)
        src, tgt = clouds()
        assert float(task.loss(model, src, tgt).detach()) > 0.1

    def test_invalid(self):
        with pytest.raises(ValueError):
            Reconstruction(feature_dim=8, k=0)


class TestBYOL:
    def test_target_gets_no_gradient_and_online_does(self):
        model, task = tiny_model(), BYOL(feature_dim=8, projection_dim=8, hidden=16, max_points=64)
        src, tgt = clouds()
        live = {"model." + n: p.detach().clone() for n, p in model.named_parameters()}
        ctx = AuxContext(reference=live, prefixes={id(model): "model."})
        loss = task.loss(model, src, tgt, ctx)
        g = grads_of(loss, task)
        assert any(n.startswith("predictor.") for n in g) and any(n.startswith("projector.") for n in g)
        assert grads_of(task.loss(model, src, tgt, ctx), model)

    def test_reference_parameters_are_used(self):
        model, task = tiny_model(), BYOL(feature_dim=8, projection_dim=8, hidden=16, max_points=64)
        src, tgt = clouds()
        same = {"model." + n: p.detach() for n, p in model.named_parameters()}
        other = {k: torch.randn_like(v) for k, v in same.items()}
        prefixes = {id(model): "model."}
        a = task.loss(model, src, tgt, AuxContext(torch.Generator().manual_seed(0), same, prefixes))
        b = task.loss(model, src, tgt, AuxContext(torch.Generator().manual_seed(0), other, prefixes))
        assert not torch.allclose(a, b)

    def test_normalized_mse(self):
        x = torch.randn(5, 4)
        assert torch.allclose(normalized_mse(x, 3 * x), torch.zeros(()), atol=1e-6)
        assert torch.allclose(normalized_mse(x, -x), torch.full((), 4.0), atol=1e-6)

    def test_augmentation_is_seeded(self):
        src, _ = clouds()
        aug = ViewAugmentation()
        a = aug(src, torch.Generator().manual_seed(1))
        assert torch.equal(a, aug(src, torch.Generator().manual_seed(1)))
        assert not torch.allclose(a, src)

    def test_invalid(self):
        with pytest.raises(ValueError, match="ema_decay"):
            BYOL(feature_dim=8, ema_decay=1.5)


class TestCorrespondence:
    def test_trains_the_rejector(self):
        model, task = tiny_model(), CorrespondenceClassification(max_points=128)
        src, tgt = clouds()
        loss = task.loss(model, src, tgt)
        assert loss.dim() == 0 and torch.isfinite(loss)
        g = grads_of(task.loss(model, src, tgt), model)
        assert g and all(n.startswith("rejector.") for n in g)

    def test_matches_of_a_perfect_descriptor_are_all_inliers(self):
        # With descriptors equal to the coordinates and no motion or noise, every mutual match pairs a point with its
        # own moved copy: all labels must be positive, so the loss is the BCE of an all-inlier batch.
        model = tiny_model()
        model.encode = lambda pts: pts
        task = CorrespondenceClassification(max_rotation_deg=0.0, max_translation=0.0, jitter=0.0, keep_ratio=1.0)
        seen = {}
        orig = model.reject

        def spy(s, t, c):
            seen["residual"] = (s[c[:, 0]] - t[c[:, 1]]).norm(dim=1)
            return orig(s, t, c)

        model.reject = spy
        src, tgt = clouds()
        task.loss(model, src, tgt)
        assert seen["residual"].numel() == min(src.shape[0], model.max_correspondences) and float(seen["residual"].max()) < 1e-6

    def test_deterministic_given_generator(self):
        model, task = tiny_model(), CorrespondenceClassification(max_points=128)
        src, tgt = clouds()
        a = task.loss(model, src, tgt, AuxContext(torch.Generator().manual_seed(3)))
        b = task.loss(model, src, tgt, AuxContext(torch.Generator().manual_seed(3)))
        assert torch.equal(a, b)

    def test_invalid(self):
        with pytest.raises(ValueError, match="keep_ratio"):
            CorrespondenceClassification(keep_ratio=0.0)


def test_a_task_reaches_the_parameters_unless_it_reads_only_a_non_differentiable_reject():
    """``differentiable_for``: True by default; the tasks that read only ``reject`` follow the model's
    ``differentiable_rejection`` (False for DHVR's pseudo logits, native and adapted)."""
    from pcr_tta.auxiliary import InlierEntropy
    from pcr_tta.backbones import DHVRModel
    from pcr_tta.protocol import RegistrationModel

    model = tiny_model()
    assert RegistrationModel.differentiable_rejection and model.differentiable_rejection
    assert DHVRModel.differentiable_rejection is False
    assert Reconstruction(feature_dim=8).differentiable_for(model) and BYOL(feature_dim=8).differentiable_for(model)
    for task in (CorrespondenceClassification(), InlierEntropy()):
        assert task.differentiable_for(model)
        model.differentiable_rejection = False
        assert not task.differentiable_for(model)
        model.differentiable_rejection = True
