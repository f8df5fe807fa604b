"""Specification of input validation messages."""

import numpy as np
import pytest
import torch

from pcr_tta._checks import (
    as_points_tensor,
    check_points,
    check_preprocessed_points,
    check_rigid_transform,
    check_transform,
)


class TestCheckPoints:
    def test_hint_for_transposed(self):
        with pytest.raises(ValueError, match="3xN"):
            check_points(torch.zeros(3, 50))

    def test_messages(self):
        with pytest.raises(TypeError, match="torch.Tensor"):
            check_points([[0, 0, 0]])
        with pytest.raises(ValueError, match="empty"):
            check_points(torch.zeros(0, 3))
        with pytest.raises(ValueError, match="1 of 4 rows"):
            check_points(torch.tensor([[0.0, 0, 0]] * 3 + [[float("nan"), 0, 0]]))


class TestCheckTransform:
    def test_messages(self):
        with pytest.raises(ValueError, match=r"\(4, 4\)"):
            check_transform(torch.eye(3))
        bad = torch.eye(4)
        bad[3, 0] = 1.0
        with pytest.raises(ValueError, match="last row"):
            check_transform(bad)


class TestAsPointsTensor:
    def test_numpy_edge(self):
        out = as_points_tensor(np.zeros((5, 3), dtype=np.float64))
        assert out.dtype == torch.float32 and out.shape == (5, 3)
        with pytest.raises(TypeError, match="numeric"):
            as_points_tensor(np.array([["a", "b", "c"]] * 3))


class TestTensorKinds:
    @pytest.mark.parametrize(
        "make, match",
        [
            (lambda: torch.zeros(5, 3, device="meta"), "meta"),
            (lambda: torch.eye(3)[:, :3].repeat(2, 1).to_sparse(), "dense"),
            (lambda: torch.zeros(5, 3).to_sparse_csr(), "dense"),
            (lambda: torch.zeros(5, 3, dtype=torch.complex64), "floating-point"),
            (lambda: torch.zeros(5, 3, dtype=torch.bool), "floating-point"),
            (lambda: torch.zeros(5, 3, dtype=torch.int64), "floating-point"),
        ],
    )
    def test_refused_with_a_clear_type_error(self, make, match):
        with pytest.raises(TypeError, match=match):
            check_points(make(), "source")
        with pytest.raises(TypeError, match=match):
            as_points_tensor(make(), "source")

    def test_non_contiguous_and_expanded_are_accepted_and_made_contiguous(self):
        t = torch.arange(15, dtype=torch.float32).reshape(3, 5).T  # (5, 3), non-contiguous
        out = as_points_tensor(t)
        assert out.is_contiguous() and torch.equal(out, t)
        e = torch.tensor([[0.0, 1.0, 2.0]]).expand(4, 3)
        assert as_points_tensor(e).is_contiguous()

    def test_numpy_bool_and_complex_named(self):
        with pytest.raises(TypeError, match="bool"):
            as_points_tensor(np.zeros((4, 3), dtype=bool))
        with pytest.raises(TypeError, match="complex"):
            as_points_tensor(np.zeros((4, 3), dtype=np.complex64))
        with pytest.raises(TypeError, match="numpy array"):
            as_points_tensor([[0.0, 0.0, 0.0]] * 3)

    def test_coordinates_whose_distances_overflow(self):
        with pytest.raises(ValueError, match="overflow"):
            check_points(torch.full((4, 3), 1e30))
        check_points(torch.full((4, 3), 1e30, dtype=torch.float64))  # fine in float64


class TestRigidTransform:
    def _T(self):
        from pcr_tta.geometry import random_transform

        return random_transform(torch.Generator().manual_seed(0), dtype=torch.float64)

    def test_rotation_accepted_also_in_float32(self):
        check_rigid_transform(self._T())
        check_rigid_transform(self._T().float())

    @pytest.mark.parametrize(
        "edit, match",
        [
            (lambda T: T[:3, :3].mul_(1.01), "not a rigid transform"),
            (lambda T: T[:3, 0].mul_(-1.0), "reflection"),
            (lambda T: T[0, 1].add_(0.05), "not a rigid transform"),
            (lambda T: T[3].copy_(torch.tensor([0.0, 0.0, 0.0, 2.0])), "last row"),
            (lambda T: T[0, 3].fill_(float("nan")), "NaN"),
        ],
    )
    def test_non_rigid_refused(self, edit, match):
        T = self._T()
        edit(T)
        with pytest.raises(ValueError, match=match):
            check_rigid_transform(T, "T_target_source")

    def test_registration_pair_refuses_non_rigid_ground_truth(self):
        from pcr_tta.types import RegistrationPair

        pts = torch.rand(10, 3, generator=torch.Generator().manual_seed(0))
        scaled = torch.eye(4, dtype=torch.float64) * 2
        scaled[3, 3] = 1
        with pytest.raises(ValueError, match="RegistrationPair.T_target_source is not a rigid"):
            RegistrationPair(pts, pts, scaled)
        with pytest.raises(ValueError, match="RegistrationPair.source"):
            RegistrationPair(torch.full((4, 3), float("nan")), pts)
        with pytest.raises(TypeError, match="RegistrationPair.target"):
            RegistrationPair(pts, pts.numpy())
        guarded = RegistrationPair(pts, pts, self._T()).without_ground_truth()  # guarded copies still build
        assert guarded.source is pts


class TestPreprocessedPoints:
    def test_too_few_after_preprocessing(self):
        from pcr_tta.geometry import InsufficientPointsError

        with pytest.raises(InsufficientPointsError, match="after the model's preprocessing"):
            check_preprocessed_points(torch.zeros(2, 3), "source")
        check_preprocessed_points(torch.zeros(3, 3), "source")


def test_numpy_beyond_float32_range_is_named():
    with pytest.raises(ValueError, match="float32 range"):
        as_points_tensor(np.full((4, 3), 1e39))


def test_model_primary_loss_refuses_scaled_ground_truth(pair, model):
    result = model(pair.source, pair.target)
    scaled = pair.T_target_source.clone()
    scaled[:3, :3] *= 0.5
    with pytest.raises(ValueError, match="T_target_source is not a rigid transform"):
        model.primary_loss(pair.source, pair.target, result, scaled)
    model.primary_loss(pair.source, pair.target, result, pair.T_target_source)


def test_affine_allowed_on_request():
    A = torch.eye(4, dtype=torch.float64) * 2
    A[3, 3] = 1
    check_transform(A, "A", rigid=False)
    with pytest.raises(ValueError, match="not a rigid"):
        check_transform(A, "A")
