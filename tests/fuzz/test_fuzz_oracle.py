"""The oracle itself: it must tell a clear error from a leak, or the fuzz suite could not fail."""

from __future__ import annotations

import math
import time

import torch

from fuzz._oracle import classify, transform_problem
from pcr_tta.io import read_points


def test_sane_result_is_ok():
    assert classify(lambda: torch.eye(4), check_result=transform_problem).kind == "ok"


def test_library_error_naming_the_file_is_clear(tmp_path):
    outcome = classify(lambda: read_points(tmp_path / "missing.ply"), mention=("missing.ply",))
    assert outcome.kind == "clear", outcome


def test_error_not_naming_the_problem_is_a_leak(tmp_path):
    outcome = classify(lambda: read_points(tmp_path / "missing.ply"), mention=("some_argument",))
    assert outcome.kind == "leak" and "does not name" in outcome.detail


def test_runtime_error_from_torch_is_a_leak():
    outcome = classify(lambda: torch.zeros(2) @ torch.zeros(3))
    assert outcome.kind == "leak" and "RuntimeError" in outcome.detail


def test_builtin_type_error_surfacing_in_library_code_is_a_leak():
    # A library function that hands a non-Generator straight to torch.randn (as random_transform once did): a
    # TypeError in torch's wording. Compiled under a library file name so the frame counts as library code.
    import pcr_tta.geometry

    namespace = {"torch": torch}
    exec(compile("def draw(g):\n    return torch.randn(3, generator=g)\n", pcr_tta.geometry.__file__, "exec"),
         namespace)
    outcome = classify(lambda: namespace["draw"](5), mention=("generator",))
    assert outcome.kind == "leak" and "builtin" in outcome.detail


def test_nan_or_non_rigid_result_is_a_leak():
    T = torch.eye(4)
    T[0, 0] = math.nan
    assert classify(lambda: T, check_result=transform_problem).kind == "leak"
    assert classify(lambda: 2 * torch.eye(4), check_result=transform_problem).kind == "leak"
    reflection = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    assert "reflection" in classify(lambda: reflection, check_result=transform_problem).detail


def test_hang_is_a_leak():
    outcome = classify(lambda: time.sleep(2), timeout=0.1)
    assert outcome.kind == "leak" and "hang" in outcome.detail


def test_error_on_a_valid_input_is_a_leak(tmp_path):
    outcome = classify(lambda: read_points(tmp_path / "missing.ply"), must_succeed=True)
    assert outcome.kind == "leak" and "refused a valid input" in outcome.detail


def test_state_left_behind_by_a_clear_error_is_a_leak(tmp_path):
    outcome = classify(lambda: read_points(tmp_path / "missing.ply"), after_error=lambda: "half-loaded")
    assert outcome.kind == "leak" and outcome.detail == "half-loaded"
