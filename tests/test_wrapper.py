"""Specification of TTAWrapper: per-pair adaptation that never touches the wrapped model."""

import gc
import warnings

import numpy as np
import pytest
import torch
from helpers import assert_bit_identical, snapshot, surface_pair

from pcr_tta import TTAWrapper
from pcr_tta.auxiliary import AuxiliaryTask
from pcr_tta.types import GroundTruthAccessError


class NaNTask(AuxiliaryTask):
    name = "nan"

    def loss(self, model, source, target, ctx=None):
        return model.encode(source).sum() * float("nan")


class TestConstruction:
    def test_default_tasks_by_name(self, model):
        w = TTAWrapper(model)
        assert list(w.aux_tasks) == ["reconstruction", "byol", "correspondence"]

    def test_rejects_non_protocol_model(self):
        with pytest.raises(TypeError, match="RegistrationModel"):
            TTAWrapper(torch.nn.Linear(3, 3))

    def test_unknown_task_and_bad_options(self, model):
        with pytest.raises(ValueError, match="unknown auxiliary task"):
            TTAWrapper(model, aux_tasks=["rotation"])
        with pytest.raises(ValueError, match="task_options"):
            TTAWrapper(model, aux_tasks=["byol"], task_options={"reconstruction": {"k": 4}})
        with pytest.raises(ValueError, match="norm"):
            TTAWrapper(model, norm="train")

    def test_adapt_selectors(self, model):
        enc = TTAWrapper(model, adapt="shared").adapt_names
        assert enc and all(n.startswith("model.encoder.") for n in enc)
        glob = TTAWrapper(model, adapt=["model.rejector.*"]).adapt_names
        assert glob and all(n.startswith("model.rejector.") for n in glob)
        pred = TTAWrapper(model, adapt=lambda n: n.endswith("bias")).adapt_names
        assert pred and all(n.endswith("bias") for n in pred)
        with pytest.raises(ValueError, match="matches no parameter"):
            TTAWrapper(model, adapt=["model.nothing.*"])

    def test_balancer_is_never_adapted(self, model):
        w = TTAWrapper(model, adapt="all")
        assert not any(n.startswith("balancer.") for n in w.adapt_names)
        assert any(n.startswith("aux_tasks.") for n in w.adapt_names)


class TestNoMutation:
    @pytest.mark.parametrize("norm", ["frozen", "batch"])
    @pytest.mark.parametrize("optimizer", ["sgd", "adam"])
    def test_parameters_and_buffers_bit_identical(self, model, pair, norm, optimizer):
        w = TTAWrapper(model, steps=2, lr=1e-2, optimizer=optimizer, norm=norm)
        before, wrapper_before = snapshot(model), snapshot(w)
        flags = [m.training for m in model.modules()]
        for seed in range(3):
            w(surface_pair(seed))
        assert_bit_identical(model, before)
        assert_bit_identical(w, wrapper_before)
        assert [m.training for m in model.modules()] == flags  # mode flags restored too

    def test_adapted_tensors_never_alias_the_model(self, model, pair):
        w = TTAWrapper(model, steps=0)  # even with zero steps the copies are separate storage
        adapted = w.adapt(pair).params
        live = dict(w.named_parameters())
        assert adapted.keys() == set(w.adapt_names)
        for name, t in adapted.items():
            assert t.data_ptr() != live[name].data_ptr(), name
            assert torch.equal(t, live[name])

    def test_adaptation_changes_the_copy(self, model, pair):
        w = TTAWrapper(model, steps=2, lr=1e-2)
        adapted = w.adapt(pair).params
        live = dict(w.named_parameters())
        assert any(not torch.equal(adapted[n], live[n]) for n in adapted)

    def test_memory_flat_over_repeated_calls(self, model):
        w = TTAWrapper(model, aux_tasks=["correspondence", "reconstruction"], steps=1, lr=1e-3)
        pairs = [surface_pair(i, n=120) for i in range(2)]

        def live_tensors() -> int:
            gc.collect()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # touching deprecated torch module attributes warns
                return sum(1 for o in gc.get_objects() if isinstance(o, torch.Tensor))

        for p in pairs:
            w(p)
        start = live_tensors()
        for i in range(30):
            w(pairs[i % 2])
        assert live_tensors() <= start  # nothing accumulates per call (the benchmark runs 1,000 calls)


class TestSemantics:
    def test_zero_steps_reproduces_base_model_exactly(self, model, pair):
        w = TTAWrapper(model, steps=0)
        model.eval()
        with torch.no_grad():
            base = model(pair.source, pair.target)
        out = w(pair)
        assert torch.equal(out.transform, base.transform)
        assert torch.equal(out.inlier_logits, base.inlier_logits)
        assert torch.equal(w.register(pair).transform, base.transform)

    def test_repeatable_with_seed_and_generator(self, model, pair):
        w = TTAWrapper(model, steps=2, lr=1e-2)
        a, b = w(pair), w(pair)
        assert torch.equal(a.transform, b.transform)
        g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
        assert torch.equal(w(pair, generator=g1).transform, w(pair, generator=g2).transform)
        c = w(pair, generator=torch.Generator().manual_seed(8))
        assert c.extras["tta"].losses != a.extras["tta"].losses

    def test_register_with_adapted_params_equals_forward(self, model, pair):
        w = TTAWrapper(model, steps=2, lr=1e-2)
        adapted = w.adapt(pair)
        assert torch.equal(w.register(pair, params=adapted.params).transform, w(pair).transform)

    def test_diagnostics(self, model, pair):
        out = TTAWrapper(model, steps=3, lr=1e-3)(pair)
        diag = out.extras["tta"]
        assert diag.steps == 3 and len(diag.losses) == 3 and len(diag.task_losses) == 3
        assert set(diag.task_losses[0]) == {"reconstruction", "byol", "correspondence"}
        assert diag.accepted and diag.finite and diag.fallback_reason is None
        assert 0 < diag.adapt_seconds <= diag.total_seconds

    def test_adam_lowers_the_aux_loss(self, model, pair):
        w = TTAWrapper(model, aux_tasks=["reconstruction"], steps=8, lr=3e-3, optimizer="adam")
        losses = w(pair).extras["tta"].losses
        assert losses[-1] < losses[0]

    def test_ground_truth_is_never_read(self, model, pair):
        guarded = pair.without_ground_truth()
        with pytest.raises(GroundTruthAccessError):
            _ = guarded.T_target_source
        out = TTAWrapper(model, steps=1, lr=1e-3)(guarded)
        assert out.transform.shape == (4, 4)

    def test_numpy_inputs_accepted(self, model, pair):
        w = TTAWrapper(model, steps=0)
        out = w(pair.source.numpy().astype(np.float64), pair.target.numpy())
        assert torch.equal(out.transform, w(pair).transform)


class TestFallback:
    def test_non_finite_loss_falls_back_and_is_flagged(self, model, pair):
        w = TTAWrapper(model, aux_tasks=[NaNTask()], steps=2, lr=1e-2)
        out = w(pair)
        diag = out.extras["tta"]
        assert not diag.finite and not diag.accepted and "non-finite" in diag.fallback_reason
        assert torch.equal(out.transform, w.register(pair).transform)

    def test_loss_decreased_rule(self, model, pair):
        # A huge step makes the loss explode: the rule must reject it and return the unadapted estimate.
        w = TTAWrapper(model, aux_tasks=["reconstruction"], steps=1, lr=1e3, accept="loss_decreased")
        out = w(pair)
        diag = out.extras["tta"]
        assert len(diag.losses) == 2
        assert diag.losses[1] > diag.losses[0]
        assert not diag.accepted and torch.equal(out.transform, w.register(pair).transform)
        small = TTAWrapper(model, aux_tasks=["reconstruction"], steps=3, lr=3e-3, optimizer="adam", accept="loss_decreased")
        assert small(pair).extras["tta"].accepted

    def test_callable_rule(self, model, pair):
        w = TTAWrapper(model, steps=1, lr=1e-2, accept=lambda base, adapted, diag: False)
        out = w(pair)
        assert out.extras["tta"].fallback_reason == "rejected by the acceptance rule"
        assert torch.equal(out.transform, w.register(pair).transform)


class TestEarlyExit:
    """``early_exit=τ``: a pair whose unadapted inlier ratio is at least τ is not adapted."""

    def test_confident_pair_is_not_adapted_and_costs_one_plain_registration(self, model, pair):
        ratio = TTAWrapper(model, steps=0).register(pair).inlier_ratio
        w = TTAWrapper(model, steps=3, lr=1e-2, early_exit=ratio)  # the pair is exactly at the threshold: exits
        out = w(pair)
        diag = out.extras["tta"]
        assert diag.early_exit and not diag.accepted and diag.losses == [] and diag.adapt_seconds == 0.0
        assert "early exit" in diag.fallback_reason and set(diag.phases) == {"register_base"}
        assert torch.equal(out.transform, w.register(pair).transform)

    def test_unconfident_pair_is_adapted_as_without_the_rule(self, model, pair):
        ratio = TTAWrapper(model, steps=0).register(pair).inlier_ratio
        assert ratio < 1.0  # else no threshold above it exists in [0, 1]
        w = TTAWrapper(model, steps=2, lr=1e-2)  # one wrapper: a second one would draw other task heads
        plain = w(pair)
        w.early_exit = min(1.0, ratio + 1e-6)
        gated = w(pair)
        diag = gated.extras["tta"]
        assert not diag.early_exit and diag.accepted and len(diag.losses) == 2
        assert "register_base" in diag.phases
        assert torch.equal(gated.transform, plain.transform)

    def test_zero_steps_ignores_the_rule(self, model, pair):
        out = TTAWrapper(model, steps=0, early_exit=0.0)(pair)
        assert not out.extras["tta"].early_exit and out.extras["tta"].accepted

    @pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), True, "0.5"])
    def test_threshold_must_be_an_inlier_ratio(self, model, bad):
        with pytest.raises(ValueError, match="early_exit must be None or an inlier ratio"):
            TTAWrapper(model, early_exit=bad)


class TestBadInput:
    @pytest.mark.parametrize(
        "source, message",
        [
            (torch.rand(3, 100), "3xN"),
            (torch.rand(100, 2), r"\(N, 3\)"),
            (torch.rand(0, 3), "empty"),
            (torch.rand(2, 3), "at least 3"),
            (torch.tensor([[0.0, 0.0, float("nan")]] * 10), "NaN"),
            (torch.tensor([[0.0, 0.0, float("inf")]] * 10), "infinite"),
            (torch.randint(0, 5, (10, 3)), "floating-point"),
        ],
    )
    def test_clear_errors(self, model, pair, source, message):
        w = TTAWrapper(model, steps=1)
        with pytest.raises((ValueError, TypeError), match=message):
            w(source, pair.target)

    def test_float64_clouds_are_cast_to_the_models_dtype_and_the_transform_returns_in_float64(self, model, pair):
        """Any floating input is accepted (numpy or torch, either cloud); the transform comes back in the callers'
        promoted dtype, equal to the float32 registration's."""
        w = TTAWrapper(model, steps=0)
        ref = w.register(pair.source, pair.target)
        for src, tgt in [(pair.source.double(), pair.target.double()), (pair.source.double(), pair.target),
                         (pair.source.numpy().astype(np.float64), pair.target)]:
            out = w.register(src, tgt)
            assert out.transform.dtype == torch.float64
            torch.testing.assert_close(out.transform.float(), ref.transform)
        assert w.register(pair.source.numpy(), pair.target.numpy()).transform.dtype == torch.float32

    def test_integer_clouds_are_refused_as_numpy_too(self, model, pair):
        w = TTAWrapper(model, steps=0)
        with pytest.raises(TypeError, match="floating-point coordinates in metres.*int64"):
            w.register(pair.source.numpy().astype(np.int64), pair.target)

    def test_missing_target(self, model, pair):
        with pytest.raises(ValueError, match="target"):
            TTAWrapper(model)(pair.source)
        with pytest.raises(ValueError, match="not both"):
            TTAWrapper(model)(pair, pair.target)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
class TestCUDA:
    def test_adapts_on_gpu_without_mutation(self, model, pair):
        model = model.cuda()
        w = TTAWrapper(model, steps=2, lr=1e-2).cuda()
        before = snapshot(model)
        out = w(pair.to("cuda"))
        assert out.transform.device.type == "cuda"
        assert_bit_identical(model, before)

    def test_cpu_inputs_for_gpu_model_are_rejected(self, model, pair):
        w = TTAWrapper(model.cuda(), steps=1)
        with pytest.raises(ValueError, match="cuda"):
            w(pair)


class QuadraticTask(AuxiliaryTask):
    """A task with its own parameter and loss ``(w - 1)²``: SGD with ``lr > 1`` diverges geometrically."""

    name = "quadratic"

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))

    def loss(self, model, source, target, ctx=None):
        return (self.w - 1.0) ** 2 + 0.0 * model.encode(source).sum()


class TestFallbacksAndGuards:
    def test_adapted_solver_error_falls_back_to_the_base_prediction(self, model, pair, monkeypatch):
        """Any failure of the adapted registration (here the solver) answers with the unadapted model."""
        w = TTAWrapper(model, aux_tasks=["reconstruction"], steps=1, lr=1e-2)
        base = w.register(pair)
        original = type(model).procrustes
        reference = {n: p.detach().clone() for n, p in model.encoder.named_parameters()}

        def failing(self, *args, **kwargs):
            adapted = any(not torch.equal(p, reference[n]) for n, p in self.encoder.named_parameters())
            if adapted:
                raise torch.linalg.LinAlgError("linalg.svd: the algorithm failed to converge")
            return original(self, *args, **kwargs)

        monkeypatch.setattr(type(model), "procrustes", failing)
        out = w(pair)
        diag = out.extras["tta"]
        assert not diag.accepted and "LinAlgError" in diag.fallback_reason
        assert torch.equal(out.transform, base.transform)

    def test_divergence_guard(self, model, pair):
        w = TTAWrapper(model, aux_tasks=[QuadraticTask()], steps=5, lr=10.0, adapt="auxiliary")
        diag = w(pair).extras["tta"]
        assert diag.finite and not diag.accepted and "diverged" in diag.fallback_reason
        off = TTAWrapper(model, aux_tasks=[QuadraticTask()], steps=5, lr=10.0, adapt="auxiliary",
                         divergence_ratio=None)
        assert off(pair).extras["tta"].accepted

    def test_overflowing_parameters_are_non_finite(self, model, pair):
        w = TTAWrapper(model, aux_tasks=[QuadraticTask()], steps=40, lr=1e4, adapt="auxiliary", divergence_ratio=None)
        diag = w(pair).extras["tta"]
        assert not diag.finite and not diag.accepted

    def test_loss_decreased_compares_the_same_draws(self, model, pair):
        """With lr = 0 nothing changes, so the rule must reject every pair (it used to accept some by chance)."""
        for seed in range(6):
            w = TTAWrapper(model, steps=2, lr=0.0, accept="loss_decreased", seed=seed, resample="step")
            diag = w(pair).extras["tta"]
            assert diag.losses[-1] == diag.losses[0]
            assert not diag.accepted and diag.fallback_reason == "auxiliary loss did not decrease"


class TestDtypeDeviceAndModes:
    def test_float64_model_adapts_with_tasks_built_by_name(self, model, pair):
        w = TTAWrapper(model.double(), steps=2, lr=1e-3)
        out = w(pair.source.double(), pair.target.double())
        diag = out.extras["tta"]
        assert diag.accepted and len(diag.losses) == 2 and out.transform.dtype == torch.float64
        assert all(p.dtype == torch.float64 for p in w.parameters())

    def test_adapts_under_inference_mode(self, model, pair):
        """``torch.inference_mode()`` must not silently turn TTA into a no-op."""
        w = TTAWrapper(model, aux_tasks=["reconstruction"], steps=2, lr=1e-2)
        outside = w(pair)
        with torch.inference_mode():
            inside = w(pair.source, pair.target)
        assert inside.extras["tta"].losses == outside.extras["tta"].losses
        assert torch.equal(inside.transform, outside.transform)
        adapted = w.adapt(pair).params
        assert any(not torch.equal(adapted[n], p) for n, p in w.named_parameters() if n in adapted)


class TestNamesAreChecked:
    def test_misspelt_param_name_in_register(self, model, pair):
        w = TTAWrapper(model, steps=0)
        name = next(n for n, _ in w.named_parameters())
        with pytest.raises(ValueError, match="did you mean"):
            w.register(pair, params={name[:-1] + "x": torch.zeros(1)})
        with pytest.raises(ValueError, match="is \\(1,\\)"):
            w.register(pair, params={name: torch.zeros(1)})

    def test_misspelt_task_option(self, model):
        with pytest.raises(TypeError, match="max_translaton"):
            TTAWrapper(model, aux_tasks=["correspondence"], task_options={"correspondence": {"max_translaton": 0.3}})

    @pytest.mark.parametrize("weights, message", [({"reconstruction": 1.0, "rotation": 1.0}, "unknown"),
                                                  ({"reconstruction": float("nan")}, "finite"),
                                                  ({"reconstruction": -1.0}, ">= 0")])
    def test_bad_task_weights(self, model, weights, message):
        with pytest.raises(ValueError, match=message):
            TTAWrapper(model, aux_tasks=["reconstruction"], task_weights=weights)

    @pytest.mark.parametrize("kwargs, error, message", [
        ({"aux_tasks": "byol"}, TypeError, "aux_tasks=\\['byol'\\]"),
        ({"adapt": 123}, TypeError, "adapt"),
        ({"resample": "never"}, ValueError, "resample"),
        ({"divergence_ratio": 0.5}, ValueError, "divergence_ratio"),
        ({"seed": 1.5}, TypeError, "seed"),
        ({"seed": 2**70}, ValueError, "seed"),
        ({"task_options": {"correspondence": 5}}, TypeError, "task_options"),
        ({"reuse_encodings": "yes"}, TypeError, "reuse_encodings"),
    ])
    def test_bad_arguments_name_the_argument(self, model, kwargs, error, message):
        with pytest.raises(error, match=message):
            TTAWrapper(model, **kwargs)

    def test_non_generator(self, model, pair):
        w = TTAWrapper(model, steps=1)
        with pytest.raises(TypeError, match="torch.Generator"):
            w(pair, generator=42)
