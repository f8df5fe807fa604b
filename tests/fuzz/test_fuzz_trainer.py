"""Fuzz MetaAuxTrainer: construction/config, and ``joint_step`` / ``meta_step`` on fuzzed batches of pairs.

A step either trains (finite losses, finite parameters afterwards) or raises a clear error and leaves nothing
behind (no ``.grad`` left on any parameter, no parameter changed); see ``_oracle.py``.
"""

from __future__ import annotations

import math
from typing import Any

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fuzz._oracle import (
    FUZZ,
    Outcome,
    check,
    classify,
    cloud_specs,
    finite_params_problem,
    first_problem,
    make_cloud,
    make_transform_value,
    transform_specs,
)
from helpers import seeded, snapshot, tiny_model
from pcr_tta import MetaAuxTrainer, TrainerConfig, TTAWrapper
from pcr_tta.geometry import apply_transform
from pcr_tta.types import RegistrationPair

NAN = math.nan


def _wrapper() -> TTAWrapper:
    return seeded(lambda: TTAWrapper(tiny_model(max_points=60), aux_tasks=["reconstruction", "correspondence"],
                                     steps=1, lr=1e-3))


def _good_pair(seed: int = 0) -> RegistrationPair:
    from fuzz._oracle import good_cloud

    src = good_cloud(60, seed)
    T = make_transform_value({"kind": "rigid", "seed": seed})
    return RegistrationPair(src, apply_transform(T.float(), src), T, {"name": f"good-{seed}"})


# ------------------------------------------------------------------------------------------------ construction
trainer_kwargs = st.fixed_dictionaries(
    {},
    optional={
        "inner_steps": st.sampled_from([0, 1, 2, -1, 2.5, "1", None, True]),
        "inner_lr": st.sampled_from([1e-3, 0.0, -1e-3, NAN, math.inf, None, "1e-3"]),
        "outer_lr": st.sampled_from([1e-3, 0.0, -1e-3, NAN, math.inf, None]),
        "joint_lr": st.sampled_from([1e-3, 0.0, -1.0, NAN, math.inf, "0.1"]),
        "first_order": st.sampled_from([True, False, "yes", None, 0]),
        "outer_optimizer": st.sampled_from(["adam", "sgd", "rmsprop", "Adam", None]),
        "aux_weight": st.sampled_from([1.0, 0.0, -1.0, NAN, math.inf, "1"]),
        "grad_clip": st.sampled_from([None, 10.0, 0.0, -1.0, NAN, "10"]),
        "seed": st.sampled_from([0, 3, -1, 1.5, "0", None, 2**70]),
        "epochs": st.sampled_from([1, -1]),
        "bogus_option": st.just(1),
    },
)
config_choices = st.sampled_from(["none", "none", "default", "dict", "string"])


def _config(choice: str) -> Any:
    return {"none": None, "default": TrainerConfig(inner_steps=1), "dict": {"inner_steps": 1}, "string": "cfg"}[choice]


def _config_problem(trainer: MetaAuxTrainer, kwargs: dict[str, Any]) -> str | None:
    c = trainer.config

    def real(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if not (isinstance(c.inner_steps, int) and not isinstance(c.inner_steps, bool) and c.inner_steps >= 0):
        return f"accepted inner_steps={c.inner_steps!r}"
    for name in ("inner_lr", "outer_lr", "joint_lr", "aux_weight"):
        v = getattr(c, name)
        if not (real(v) and v >= 0):
            return f"accepted {name}={v!r}"
    if c.grad_clip is not None and not (isinstance(c.grad_clip, (int, float)) and not isinstance(c.grad_clip, bool)
                                        and c.grad_clip > 0):  # inf means "no clipping" and is valid; NaN is not
        return f"accepted grad_clip={c.grad_clip!r}"
    if c.outer_optimizer not in ("adam", "sgd"):
        return f"accepted outer_optimizer={c.outer_optimizer!r}"
    if not isinstance(c.first_order, bool):
        return f"accepted first_order={c.first_order!r}"
    if not (isinstance(c.seed, int) and not isinstance(c.seed, bool)):
        return f"accepted seed={c.seed!r}"
    return None


def run_trainer_construction(config_choice: str, kwargs: dict[str, Any], phase: str) -> Outcome:
    """Construct a trainer with fuzzed settings; if accepted, check them and take one step on a good pair."""
    kw = dict(kwargs)
    epochs = kw.pop("epochs", None)
    holder: dict[str, MetaAuxTrainer] = {}

    def build() -> MetaAuxTrainer:
        holder["t"] = MetaAuxTrainer(_wrapper(), config=_config(config_choice), **kw)
        return holder["t"]

    mention = list(kw) + ["config"] + [repr(v) for v in kw.values() if len(repr(v)) < 40]
    outcome = classify(build, check_result=lambda t: _config_problem(t, kw), mention=mention)
    if outcome.kind != "ok":
        return outcome
    trainer = holder["t"]
    if epochs is not None:
        fit = trainer.fit_joint if phase == "joint" else trainer.fit_meta
        return classify(lambda: fit([[_good_pair()]], epochs=epochs, progress=False),
                        check_result=lambda h: None if epochs >= 0 else f"accepted epochs={epochs}",
                        mention=("epochs", str(epochs)))
    return _step(trainer, [_good_pair()], phase)


# ------------------------------------------------------------------------------------------------ steps
def _step_problem(trainer: MetaAuxTrainer, record: Any) -> str | None:
    if not isinstance(record, dict):
        return f"step returned {type(record).__name__}"
    bad = {k: v for k, v in record.items() if isinstance(v, float) and not math.isfinite(v)}
    if record.get("pairs") == 0:  # every pair was skipped (too few points): no step, losses undefined (NaN)
        bad = {}
    return first_problem(f"non-finite record entries {bad}" if bad else None,
                         finite_params_problem(trainer.wrapper, "parameters after the step"))


def _step(trainer: MetaAuxTrainer, batch: Any, phase: str) -> Outcome:
    before = snapshot(trainer.wrapper)
    step_before = trainer.step

    def after_error() -> str | None:
        leaked = [n for n, p in trainer.wrapper.named_parameters() if p.grad is not None]
        if leaked:
            return f"failed step left gradients on {leaked[:3]} (they leak into the next step)"
        changed = [k for k, v in trainer.wrapper.state_dict().items() if not torch.equal(v, before[k])]
        if changed:
            return f"failed step changed {changed[:3]}"
        if trainer.step != step_before:
            return "failed step advanced the step counter"
        return None

    fn = trainer.joint_step if phase == "joint" else trainer.meta_step
    return classify(lambda: fn(batch), check_result=lambda r: _step_problem(trainer, r),
                    mention=("pair", "batch", "source", "target", "T_target_source", "ground truth", "points"),
                    after_error=after_error)


pair_specs = st.fixed_dictionaries(
    {
        "source": cloud_specs(max_mutations=1),
        "target": st.one_of(st.just("moved"), st.just("moved"), cloud_specs(max_mutations=1)),
        "gt": transform_specs(),
        "kind": st.sampled_from(["pair", "pair", "pair", "pair", "tuple", "dict", "none", "guarded"]),
    }
)
batch_specs = st.one_of(
    st.lists(pair_specs, min_size=0, max_size=3),
    st.sampled_from(["none", "single_pair", "string", "generator"]),
)


def _make_pair(spec: dict[str, Any]) -> Any:
    src = make_cloud(spec["source"])
    T = make_transform_value(spec["gt"])
    if spec["target"] == "moved" and isinstance(src, torch.Tensor) and src.dim() == 2 and src.shape[-1] == 3 \
            and src.is_floating_point() and src.layout == torch.strided and src.device.type == "cpu" \
            and isinstance(T, torch.Tensor) and T.shape == (4, 4) and T.is_floating_point():
        tgt = apply_transform(T.to(src.dtype), src.detach())
    else:
        tgt = make_cloud(spec["source"] if spec["target"] == "moved" else spec["target"])
    kind = spec["kind"]
    if kind == "tuple":
        return (src, tgt, T)
    if kind == "dict":
        return {"source": src, "target": tgt, "T_target_source": T}
    if kind == "none":
        return None
    pair = RegistrationPair(src, tgt, T, {"name": "fuzz"})
    return pair.without_ground_truth() if kind == "guarded" else pair


def _make_batch(spec: Any) -> Any:
    if isinstance(spec, list):
        return [_make_pair(p) for p in spec]
    return {"none": None, "single_pair": _good_pair(), "string": "batch",
            "generator": (p for p in [_good_pair()])}[spec]


#: Ground truths that are not rigid transforms: training on them must be refused (issue 10), not silently done.
NON_RIGID = ("scaled", "reflected", "sheared", "last_row")


def run_step(batch_spec: Any, phase: str, inner_steps: int) -> Outcome:
    trainer = MetaAuxTrainer(_wrapper(), inner_steps=inner_steps, inner_lr=1e-3, outer_lr=1e-3)
    # Building the pair is an entry point too: RegistrationPair refuses bad clouds and non-rigid ground truth.
    made = classify(lambda: _make_batch(batch_spec))
    if made.kind != "ok":
        return made
    outcome = _step(trainer, _make_batch(batch_spec), phase)
    if outcome.kind == "ok" and isinstance(batch_spec, list):
        bad = [p["gt"]["kind"] for p in batch_spec if p["kind"] == "pair" and p["gt"]["kind"] in NON_RIGID]
        if bad:
            return Outcome("leak", f"silently wrong result: trained on non-rigid ground truth ({', '.join(bad)})")
    return outcome


phases = st.sampled_from(["joint", "meta"])


@settings(FUZZ, max_examples=40)
@given(config_choices, trainer_kwargs, phases)
def test_trainer_construction_validates_settings(config_choice, kwargs, phase):
    """Invalid trainer settings are refused at construction, naming the setting."""
    check(run_trainer_construction(config_choice, kwargs, phase))


@settings(FUZZ, max_examples=50)
@given(batch_specs, phases, st.sampled_from([0, 1]))
def test_steps_on_fuzzed_batches(batch_spec, phase, inner_steps):
    """A step trains sanely or fails clearly without leaving gradients or changed state."""
    check(run_step(batch_spec, phase, inner_steps))


ENTRY_POINTS = {
    "MetaAuxTrainer(...) construction": ((config_choices, trainer_kwargs, phases), run_trainer_construction, 40),
    "trainer.joint_step / meta_step": ((batch_specs, phases, st.sampled_from([0, 1])), run_step, 50),
}
