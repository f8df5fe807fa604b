"""Fuzz the checkpoint loaders: ``MetaAuxTrainer.load_checkpoint``, ``PointDSCAdapter`` / ``DGRAdapter`` /
``DHVRAdapter.from_checkpoint`` and ``FCGFEncoder.from_official_checkpoint``.

A valid checkpoint of a tiny model is saved once; each example damages it (truncated, garbage bytes, a key dropped
or misspelt or added, a tensor reshaped, NaN or int weights, a non-tensor value, a changed trainer config...).
A loader either loads exactly a sane model (finite weights, every key accounted for, the saved config applied) or
raises a clear error and leaves the object it loads into untouched; see ``_oracle.py``.
"""

from __future__ import annotations

import io
import math
import tempfile
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fuzz._oracle import FUZZ, Outcome, check, classify, finite_params_problem, first_problem
from helpers import CoordEncoder, seeded, snapshot, surface_pair, tiny_model
from pcr_tta import MetaAuxTrainer, TTAWrapper

TARGETS = ("trainer", "trainer", "pointdsc", "dgr", "dhvr", "fcgf")
FILE_MUTATIONS = ("truncate", "garbage", "empty", "flip")
TREE_MUTATIONS = ("drop_key", "rename_key", "extra_key", "wrong_shape", "nan", "int_dtype", "not_tensor",
                  "top_list", "nested")
TRAINER_MUTATIONS = ("wrong_format", "config_changed", "config_unknown_key", "step_bad", "history_bad", "ema_drop",
                     "ema_nan", "optimizer_garbage", "phase_bad")
MUTATIONS = ("none", "none") + FILE_MUTATIONS + TREE_MUTATIONS + TRAINER_MUTATIONS

def checkpoint_specs(targets: tuple[str, ...] = TARGETS) -> st.SearchStrategy[dict[str, Any]]:
    return st.fixed_dictionaries(
        {
            "target": st.sampled_from(targets),
            "mutation": st.sampled_from(MUTATIONS),
            "index": st.integers(0, 10_000),
            "frac": st.floats(0.0, 1.0, exclude_max=True),
            "garbage": st.binary(max_size=64),
        }
    )



# ------------------------------------------------------------------------------------------------ valid states
def _trainer() -> MetaAuxTrainer:
    w = seeded(lambda: TTAWrapper(tiny_model(max_points=60), aux_tasks=["reconstruction", "correspondence"],
                                  steps=1, lr=1e-3))
    return MetaAuxTrainer(w, inner_steps=1, inner_lr=1e-3, outer_lr=1e-3)


@lru_cache(maxsize=None)
def _saved(target: str) -> bytes:
    """``torch.save`` bytes of a valid checkpoint of a tiny model for ``target``."""
    if target == "trainer":
        t = _trainer()
        t.joint_step([surface_pair(0, n=60)])  # optimizer state and history exist
        state = t.state_dict()
        state["config"]["inner_steps"] = 1
    elif target == "pointdsc":
        from pcr_tta.backbones.pointdsc import PointDSC

        state = PointDSC(num_layers=2, num_channels=16, generator=torch.Generator().manual_seed(0)).state_dict()
    elif target == "dgr":
        from pcr_tta.adapters.dgr import DGRAdapter
        from pcr_tta.backbones.dgr import DGRConfig, DGRInlierNet, DGRModel
        from pcr_tta.backbones.fcgf import FCGFConfig, FCGFEncoder

        model = seeded(lambda: DGRModel(FCGFEncoder(FCGFConfig.tiny(0.05)), DGRInlierNet(channels=8, num_layers=2, k=6),
                                        voxel_size=0.05, config=DGRConfig(min_weight_sum=0)))
        state = DGRAdapter(model).checkpoint_dict()
    elif target == "dhvr":
        from pcr_tta.adapters.dhvr import DHVRAdapter
        from pcr_tta.backbones.dhvr import DHVRModel, HoughRefiner

        state = DHVRAdapter(DHVRModel(CoordEncoder(), seeded(lambda: HoughRefiner(channels=8, num_layers=3))))\
            .checkpoint_dict()
    else:
        from pcr_tta.backbones.fcgf import FCGFConfig, ResUNetBN2C

        net = seeded(lambda: ResUNetBN2C.from_config(FCGFConfig.tiny(0.05)))
        state = {"state_dict": net.state_dict(), "config": {"normalize_feature": True}, "epoch": 3}
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def _weights(target: str, state: Any) -> dict[str, Any]:
    """The state dict the tree mutations act on."""
    if target == "trainer":
        return state["wrapper"]
    if target == "pointdsc":
        return state
    if target == "dgr":
        return state["state_dict_inlier"]
    return state["state_dict"]


def _mutate(spec: dict[str, Any]) -> tuple[bytes, str | None]:
    """Damaged checkpoint bytes and, for damage a loader must not silently accept, a description of it."""
    target, m = spec["target"], spec["mutation"]
    raw = _saved(target)
    if m == "truncate":
        return raw[: int(len(raw) * spec["frac"])], "truncated file"
    if m == "garbage":
        return spec["garbage"], "garbage file"
    if m == "empty":
        return b"", "empty file"
    if m == "flip":
        arr = bytearray(raw)
        arr[int(spec["frac"] * len(arr))] ^= 0xFF
        return bytes(arr), None  # a flipped byte inside tensor data is undetectable without a digest
    state = torch.load(io.BytesIO(raw), weights_only=True)
    weights = _weights(target, state)
    keys = [k for k, v in weights.items() if isinstance(v, torch.Tensor)]
    key = keys[spec["index"] % len(keys)]
    bad: str | None = f"{m} on {key!r}"
    if m == "none":
        bad = None
    elif m == "drop_key":
        del weights[key]
        if key.endswith("num_batches_tracked"):
            bad = None  # torch itself accepts checkpoints without BatchNorm counters (they predate them)
    elif m == "rename_key":
        weights[key[:-1] + ("x" if key[-1] != "x" else "y")] = weights.pop(key)
    elif m == "extra_key":
        weights[key + "_extra"] = torch.zeros(2)
    elif m == "wrong_shape":
        weights[key] = torch.zeros(weights[key].numel() + 1)
    elif m == "nan":
        if not weights[key].is_floating_point():
            key = next((k for k in keys if weights[k].is_floating_point()), key)
        weights[key] = torch.full_like(weights[key], math.nan)
        bad = f"NaN weights in {key!r}"
    elif m == "int_dtype":
        key = next((k for k in keys[keys.index(key):] + keys if weights[k].is_floating_point()), key)
        weights[key] = weights[key].to(torch.int64)  # loading it would truncate every weight to an integer
        bad = f"int64 weights in {key!r}"
    elif m == "not_tensor":
        weights[key] = "weights"
    elif m == "top_list":
        state = [state]
    elif m == "nested":
        state = {"state_dict": state} if target in ("pointdsc",) else {"checkpoint": state}
        bad = None if target == "pointdsc" else "nested layout"
    elif target != "trainer":
        bad = None  # trainer-only mutations leave the other formats intact
    else:
        bad = f"{m} (a trainer checkpoint that cannot be resumed as saved)"
    # Trainer-only damage (the tree mutations above are already applied by now):
    if target != "trainer" or m not in TRAINER_MUTATIONS:
        pass
    elif m == "wrong_format":
        state["format"] = "pcr_tta.MetaAuxTrainer/99"
    elif m == "config_changed":
        state["config"]["inner_steps"] = 4
        state["config"]["outer_lr"] = 0.5
        bad = None  # accepted only if the saved config is applied: checked after the load
    elif m == "config_unknown_key":
        state["config"]["inner_stepz"] = 3
    elif m == "step_bad":
        state["step"] = "three"
    elif m == "history_bad":
        state["history"] = 5
    elif m == "ema_drop":
        state["ema"].pop(next(iter(state["ema"])))
    elif m == "ema_nan":
        k = next(iter(state["ema"]))
        state["ema"][k] = torch.full_like(state["ema"][k], math.nan)
    elif m == "optimizer_garbage":
        state["optimizer"] = {"state": 1, "param_groups": "x"}
    elif m == "phase_bad":
        state["phase"] = "warmup"
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue(), bad


# ------------------------------------------------------------------------------------------------ loaders
def _trainer_state(t: MetaAuxTrainer) -> tuple[Any, ...]:
    return (snapshot(t.wrapper), t.step, list(t.history), {k: v.clone() for k, v in t.ema.items()}, t.phase,
            t.optimizer, asdict(t.config))


def _same_trainer_state(a: tuple[Any, ...], b: tuple[Any, ...]) -> str | None:
    (wa, *ra), (wb, *rb) = a, b
    changed = [k for k in wa if not torch.equal(wa[k], wb[k])]
    if changed:
        return f"failed load changed weights {changed[:3]} (half-loaded trainer)"
    names = ("step", "history", "ema", "phase", "optimizer", "config")
    for name, x, y in zip(names, ra, rb):
        same = (x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)) if name == "ema" else x == y
        if not same:
            return f"failed load changed the trainer's {name} (half-loaded trainer)"
    return None


def run_load(spec: dict[str, Any]) -> Outcome:
    data, bad = _mutate(spec)
    target = spec["target"]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.pth"
        path.write_bytes(data)
        mention = (path.name, "checkpoint", "state dict", "state_dict")
        if target == "trainer":
            trainer = _trainer()
            before = _trainer_state(trainer)
            saved_config = None
            if spec["mutation"] == "config_changed":
                saved_config = torch.load(io.BytesIO(data), weights_only=True)["config"]

            def check_trainer(_: Any) -> str | None:
                if bad:
                    return f"loaded a checkpoint with {bad}"
                if saved_config is not None and asdict(trainer.config) != saved_config:
                    return ("resumed with a config different from the saved one, neither applied nor refused "
                            f"(saved inner_steps={saved_config['inner_steps']}, trainer {trainer.config.inner_steps})")
                return finite_params_problem(trainer.wrapper)

            return classify(lambda: trainer.load_checkpoint(path), check_result=check_trainer, mention=mention,
                            after_error=lambda: _same_trainer_state(before, _trainer_state(trainer)),
                            must_succeed=spec["mutation"] == "none")

        def load() -> torch.nn.Module:
            if target == "pointdsc":
                from pcr_tta.adapters.pointdsc import PointDSCAdapter

                return PointDSCAdapter.from_checkpoint(path)
            if target == "dgr":
                from pcr_tta.adapters.dgr import DGRAdapter
                from pcr_tta.backbones.dgr import DGRConfig

                return DGRAdapter.from_checkpoint(path, config=DGRConfig(min_weight_sum=0))
            if target == "dhvr":
                from pcr_tta.adapters.dhvr import DHVRAdapter

                return DHVRAdapter.from_checkpoint(path, encoder=CoordEncoder())
            from pcr_tta.backbones.fcgf import FCGFEncoder

            return FCGFEncoder.from_official_checkpoint(path, voxel_size=0.05)

        def check_module(module: Any) -> str | None:
            if not isinstance(module, torch.nn.Module):
                return f"returned {type(module).__name__}"
            return first_problem(f"loaded a checkpoint with {bad}" if bad else None, finite_params_problem(module))

        return classify(load, check_result=check_module, mention=mention, must_succeed=spec["mutation"] == "none")


#: Loaders whose fuzz test currently finds a leak; the lead removes these marks after the fixes.
_LOADER_LEAKS: dict[str, str] = {}  # entry points with known leaks (none since 0.2): xfail(strict=False) marks


@pytest.mark.parametrize(
    "target",
    [pytest.param(t, marks=pytest.mark.xfail(strict=False, reason=f"known leaks ({_LOADER_LEAKS[t]})"))
     if t in _LOADER_LEAKS else t for t in ("trainer", "pointdsc", "dgr", "dhvr", "fcgf")],
)
@settings(FUZZ, max_examples=30)
@given(data=st.data())
def test_checkpoint_loaders(target, data):
    """Damaged checkpoints load exactly and sanely, or fail clearly and leave the target untouched."""
    check(run_load(data.draw(checkpoint_specs((target,)), label="spec")))


ENTRY_POINTS = {
    "MetaAuxTrainer.load_checkpoint": ((checkpoint_specs(("trainer",)),), run_load, 30),
    "PointDSCAdapter.from_checkpoint": ((checkpoint_specs(("pointdsc",)),), run_load, 30),
    "DGRAdapter.from_checkpoint": ((checkpoint_specs(("dgr",)),), run_load, 30),
    "DHVRAdapter.from_checkpoint": ((checkpoint_specs(("dhvr",)),), run_load, 30),
    "FCGFEncoder.from_official_checkpoint": ((checkpoint_specs(("fcgf",)),), run_load, 30),
}
