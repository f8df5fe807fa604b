"""Specification of pcr_tta.metrics (DGR / PointDSC evaluation formulas)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcr_tta.geometry import axis_angle_to_matrix, make_transform
from pcr_tta.metrics import INDOOR, OUTDOOR, registration_recall, registration_success, rotation_error, translation_error


def _rot(deg: float, t=(0.0, 0.0, 0.0)) -> torch.Tensor:
    R = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.radians(deg)], dtype=torch.float64))
    return make_transform(R, torch.tensor(t, dtype=torch.float64))


class TestRotationError:
    @settings(max_examples=40, deadline=None)
    @given(st.floats(min_value=0.0, max_value=179.0))
    def test_equals_angle(self, deg):
        assert math.isclose(float(rotation_error(_rot(deg), torch.eye(4, dtype=torch.float64))), deg, abs_tol=1e-5)

    def test_symmetric_and_clamped(self):
        I = torch.eye(4, dtype=torch.float32)
        assert float(rotation_error(I * 1.0000001 + 0 * I, I)) == 0.0  # rounding past 1 is clamped, not NaN
        a, b = _rot(10), _rot(50)
        assert math.isclose(float(rotation_error(a, b)), float(rotation_error(b, a)), abs_tol=1e-9)
        assert math.isclose(float(rotation_error(a, b)), 40.0, abs_tol=1e-6)

    def test_returns_float64(self):
        assert rotation_error(torch.eye(4), torch.eye(4)).dtype == torch.float64


class TestTranslationError:
    def test_euclidean(self):
        assert math.isclose(float(translation_error(_rot(0, (3.0, 4.0, 0.0)), _rot(0))), 5.0)


class TestRegistrationRecall:
    def test_presets(self):
        assert (INDOOR.rotation_deg, INDOOR.translation_m) == (15.0, 0.30)
        assert (OUTDOOR.rotation_deg, OUTDOOR.translation_m) == (5.0, 0.60)

    def test_fraction_and_strict_thresholds(self):
        re = [1.0, 14.9, 15.0, 3.0]
        te = [0.1, 0.29, 0.1, 0.30]
        assert registration_recall(re, te, INDOOR) == 0.5  # 15.0 and 0.30 exactly are failures (strict <)

    def test_nan_counts_as_failure(self):
        assert registration_recall([float("nan"), 1.0], [0.0, 0.0]) == 0.5

    def test_empty_and_mismatch(self):
        assert math.isnan(registration_recall([], []))
        with pytest.raises(ValueError, match="rotation errors"):
            registration_recall([1.0], [1.0, 2.0])

    def test_success_matches_recall(self):
        T_est = torch.stack([_rot(3, (0.1, 0, 0)), _rot(6, (0.1, 0, 0))])
        T_gt = torch.stack([_rot(0), _rot(0)])
        assert registration_success(T_est, T_gt, OUTDOOR).tolist() == [True, False]
