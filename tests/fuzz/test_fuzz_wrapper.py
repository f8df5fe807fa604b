"""Fuzz the TTAWrapper edge: construction arguments, ``wrapper(src, tgt)``, ``.adapt`` and ``.register``.

Every input must give a sane result (finite rigid 4x4, right shapes, the wrapped model bit-identical afterwards)
or a clear error naming the argument; see ``_oracle.py``.
"""

from __future__ import annotations

import inspect
import math
from functools import lru_cache
from typing import Any

import numpy as np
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
    first_problem,
    make_cloud,
    transform_problem,
)
from helpers import assert_bit_identical, seeded, snapshot, tiny_model
from pcr_tta import TTAWrapper
from pcr_tta.geometry import apply_transform, random_transform
from pcr_tta.types import RegistrationResult

NAN = math.nan


def _always(name: str) -> bool:  # picklable, readable predicates for ``adapt=``
    return True


def _never(name: str) -> bool:
    return False


def _accept_all(base, adapted, diag) -> bool:
    return True


# ------------------------------------------------------------------------------------------------ strategies
TASK_CHOICES = (
    ("reconstruction",), ("correspondence",), ("reconstruction", "correspondence"), ("reconstruction", "byol"),
    "reconstruction", "byol", (), ("reconstruction", "reconstruction"), ("nope",), (123,), None, [b"byol"],
)

wrapper_kwargs = st.fixed_dictionaries(
    {},
    optional={
        "aux_tasks": st.sampled_from(TASK_CHOICES),
        "steps": st.one_of(st.integers(-2, 3), st.sampled_from([2.5, "5", None, True, NAN, 1.0, -0.0])),
        "lr": st.sampled_from([1e-3, 0.0, -1e-3, NAN, math.inf, None, "0.1", 1e6, True, 2.5e-5]),
        "optimizer": st.sampled_from(["sgd", "adam", "SGD", "rmsprop", None, 1]),
        "adapt": st.sampled_from(["shared", "primary", "auxiliary", "all", ("shared", "primary"), "model.encoder.*",
                                  "nomatch*", 123, None, [], _always, _never, ("shared", 5)]),
        "norm": st.sampled_from(["frozen", "batch", "Batch", None, 1]),
        "accept": st.sampled_from([None, "loss_decreased", "inlier_ratio", "bogus", _accept_all, 5]),
        "task_weights": st.sampled_from([
            None, {"reconstruction": 1.0, "correspondence": 0.5}, {"reconstruction": NAN, "correspondence": 1.0},
            {"reconstruction": -1.0, "correspondence": 1.0},
            {"reconstruction": 1.0, "correspondence": 1.0, "unknown": 1.0}, {}, "weights",
            {"reconstruction": "1", "correspondence": 1.0},
        ]),
        "task_options": st.sampled_from([
            None, {"correspondence": {"max_translation": 0.3}}, {"correspondence": {"max_translaton": 0.3}},
            {"unknown": {}}, {"correspondence": 5}, {"reconstruction": {"max_points": -5}},
        ]),
        "seed": st.sampled_from([0, 7, -1, 2**70, 1.5, "0", None]),
        "grad_clip": st.sampled_from([None, 1.0, 0.0, -1.0, NAN, math.inf, "1"]),
    },
)
model_choices = st.sampled_from(["tiny", "tiny", "tiny", "tiny", "none", "linear", "double"])


def _model(choice: str) -> Any:
    if choice == "none":
        return None
    if choice == "linear":
        return torch.nn.Linear(3, 3)
    model = tiny_model(max_points=60)
    return model.double() if choice == "double" else model


def _pair(seed: int = 0, n: int = 60, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    from fuzz._oracle import good_cloud

    src = good_cloud(n, seed).to(dtype)
    T = random_transform(torch.Generator().manual_seed(seed), max_angle_deg=20.0, max_translation=0.1,
                         dtype=torch.float64)
    return src, apply_transform(T.to(dtype), src)


# ------------------------------------------------------------------------------------------------ result checks
def result_problem(result: Any, src: Any = None, tgt: Any = None) -> str | None:
    if not isinstance(result, RegistrationResult):
        return f"returned {type(result).__name__}, expected RegistrationResult"
    corr, logits = result.correspondences, result.inlier_logits
    problem = transform_problem(result.transform)
    if problem:
        return problem
    if corr.dim() != 2 or corr.shape[1] != 2 or corr.dtype != torch.int64:
        return f"correspondences have shape {tuple(corr.shape)} dtype {corr.dtype}, expected (K, 2) int64"
    if logits.shape != (corr.shape[0],):
        return f"inlier_logits shape {tuple(logits.shape)} does not match {corr.shape[0]} correspondences"
    if not bool(torch.isfinite(logits).all()):
        return "inlier_logits contain NaN/inf"
    for col, pts in ((0, result.source_points), (1, result.target_points)):
        if pts is not None and corr.numel() and int(corr[:, col].max()) >= pts.shape[0]:
            return f"correspondence column {col} indexes past the {pts.shape[0]} points"
    diag = result.extras.get("tta")
    if diag is not None:
        if diag.finite and not all(math.isfinite(v) for v in diag.losses):
            return f"diagnostics say finite but losses are {diag.losses}"
        if not diag.accepted and not diag.fallback_reason:
            return "fell back without a fallback_reason"
    return None


# ------------------------------------------------------------------------------------------------ construction
def _construction_problem(wrapper: TTAWrapper, kwargs: dict[str, Any]) -> str | None:
    """An accepted construction must mean valid arguments (the issue: validate at construction, name the arg)."""
    cfg = wrapper.config

    def real(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    if not (isinstance(cfg.steps, int) and not isinstance(cfg.steps, bool) and cfg.steps >= 0):
        return f"accepted steps={kwargs.get('steps')!r}"
    if not (real(cfg.lr) and math.isfinite(cfg.lr) and cfg.lr >= 0):
        return f"accepted lr={kwargs.get('lr')!r}"
    if cfg.optimizer not in ("sgd", "adam"):
        return f"accepted optimizer={kwargs.get('optimizer')!r}"
    if cfg.grad_clip is not None and not (real(cfg.grad_clip) and cfg.grad_clip > 0):  # inf: "no clipping", valid
        return f"accepted grad_clip={kwargs.get('grad_clip')!r}"
    if not (isinstance(wrapper.seed, int) and not isinstance(wrapper.seed, bool)):
        return f"accepted seed={kwargs.get('seed')!r}"
    tasks = kwargs.get("aux_tasks")
    if isinstance(tasks, str) and list(wrapper.aux_tasks) != [tasks]:
        return f"aux_tasks={tasks!r} was iterated by character: tasks {list(wrapper.aux_tasks)}"
    weights = kwargs.get("task_weights")
    if isinstance(weights, dict):
        unknown = set(weights) - set(wrapper.aux_tasks)
        if unknown:
            return f"accepted task_weights for unknown tasks {sorted(unknown)}"
        bad = [v for v in weights.values() if not (real(v) and math.isfinite(v) and v >= 0)]
        if bad:
            return f"accepted task_weights values {bad}"
    options = kwargs.get("task_options") or {}
    for name, opts in options.items():
        task = wrapper.aux_tasks[name] if name in wrapper.aux_tasks else None
        if task is not None and isinstance(opts, dict):
            accepted = inspect.signature(type(task)).parameters
            dropped = [k for k in opts if k not in accepted]
            if dropped:
                return f"task_options[{name!r}] keys {dropped} silently dropped"
    return None


def run_construction(model_choice: str, kwargs: dict[str, Any]) -> Outcome:
    """Construct a wrapper with fuzzed arguments; if accepted, check them and register one good pair."""
    holder: dict[str, TTAWrapper] = {}

    def build() -> TTAWrapper:
        holder["w"] = seeded(lambda: TTAWrapper(_model(model_choice), **kwargs))
        return holder["w"]

    # A clear message names the argument or echoes the offending value (e.g. "unknown auxiliary task 'nope'").
    mention = list(kwargs) + ["model", "task"] + [repr(v) for v in kwargs.values() if len(repr(v)) < 40]
    outcome = classify(build, check_result=lambda w: _construction_problem(w, kwargs), mention=mention)
    if outcome.kind != "ok":
        return outcome
    w = holder["w"]
    dtype = torch.float64 if model_choice == "double" else torch.float32
    src, tgt = _pair(0, dtype=dtype)
    before = snapshot(w)
    out = classify(lambda: w(src, tgt), check_result=result_problem)
    if out.kind == "leak":
        out.detail = f"first call after an accepted construction: {out.detail}"
        return out
    try:
        assert_bit_identical(w, before)
    except AssertionError as exc:
        return Outcome("leak", f"the call modified the wrapped model: {exc}")
    return out


@settings(FUZZ, max_examples=60)
@given(model_choices, wrapper_kwargs)
def test_construction_validates_arguments(model_choice, kwargs):
    """Invalid wrapper arguments are refused at construction; accepted ones register a good pair."""
    check(run_construction(model_choice, kwargs))


# ------------------------------------------------------------------------------------------------ calls
@lru_cache(maxsize=2)
def _shared_wrapper(voxel: bool = False) -> tuple[TTAWrapper, dict[str, torch.Tensor]]:
    """One wrapper per process (calls never modify it: checked after every call); ``voxel``: the model voxelises
    clouds at 5 cm in ``preprocess``, so a cloud can drop below 3 points *after* the input checks."""
    model = tiny_model(max_points=60, voxel_size=0.05 if voxel else None)
    w = seeded(lambda: TTAWrapper(model, aux_tasks=["reconstruction", "correspondence"], steps=1, lr=1e-3))
    return w, snapshot(w)


target_specs = st.one_of(st.just("moved"), st.just("moved"), cloud_specs())
generators = st.sampled_from(["none", "none", "none", "generator", "int", "string", "numpy_rng"])


def _generator(choice: str) -> Any:
    return {
        "none": None, "generator": torch.Generator().manual_seed(3), "int": 5, "string": "seed",
        "numpy_rng": np.random.default_rng(0),
    }[choice]


def _inputs(src_spec: dict[str, Any], tgt_spec: Any) -> tuple[Any, Any]:
    src = make_cloud(src_spec)
    if tgt_spec != "moved":
        return src, make_cloud(tgt_spec)
    if isinstance(src, torch.Tensor) and src.dim() == 2 and src.shape[-1] == 3 and src.is_floating_point() \
            and src.device.type == "cpu" and src.layout == torch.strided:
        T = random_transform(torch.Generator().manual_seed(1), max_angle_deg=20.0, max_translation=0.1,
                             dtype=torch.float64)
        return src, apply_transform(T.to(src.dtype), src.detach())
    return src, make_cloud(src_spec)


def _after_call(w: TTAWrapper, snap: dict[str, torch.Tensor]) -> str | None:
    try:
        assert_bit_identical(w, snap)
    except AssertionError as exc:
        return f"the wrapped model changed: {exc}"
    leaked = [n for n, p in w.named_parameters() if p.grad is not None]
    return f"gradients left on {leaked[:3]}" if leaked else None


def run_forward(src_spec: dict[str, Any], tgt_spec: Any, gen: str, voxel: bool = False) -> Outcome:
    w, snap = _shared_wrapper(voxel)
    src, tgt = _inputs(src_spec, tgt_spec)
    generator = _generator(gen)

    def check_result(result: Any) -> str | None:
        if generator is not None and not isinstance(generator, torch.Generator):
            return f"accepted generator={generator!r}"
        return first_problem(result_problem(result), _after_call(w, snap))

    return classify(lambda: w(src, tgt, generator=generator), check_result=check_result,
                    mention=("source", "target", "generator", "points"), after_error=lambda: _after_call(w, snap))


def _adaptation_problem(w: TTAWrapper, adaptation: Any) -> str | None:
    live = dict(w.named_parameters())
    if set(adaptation.params) != set(w.adapt_names):
        return f"adapted names {sorted(adaptation.params)[:3]} differ from the selection"
    for n, t in adaptation.params.items():
        if t.shape != live[n].shape:
            return f"adapted {n} has shape {tuple(t.shape)}, expected {tuple(live[n].shape)}"
        if adaptation.diagnostics.finite and not bool(torch.isfinite(t).all()):
            return f"diagnostics say finite but adapted {n} has NaN/inf"
        if t.data_ptr() == live[n].data_ptr():
            return f"adapted {n} aliases the model's parameter"
    d = adaptation.diagnostics
    if d.finite and not all(math.isfinite(v) for v in d.losses):
        return f"diagnostics say finite but losses are {d.losses}"
    return None


def run_adapt(src_spec: dict[str, Any], tgt_spec: Any, gen: str, voxel: bool = False) -> Outcome:
    w, snap = _shared_wrapper(voxel)
    src, tgt = _inputs(src_spec, tgt_spec)
    generator = _generator(gen)

    def check_result(result: Any) -> str | None:
        if generator is not None and not isinstance(generator, torch.Generator):
            return f"accepted generator={generator!r}"
        return first_problem(_adaptation_problem(w, result), _after_call(w, snap))

    return classify(lambda: w.adapt(src, tgt, generator=generator), check_result=check_result,
                    mention=("source", "target", "generator", "points"), after_error=lambda: _after_call(w, snap))


PARAM_CHOICES = ("none", "empty", "adapted", "misspelt", "wrong_shape", "nan", "not_tensor", "int", "buffer_name")


def _params(choice: str, w: TTAWrapper) -> Any:
    name = w.adapt_names[0]
    p = dict(w.named_parameters())[name].detach()
    return {
        "none": None,
        "empty": {},
        "adapted": {n: t.detach().clone() + 1e-4 for n, t in w.named_parameters() if n in w.adapt_names},
        "misspelt": {name[:-1] + "x": p.clone()},
        "wrong_shape": {name: torch.zeros(p.numel() + 1)},
        "nan": {name: torch.full_like(p, math.nan)},
        "not_tensor": {name: 0.5},
        "int": {name: p.to(torch.int64)},
        "buffer_name": {"model.encoder.nonexistent_buffer": torch.zeros(3)},
    }[choice]


def run_register(src_spec: dict[str, Any], tgt_spec: Any, params_choice: str, voxel: bool = False) -> Outcome:
    w, snap = _shared_wrapper(voxel)
    src, tgt = _inputs(src_spec, tgt_spec)
    params = _params(params_choice, w)
    names = set(n for n, _ in w.named_parameters()) | set(n for n, _ in w.named_buffers())

    def check_result(result: Any) -> str | None:
        if params and set(params) - names:
            return f"unknown parameter names {sorted(set(params) - names)} silently ignored"
        return first_problem(result_problem(result), _after_call(w, snap))

    return classify(lambda: w.register(src, tgt, params=params), check_result=check_result,
                    mention=("source", "target", "params", "points", "parameter"),
                    after_error=lambda: _after_call(w, snap))


@settings(FUZZ, max_examples=80)
@given(cloud_specs(), target_specs, generators, st.booleans())
def test_forward_any_clouds(src_spec, tgt_spec, gen, voxel):
    """``wrapper(src, tgt)`` gives a sane result or a clear error, and never changes the model."""
    check(run_forward(src_spec, tgt_spec, gen, voxel))


@settings(FUZZ, max_examples=50)
@given(cloud_specs(), target_specs, generators, st.booleans())
def test_adapt_any_clouds(src_spec, tgt_spec, gen, voxel):
    """``wrapper.adapt`` gives fresh finite parameters of the right shapes or a clear error."""
    check(run_adapt(src_spec, tgt_spec, gen, voxel))


@settings(FUZZ, max_examples=60)
@given(cloud_specs(), target_specs, st.sampled_from(PARAM_CHOICES), st.booleans())
def test_register_any_clouds_and_params(src_spec, tgt_spec, params_choice, voxel):
    """``wrapper.register(params=)`` refuses unknown or ill-shaped parameters clearly."""
    check(run_register(src_spec, tgt_spec, params_choice, voxel))


#: Entry points for ``tools/fuzz_report.py``: name -> (strategies of the positional arguments, runner).
ENTRY_POINTS = {
    "TTAWrapper(...) construction": ((model_choices, wrapper_kwargs), run_construction, 60),
    "wrapper(src, tgt)": ((cloud_specs(), target_specs, generators, st.booleans()), run_forward, 80),
    "wrapper.adapt": ((cloud_specs(), target_specs, generators, st.booleans()), run_adapt, 50),
    "wrapper.register": ((cloud_specs(), target_specs, st.sampled_from(PARAM_CHOICES), st.booleans()), run_register,
                         60),
}
