"""Property-based fuzzing of the validation edge of the trainer, inner loop, checks, pairs and voxel functions.

Every generated input must either be accepted or raise a *clear* error: ``TypeError`` / ``ValueError`` (including
their subclasses such as ``InsufficientPointsError``) whose message names the argument. Anything else — another
exception type, a crash inside torch, or a message that does not name the argument — fails the test.

Run with ``-s`` to see the counts (inputs tried, accepted, clear errors, anything else).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helpers import tiny_wrapper
from pcr_tta import MetaAuxTrainer, TrainerConfig
from pcr_tta._checks import as_points_tensor, check_points, check_rigid_transform
from pcr_tta.backbones.sparse import voxelize
from pcr_tta.data.preprocessing import voxel_downsample
from pcr_tta.functional import InnerLoopConfig
from pcr_tta.types import RegistrationPair

COUNTS: Counter = Counter()

weird_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=4),
    st.just([1, 2]),
    st.just((0.9,)),
    st.builds(np.float32, st.floats(width=32, allow_nan=True, allow_infinity=True)),
    st.builds(np.int64, st.integers(min_value=-(2**40), max_value=2**40)),
)


def _outcome(fn, names: tuple[str, ...], kind: str) -> None:
    COUNTS[f"{kind}:tried"] += 1
    try:
        fn()
    except (TypeError, ValueError) as exc:
        msg = str(exc)
        assert any(n in msg for n in names), f"{kind}: message names none of {names}: {msg!r}"
        COUNTS[f"{kind}:clear_error"] += 1
        return
    except Exception as exc:  # noqa: BLE001 - the property under test
        COUNTS[f"{kind}:other"] += 1
        raise AssertionError(f"{kind}: unclear {type(exc).__name__}: {exc}") from exc
    COUNTS[f"{kind}:accepted"] += 1


TRAINER_FIELDS = ["inner_steps", "inner_lr", "outer_lr", "joint_lr", "first_order", "outer_optimizer", "aux_weight",
                  "grad_clip", "seed"]
INNER_FIELDS = ["steps", "lr", "optimizer", "betas", "adam_eps", "create_graph", "grad_clip"]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(TRAINER_FIELDS), weird_scalars)
def test_trainer_config(field, value):
    _outcome(lambda: TrainerConfig(**{field: value}), (field,), "TrainerConfig")


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(INNER_FIELDS), weird_scalars)
def test_inner_loop_config(field, value):
    _outcome(lambda: InnerLoopConfig(**{field: value}), (field,), "InnerLoopConfig")


@st.composite
def clouds(draw):
    kind = draw(st.sampled_from(["tensor", "numpy", "meta", "sparse", "transposed", "list"]))
    n = draw(st.integers(0, 6))
    cols = draw(st.sampled_from([3, 3, 3, 2, 4]))
    dtype = draw(st.sampled_from([torch.float32, torch.float64, torch.float16, torch.int64, torch.bool,
                                  torch.complex64]))
    scale = draw(st.sampled_from([1.0, 1e6, 1e19, 1e30, 1e300]))
    special = draw(st.sampled_from([None, float("nan"), float("inf")]))
    x = torch.rand(n, cols, dtype=torch.float64, generator=torch.Generator().manual_seed(n)) * scale
    if special is not None and n:
        x[0, 0] = special
    x = x.to(dtype) if not dtype.is_complex else x.to(torch.complex64)
    if kind == "numpy":
        return x.numpy()
    if kind == "meta":
        return x.to("meta")
    if kind == "sparse":
        return x.to_sparse()
    if kind == "transposed":
        return x.T
    if kind == "list":
        return x.tolist()
    return x


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(clouds(), st.sampled_from([0.05, 1.0, 0.0, -1.0, float("nan")]))
def test_points_and_voxels(points, voxel_size):
    _outcome(lambda: check_points(points, "source"), ("source",), "check_points")
    _outcome(lambda: as_points_tensor(points, "source"), ("source",), "as_points_tensor")
    if isinstance(points, torch.Tensor):
        _outcome(lambda: voxel_downsample(points, voxel_size), ("points", "voxel_size"), "voxel_downsample")
        _outcome(lambda: voxelize(points, voxel_size), ("points", "voxel_size", "coords"), "voxelize")


@st.composite
def transforms(draw):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor(draw(st.lists(st.floats(-10, 10), min_size=3, max_size=3)), dtype=torch.float64)
    edit = draw(st.sampled_from(["none", "scale", "reflect", "shear", "nan", "last_row", "int", "shape"]))
    amount = draw(st.floats(1e-4, 2.0))
    if edit == "scale":
        T[:3, :3] *= 1 + amount
    elif edit == "reflect":
        T[2, 2] = -1
    elif edit == "shear":
        T[0, 1] = amount
    elif edit == "nan":
        T[1, 1] = float("nan")
    elif edit == "last_row":
        T[3, 0] = amount
    elif edit == "int":
        T = T.long()
    elif edit == "shape":
        T = T[:3]
    return T


@settings(max_examples=200, deadline=None)
@given(transforms())
def test_rigid_transforms_and_pairs(T):
    _outcome(lambda: check_rigid_transform(T, "T_target_source"), ("T_target_source",), "check_rigid_transform")
    pts = torch.rand(8, 3, generator=torch.Generator().manual_seed(0))
    _outcome(lambda: RegistrationPair(pts, pts, T), ("T_target_source",), "RegistrationPair")


@pytest.fixture(scope="module")
def trainer():
    return MetaAuxTrainer(tiny_wrapper(60), inner_steps=1)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(weird_scalars, st.just([]), st.just([[]]), st.just(iter([])), st.just([None])),
       st.one_of(weird_scalars, st.integers(-3, 3)))
def test_fit_arguments(trainer, loader, epochs):
    # No loader here holds a valid batch: only epochs=0 (nothing to do) may be accepted, and no step is taken.
    before = trainer.step
    _outcome(lambda: trainer.fit_joint(loader, epochs=epochs, progress=False),
             ("loader", "epochs", "batch"), "fit_joint")
    assert trainer.step == before


def test_zz_report_counts():
    # Last in the file: pytest runs a module's tests in file order.
    tried = sum(v for k, v in COUNTS.items() if k.endswith(":tried"))
    other = sum(v for k, v in COUNTS.items() if k.endswith(":other"))
    print("\nfuzz counts:", dict(sorted(COUNTS.items())), f"total tried={tried} other={other}")
    assert other == 0
