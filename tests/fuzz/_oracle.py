"""The fuzz oracle: run one call and classify what happened as ``ok``, ``clear`` (a clear error) or ``leak``.

The contract every public entry point must keep (issue 10, "Bad input"): for any input it either

* succeeds with a sane result (a finite 4x4 rigid transform, the documented shapes and dtypes, no NaN), or
* raises a *clear* error: an exception of an expected type (``ValueError``, ``TypeError``, ``FileNotFoundError``,
  or one of the library's own error classes) raised *by the library*: the innermost traceback frame is pcr-tta
  code and its statement is a ``raise`` (so the library detected the problem itself, rather than a torch/numpy
  C function called from library code failing with its own wording), with a non-empty message that names the
  problem (for a bare ``ValueError``/``TypeError``: the argument, the file, or the offending value);

anything else is a **leak**: an ``IndexError`` / ``RuntimeError`` / ``KeyError`` / ``AttributeError`` (or even a
``ValueError``) thrown from deep inside torch, numpy, open3d or the standard library, a hang, or a result that looks
fine but is not (NaN entries, a non-rigid transform, points that were never in the file, an invalid argument
accepted silently...). Where the input is known to be valid (an intact file), any error is a leak too.

The same strategies and runners drive ``tests/fuzz/test_fuzz_*.py`` (few examples, CI) and ``tools/fuzz_report.py``
(many examples, counts per entry point).
"""

from __future__ import annotations

import contextlib
import linecache
import math
import os
import re
import signal
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st

import pcr_tta
import pcr_tta.adapters

__all__ = [
    "FUZZ",
    "Outcome",
    "classify",
    "check",
    "clear_error_problem",
    "transform_problem",
    "cloud_specs",
    "make_cloud",
    "good_cloud",
    "transform_specs",
    "make_transform_value",
    "mutated",
    "stable_generation",
]

#: Shared settings: deterministic (``derandomize``), no example database, no per-example deadline, and no
#: shrinking (a known leak under ``xfail`` must not spend CI minutes shrinking; set ``PCR_TTA_FUZZ_SHRINK=1`` for
#: minimal examples, or use ``tools/fuzz_report.py --shrink``). Tests choose ``max_examples``; the report scales it.
FUZZ = settings(
    derandomize=True,
    phases=tuple(Phase) if os.environ.get("PCR_TTA_FUZZ_SHRINK") else (Phase.explicit, Phase.generate),
    database=None,
    deadline=None,
    print_blob=False,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)

@contextlib.contextmanager
def stable_generation():
    """Make derandomized examples independent of which modules happen to be imported.

    Hypothesis (>= 6.131) mixes constants harvested from every *local* module in ``sys.modules`` into generated
    values (and caches the pools process-wide), so a ``derandomize=True`` test draws different examples when run
    alone than after other test files: a leak found in isolation could pass in the full suite and vice versa.
    This turns that source off for the duration of the block (the fuzz conftest wraps every fuzz test in it; the
    report tool uses it for its whole run). The strategies already sample the interesting edge values explicitly.
    If a future Hypothesis renames the hook, this does nothing: examples are still deterministic per process.
    """
    try:
        from hypothesis.internal.conjecture.providers import HypothesisProvider
    except ImportError:  # pragma: no cover - older/newer Hypothesis
        yield
        return
    original = HypothesisProvider.__dict__.get("_maybe_draw_constant")
    if original is None:  # pragma: no cover
        yield
        return
    HypothesisProvider._maybe_draw_constant = lambda self, *args, **kwargs: None  # type: ignore[method-assign]
    try:
        yield
    finally:
        HypothesisProvider._maybe_draw_constant = original  # type: ignore[method-assign]


#: Directories whose code counts as "the library" when deciding who raised an exception.
LIBRARY_DIRS = tuple(str(Path(m.__file__).resolve().parent) for m in (pcr_tta, pcr_tta.adapters))
#: Frames in the fuzz suite itself: an argument-binding ``TypeError`` surfaces at the caller, i.e. here.
SUITE_DIR = str(Path(__file__).resolve().parent)

#: Exception types a clear error may have (plus any class defined by pcr-tta itself).
EXPECTED_TYPES: tuple[type[BaseException], ...] = (ValueError, TypeError, FileNotFoundError)

#: Wall-clock limit of one call before it counts as a hang (seconds).
HANG_SECONDS = 20.0


class Hang(BaseException):
    """Raised by the alarm when one call exceeds :data:`HANG_SECONDS` (BaseException: no library catches it)."""


@dataclass
class Outcome:
    """What one fuzzed call did: ``kind`` is ``"ok"``, ``"clear"`` or ``"leak"``; ``detail`` says why."""

    kind: str
    detail: str = ""
    exc: BaseException | None = None

    def __str__(self) -> str:
        return f"{self.kind}: {self.detail}"


# ----------------------------------------------------------------------------------------------- classification
def _innermost_frame(exc: BaseException) -> traceback.FrameSummary | None:
    frames = traceback.extract_tb(exc.__traceback__)
    return frames[-1] if frames else None


#: Python's own argument-binding errors name the argument: ``f() got an unexpected keyword argument 'x'``.
_BINDING_ERROR = re.compile(r"unexpected keyword argument|missing \d+ required|takes \d+ positional|"
                            r"got multiple values for argument|positional argument")


def _raised_deliberately(exc: BaseException, frame: traceback.FrameSummary | None) -> bool:
    """Whether the innermost frame's statement is a ``raise`` (or the error is an argument-binding one)."""
    if frame is None:
        return False
    if isinstance(exc, TypeError) and _BINDING_ERROR.search(str(exc)):
        return True
    last = getattr(frame, "end_lineno", None) or frame.lineno
    text = " ".join(linecache.getline(frame.filename, n) for n in range(frame.lineno, last + 1))
    return re.search(r"\braise\b", text) is not None


def _is_library_type(exc: BaseException) -> bool:
    return any(getattr(t, "__module__", "").startswith("pcr_tta") for t in type(exc).__mro__)


def clear_error_problem(exc: BaseException, mention: Sequence[str] = ()) -> str | None:
    """``None`` when ``exc`` is a clear error, else why it is a leak.

    Args:
        exc: the exception the call raised.
        mention: strings of which the message must contain at least one (case-insensitive), e.g. the argument
            name or the file name; empty: no requirement beyond a non-empty message.
    """
    name = f"{type(exc).__module__}.{type(exc).__qualname__}".replace("builtins.", "")
    if isinstance(exc, Hang):
        return f"hang (> {HANG_SECONDS:g} s)"
    if not (isinstance(exc, EXPECTED_TYPES) or _is_library_type(exc)):
        return f"{name} is not a clear error type: {_short(exc)}"
    frame = _innermost_frame(exc)
    where = "" if frame is None else str(Path(frame.filename).resolve()) if not frame.filename.startswith("<") else ""
    if not (where.startswith(LIBRARY_DIRS) or where.startswith(SUITE_DIR)):
        origin = f"{_shorten_path(frame.filename)}:{frame.lineno}" if frame is not None else "?"
        return f"{name} raised inside {origin}, not by pcr-tta: {_short(exc)}"
    if where.startswith(SUITE_DIR) and not (isinstance(exc, TypeError) and _BINDING_ERROR.search(str(exc))):
        return f"{name} raised by the fuzz suite itself (a bug in the test, not a verdict): {_short(exc)}"
    if where.startswith(LIBRARY_DIRS) and not _raised_deliberately(exc, frame):
        # The innermost Python frame is library code, but the statement there is no ``raise``: a C function
        # (torch.randn, int(), len()...) failed on the bad value, with its own wording.
        return f"{name} from a torch/Python builtin called at {Path(frame.filename).name}:{frame.lineno}: {_short(exc)}"
    message = str(exc).strip()
    if not message:
        return f"{name} with an empty message"
    # The library's own error classes carry messages written for the user; a bare ValueError/TypeError must also
    # name the argument or file (or echo the bad value), or it is probably a Python error surfacing by accident.
    if mention and not _is_library_type(exc) and not any(str(m).lower() in message.lower() for m in mention):
        return f"{name} message does not name any of {list(mention)}: {_short(exc)}"
    return None


def _shorten_path(path: str) -> str:
    for marker in ("site-packages/", "/lib/python"):
        if marker in path:
            return path.split(marker, 1)[1]
    return path


def _short(exc: BaseException, limit: int = 300) -> str:
    text = " ".join(str(exc).split())
    return (text[:limit] + "...") if len(text) > limit else text


@contextlib.contextmanager
def _alarm(seconds: float):
    def handler(signum, frame):  # noqa: ARG001
        raise Hang()

    try:
        previous = signal.signal(signal.SIGALRM, handler)
    except ValueError:  # not the main thread: run without the hang guard
        yield
        return
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def classify(
    fn: Callable[[], Any],
    *,
    check_result: Callable[[Any], str | None] | None = None,
    mention: Sequence[str] = (),
    after_error: Callable[[], str | None] | None = None,
    must_succeed: bool = False,
    timeout: float = HANG_SECONDS,
) -> Outcome:
    """Run ``fn()`` and classify the outcome.

    Args:
        fn: the call under test (no arguments).
        check_result: ``result -> None | problem``; a problem makes a successful call a leak ("silently wrong").
        mention: see :func:`clear_error_problem`.
        after_error: run after a clear error; a returned problem (e.g. "state half-loaded") makes it a leak.
        must_succeed: the input is valid (e.g. an intact file): any error, however clear, is a leak.
        timeout: seconds before the call counts as a hang.
    """
    try:
        with _alarm(timeout):
            result = fn()
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001 - classifying every exception is the point
        problem = clear_error_problem(exc, mention)
        if problem is None and must_succeed:
            problem = f"refused a valid input: {type(exc).__name__}: {_short(exc)}"
        if problem is None and after_error is not None:
            problem = after_error()
        if problem is not None:
            return Outcome("leak", problem, exc)
        return Outcome("clear", f"{type(exc).__name__}: {_short(exc, 160)}", exc)
    problem = check_result(result) if check_result is not None else None
    if problem is not None:
        return Outcome("leak", f"silently wrong result: {problem}")
    return Outcome("ok")


def check(outcome: Outcome) -> None:
    """Assertion used by the tests: anything but a leak passes."""
    if outcome.kind == "leak":
        tb = ""
        if outcome.exc is not None:
            tb = "".join(traceback.format_exception(type(outcome.exc), outcome.exc, outcome.exc.__traceback__)[-6:])
        raise AssertionError(f"LEAK: {outcome.detail}\n{tb}")


# ----------------------------------------------------------------------------------------------- result checks
def transform_problem(T: Any, name: str = "transform", tol: float = 1e-3) -> str | None:
    """``None`` when ``T`` is a finite 4x4 rigid transform (``RᵀR = I``, ``det R = +1``, last row ``0 0 0 1``)."""
    if not isinstance(T, torch.Tensor):
        T = torch.as_tensor(np.asarray(T))
    if tuple(T.shape) != (4, 4):
        return f"{name} has shape {tuple(T.shape)}, expected (4, 4)"
    if not T.is_floating_point():
        return f"{name} has dtype {T.dtype}"
    T64 = T.detach().to(torch.float64).cpu()
    if not bool(torch.isfinite(T64).all()):
        return f"{name} has non-finite entries: {T64.tolist()}"
    if not torch.allclose(T64[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-6):
        return f"{name} last row is {T64[3].tolist()}"
    R = T64[:3, :3]
    err = float((R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max())
    if err > tol:
        return f"{name} rotation is not orthonormal (max |RᵀR - I| = {err:.3g})"
    if float(torch.linalg.det(R)) < 0:
        return f"{name} rotation is a reflection"
    return None


def finite_params_problem(module: torch.nn.Module, what: str = "parameters") -> str | None:
    bad = [n for n, p in module.state_dict().items() if p.is_floating_point() and not bool(torch.isfinite(p).all())]
    return f"non-finite {what}: {bad[:4]}" if bad else None


def first_problem(*problems: str | None) -> str | None:
    return next((p for p in problems if p), None)


# ----------------------------------------------------------------------------------------------- cloud strategies
#: Layouts a fuzzed cloud can take. "good" is (N, 3); the others are the shape mistakes users make.
_LAYOUTS = ("good", "good", "good", "good", "transposed", "two_cols", "four_cols", "flat", "batched", "noncontig")
_DTYPES = ("float32", "float32", "float32", "float64", "float16", "bfloat16", "int64", "int32", "bool", "complex64",
           "uint8")
_CONTAINERS = ("tensor", "tensor", "tensor", "numpy", "list", "none", "string", "meta", "sparse", "requires_grad")
_SCALES = (1.0, 1.0, 1.0, 1e3, 1e-3, 1e6, 1e-9, 1e12, 1e20, 1e-30, 1e30, 1e38)  # milder first: shrinks there


_GOOD_CLOUD = {"n": 60, "seed": 0, "scale": 1.0, "offset": 0.0, "nan": 0, "inf": 0, "dup": False, "layout": "good",
               "dtype": "float32", "container": "tensor"}
_CLOUD_MUTATIONS: dict[str, st.SearchStrategy[Any]] = {
    "n": st.one_of(st.sampled_from([0, 1, 2, 3, 4, 5]), st.integers(6, 150)),
    "scale": st.sampled_from(_SCALES[3:]),
    "offset": st.sampled_from((1e4, 1e9, 1e18, -1e30)),
    "nan": st.sampled_from((1, 2)),
    "inf": st.just(1),
    "dup": st.just(True),
    "layout": st.sampled_from(_LAYOUTS[4:]),
    "dtype": st.sampled_from(_DTYPES[3:]),
    "container": st.sampled_from(_CONTAINERS[3:]),
}
_PLAIN_FIELDS = ("n", "scale", "offset", "nan", "inf", "dup")


@st.composite
def cloud_specs(draw, *, plain: bool = False, max_mutations: int = 2) -> dict[str, Any]:
    """Descriptions of a point cloud to build with :func:`make_cloud` (small dicts: readable minimal examples).

    A good 60-point float32 ``(N, 3)`` tensor with up to ``max_mutations`` fields changed: ``n`` rows, ``seed``,
    ``scale`` / ``offset`` (metres), ``nan`` / ``inf`` rows poisoned, ``dup`` (all rows equal), ``layout``,
    ``dtype``, ``container``. ``plain=True`` mutates only sizes and values, never layout/dtype/container.
    """
    spec = dict(_GOOD_CLOUD, seed=draw(st.integers(0, 3)))
    fields = _PLAIN_FIELDS if plain else tuple(_CLOUD_MUTATIONS)
    for name in draw(st.lists(st.sampled_from(fields), max_size=max_mutations, unique=True)):
        spec[name] = draw(_CLOUD_MUTATIONS[name])
    return spec


@st.composite
def mutated(draw, defaults: dict[str, Any], choices: dict[str, st.SearchStrategy[Any]], max_mutations: int = 2):
    """``defaults`` (a valid input) with up to ``max_mutations`` of its fields redrawn from ``choices``.

    Keeping most fields valid lets each example reach deep code instead of failing the first check, and keeps
    minimal examples readable (only the fields that matter differ from the defaults).
    """
    spec = dict(defaults)
    for name in draw(st.lists(st.sampled_from(sorted(choices)), max_size=max_mutations, unique=True)):
        spec[name] = draw(choices[name])
    return spec


def good_cloud(n: int = 80, seed: int = 0) -> torch.Tensor:
    """A bumpy 0.4 m float32 surface patch, ``(n, 3)`` metres."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * 0.4
    z = 0.04 * torch.sin(xy[:, 0] * 13) * torch.cos(xy[:, 1] * 9)
    return torch.cat([xy, z[:, None]], dim=1)


def make_cloud(spec: dict[str, Any]) -> Any:
    """Build the object :func:`cloud_specs` describes (a tensor, array, list, ``None``, string...)."""
    pts = good_cloud(max(spec["n"], 1), spec["seed"])[: spec["n"]].to(torch.float64)
    if spec["dup"] and spec["n"]:
        pts = pts[:1].expand(spec["n"], 3).clone()
    pts = pts * spec["scale"] + spec["offset"]
    if spec["n"]:
        pts[: spec["nan"], 0] = math.nan
        if spec["inf"]:
            pts[-spec["inf"] :, 1] = math.inf
    layout = spec["layout"]
    if layout == "transposed":
        pts = pts.T.contiguous()
    elif layout == "two_cols":
        pts = pts[:, :2].contiguous()
    elif layout == "four_cols":
        pts = torch.cat([pts, torch.ones(pts.shape[0], 1, dtype=pts.dtype)], 1)
    elif layout == "flat":
        pts = pts.reshape(-1)
    elif layout == "batched":
        pts = pts[None]
    elif layout == "noncontig":
        pts = pts.T.contiguous().T  # (N, 3) view with strides (1, N)
    dtype = getattr(torch, spec["dtype"])
    pts = pts.to(dtype)
    container = spec["container"]
    if container == "numpy":
        return pts.float().numpy() if dtype == torch.bfloat16 else pts.numpy()
    if container == "list":
        return pts.tolist()
    if container == "none":
        return None
    if container == "string":
        return "points.ply"
    if container == "meta":
        return pts.to("meta")
    if container == "sparse":
        return pts.to_sparse()
    if container == "requires_grad":
        return pts.clone().requires_grad_(pts.is_floating_point() or pts.is_complex())
    return pts


# ----------------------------------------------------------------------------------------------- transforms
_TRANSFORM_KINDS = ("rigid", "rigid", "rigid", "identity", "none", "scaled", "reflected", "nan", "inf", "shape34",
                    "shape3x3", "int", "float32", "last_row", "numpy", "list", "sheared")


def transform_specs() -> st.SearchStrategy[dict[str, Any]]:
    """Ground-truth transforms, mostly rigid, sometimes one of the mistakes (scaled, reflected, NaN, wrong shape)."""
    return st.fixed_dictionaries({"kind": st.sampled_from(_TRANSFORM_KINDS), "seed": st.integers(0, 3)})


def make_transform_value(spec: dict[str, Any]) -> Any:
    from pcr_tta.geometry import random_transform

    g = torch.Generator().manual_seed(spec["seed"])
    T = random_transform(g, max_angle_deg=30.0, max_translation=0.2, dtype=torch.float64)
    kind = spec["kind"]
    if kind == "identity":
        return torch.eye(4, dtype=torch.float64)
    if kind == "none":
        return None
    if kind == "scaled":
        T[:3, :3] *= 2.0
    elif kind == "reflected":
        T[:3, 0] *= -1.0
    elif kind == "sheared":
        T[0, 1] += 0.3
    elif kind == "nan":
        T[1, 2] = math.nan
    elif kind == "inf":
        T[0, 3] = math.inf
    elif kind == "shape34":
        return T[:3].contiguous()
    elif kind == "shape3x3":
        return T[:3, :3].contiguous()
    elif kind == "int":
        return T.round().to(torch.int64)
    elif kind == "float32":
        return T.float()
    elif kind == "last_row":
        T[3, 0] = 0.5
    elif kind == "numpy":
        return T.numpy()
    elif kind == "list":
        return T.tolist()
    return T
