"""Specification of pcr_tta.geometry: y = R x + t, T_target_source maps source into target."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pcr_tta.geometry import (
    InsufficientPointsError,
    apply_transform,
    axis_angle_to_matrix,
    compose_transforms,
    inverse_transform,
    make_transform,
    random_rotation,
    random_transform,
    random_translation,
    weighted_procrustes,
)
from pcr_tta.metrics import rotation_error

seeds = st.integers(min_value=0, max_value=2**31 - 1)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


class TestApplyTransform:
    def test_column_convention(self):
        R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # +90° about z
        T = make_transform(R, torch.tensor([1.0, 2.0, 3.0]))
        out = apply_transform(T, torch.tensor([[1.0, 0.0, 0.0]]))
        assert torch.allclose(out, torch.tensor([[1.0, 3.0, 3.0]]))  # R x = (0, 1, 0), then + t

    def test_batched(self):
        T = torch.stack([random_transform(_gen(i)) for i in range(4)])
        pts = torch.randn(4, 10, 3, generator=_gen(9))
        out = apply_transform(T, pts)
        for b in range(4):
            assert torch.allclose(out[b], apply_transform(T[b], pts[b]), atol=1e-6)

    def test_gradcheck(self):
        T = random_transform(_gen(0), dtype=torch.float64).requires_grad_()
        pts = torch.randn(5, 3, dtype=torch.float64, generator=_gen(1)).requires_grad_()
        assert torch.autograd.gradcheck(apply_transform, (T, pts))


class TestInverseTransform:
    @settings(max_examples=25, deadline=None)
    @given(seeds)
    def test_round_trip(self, seed):
        T = random_transform(_gen(seed), dtype=torch.float64)
        assert torch.allclose(compose_transforms(inverse_transform(T), T), torch.eye(4, dtype=torch.float64), atol=1e-12)
        assert torch.allclose(inverse_transform(T), torch.linalg.inv(T), atol=1e-12)

    def test_gradcheck(self):
        T = random_transform(_gen(3), dtype=torch.float64).requires_grad_()
        assert torch.autograd.gradcheck(inverse_transform, (T,))


class TestComposeTransforms:
    def test_order_applies_right_first(self):
        T_b_a, T_c_b = random_transform(_gen(0)), random_transform(_gen(1))
        x = torch.randn(7, 3, generator=_gen(2))
        direct = apply_transform(T_c_b, apply_transform(T_b_a, x))
        assert torch.allclose(apply_transform(compose_transforms(T_c_b, T_b_a), x), direct, atol=1e-5)


class TestRandomRotation:
    @settings(max_examples=30, deadline=None)
    @given(seeds, st.floats(min_value=0.0, max_value=180.0))
    def test_is_rotation_within_bound(self, seed, max_deg):
        R = random_rotation(_gen(seed), max_angle_deg=max_deg, dtype=torch.float64)
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-10)
        assert math.isclose(float(torch.linalg.det(R)), 1.0, abs_tol=1e-10)
        T = make_transform(R, torch.zeros(3, dtype=torch.float64))
        assert float(rotation_error(T, torch.eye(4, dtype=torch.float64))) <= max_deg + 1e-6

    def test_full_sphere_is_uniform(self):
        # Haar measure on SO(3): E[R] = 0 and the angle density is (1 - cos θ)/π, so E[θ] = π/2 + 2/π.
        Rs = torch.stack([random_rotation(_gen(i), dtype=torch.float64) for i in range(3000)])
        assert Rs.mean(0).abs().max() < 0.05
        angles = torch.arccos(((Rs.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
        assert abs(float(angles.mean()) - (math.pi / 2 + 2 / math.pi)) < 0.05

    def test_generator_determinism(self):
        assert torch.equal(random_rotation(_gen(5)), random_rotation(_gen(5)))
        assert not torch.equal(random_rotation(_gen(5)), random_rotation(_gen(6)))

    def test_min_angle(self):
        for i in range(20):
            R = random_rotation(_gen(i), min_angle_deg=40.0, max_angle_deg=50.0, dtype=torch.float64)
            angle = float(rotation_error(make_transform(R, torch.zeros(3, dtype=torch.float64)), torch.eye(4, dtype=torch.float64)))
            assert 40.0 - 1e-6 <= angle <= 50.0 + 1e-6

    def test_exceptions(self):
        with pytest.raises(ValueError, match="max_angle_deg"):
            random_rotation(_gen(0), max_angle_deg=200.0)


class TestRandomTranslation:
    @settings(max_examples=30, deadline=None)
    @given(seeds, st.floats(min_value=0.0, max_value=10.0))
    def test_norm_within_radius(self, seed, radius):
        t = random_translation(_gen(seed), max_norm=radius, dtype=torch.float64)
        assert float(t.norm()) <= radius + 1e-9

    def test_exceptions(self):
        with pytest.raises(ValueError):
            random_translation(_gen(0), max_norm=-1.0)


class TestAxisAngle:
    def test_matches_scipy(self):
        v = torch.tensor([0.3, -1.2, 0.5], dtype=torch.float64)
        ref = Rotation.from_rotvec(v.numpy()).as_matrix()
        assert np.allclose(axis_angle_to_matrix(v).numpy(), ref, atol=1e-12)

    def test_zero_is_identity_and_finite_gradient(self):
        v = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        R = axis_angle_to_matrix(v)
        assert torch.allclose(R, torch.eye(3, dtype=torch.float64))
        (g,) = torch.autograd.grad(R.sum(), v)
        assert torch.isfinite(g).all()


class TestWeightedProcrustes:
    @settings(max_examples=30, deadline=None)
    @given(seeds)
    def test_recovers_transform(self, seed):
        g = _gen(seed)
        T = random_transform(g, dtype=torch.float64)
        src = torch.randn(20, 3, generator=g, dtype=torch.float64)
        res = weighted_procrustes(src, apply_transform(T, src))
        assert torch.allclose(res.transform, T, atol=1e-8)

    def test_matches_scipy_reference(self):
        # Reference implementation: scipy's Rotation.align_vectors (weighted Kabsch on centred points).
        g = _gen(4)
        T = random_transform(g, dtype=torch.float64)
        src = torch.randn(30, 3, generator=g, dtype=torch.float64)
        tgt = apply_transform(T, src) + 0.05 * torch.randn(30, 3, generator=g, dtype=torch.float64)
        w = torch.rand(30, generator=g, dtype=torch.float64)
        res = weighted_procrustes(src, tgt, w)
        wn = (w / w.sum()).numpy()
        mu_s, mu_t = (wn[:, None] * src.numpy()).sum(0), (wn[:, None] * tgt.numpy()).sum(0)
        rot, _ = Rotation.align_vectors(tgt.numpy() - mu_t, src.numpy() - mu_s, weights=w.numpy())
        assert np.allclose(res.rotation.numpy(), rot.as_matrix(), atol=1e-8)
        assert np.allclose(res.translation.numpy(), mu_t - rot.as_matrix() @ mu_s, atol=1e-8)

    def test_reflection_corrected(self):
        src = torch.randn(10, 3, generator=_gen(0), dtype=torch.float64)
        mirrored = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # best orthogonal fit is a reflection
        R = weighted_procrustes(src, mirrored).rotation
        assert math.isclose(float(torch.linalg.det(R)), 1.0, abs_tol=1e-9)

    def test_zero_weights_ignore_outliers(self):
        g = _gen(1)
        T = random_transform(g, dtype=torch.float64)
        src = torch.randn(12, 3, generator=g, dtype=torch.float64)
        tgt = apply_transform(T, src)
        tgt[8:] += 5.0  # outliers
        w = torch.tensor([1.0] * 8 + [0.0] * 4, dtype=torch.float64)
        assert torch.allclose(weighted_procrustes(src, tgt, w).transform, T, atol=1e-8)

    def test_too_few_effective_points(self):
        src = torch.randn(10, 3, generator=_gen(2))
        w = torch.zeros(10)
        w[:2] = 1.0
        with pytest.raises(InsufficientPointsError, match="at least 3"):
            weighted_procrustes(src, src, w)
        with pytest.raises(InsufficientPointsError):
            weighted_procrustes(src, src, torch.full((10,), 1e-3), weight_threshold=0.05)

    def test_exceptions(self):
        with pytest.raises(ValueError, match="shape"):
            weighted_procrustes(torch.zeros(5, 3), torch.zeros(6, 3))
        with pytest.raises(ValueError, match="weights"):
            weighted_procrustes(torch.zeros(5, 3), torch.zeros(5, 3), torch.ones(4))
        with pytest.raises(ValueError, match="non-negative"):
            weighted_procrustes(torch.randn(5, 3), torch.randn(5, 3), -torch.ones(5))

    def test_batched_equals_loop(self):
        g = _gen(3)
        src = torch.randn(3, 15, 3, generator=g)
        tgt = torch.randn(3, 15, 3, generator=g)
        batched = weighted_procrustes(src, tgt).transform
        for b in range(3):
            assert torch.allclose(batched[b], weighted_procrustes(src[b], tgt[b]).transform, atol=1e-5)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype_preserved(self, dtype):
        src = torch.randn(6, 3, generator=_gen(0)).to(dtype)
        assert weighted_procrustes(src, src).transform.dtype == dtype

    def test_gradcheck_weights_and_points(self):
        g = _gen(5)
        T = random_transform(g, dtype=torch.float64)
        src = torch.randn(8, 3, generator=g, dtype=torch.float64)
        tgt = (apply_transform(T, src) + 0.1 * torch.randn(8, 3, generator=g, dtype=torch.float64)).requires_grad_()
        w = (torch.rand(8, generator=g, dtype=torch.float64) + 0.1).requires_grad_()
        assert torch.autograd.gradcheck(lambda t, w: weighted_procrustes(src, t, w).transform, (tgt, w))


class TestRotationErrorRad:
    def test_matches_metric_and_has_finite_gradient_at_zero(self):
        from pcr_tta.geometry import rotation_error_rad

        T = random_transform(_gen(7), dtype=torch.float64)
        assert math.isclose(float(rotation_error_rad(T, torch.eye(4, dtype=torch.float64))),
                            math.radians(float(rotation_error(T, torch.eye(4, dtype=torch.float64)))), abs_tol=1e-6)
        aa = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        err = rotation_error_rad(make_transform(axis_angle_to_matrix(aa), torch.zeros(3, dtype=torch.float64)),
                                 torch.eye(4, dtype=torch.float64))
        (g,) = torch.autograd.grad(err, aa)
        assert torch.isfinite(g).all()


class TestBadArguments:
    def test_generator_must_be_a_generator(self):
        from pcr_tta.geometry import random_rotation, random_transform, random_translation

        for fn in (random_rotation, random_translation, random_transform):
            with pytest.raises(TypeError, match="torch.Generator"):
                fn(123)

    @pytest.mark.parametrize("kwargs", [dict(max_norm=float("inf")), dict(max_norm=float("nan")), dict(min_norm=None)])
    def test_translation_bounds_must_be_finite(self, kwargs):
        from pcr_tta.geometry import random_translation

        with pytest.raises(ValueError, match="norm"):
            random_translation(torch.Generator().manual_seed(0), **kwargs)

    def test_rotation_bound_nan(self):
        from pcr_tta.geometry import random_rotation

        with pytest.raises(ValueError, match="max_angle_deg"):
            random_rotation(torch.Generator().manual_seed(0), max_angle_deg=float("nan"))

    def test_procrustes_refuses_non_finite_and_integer_inputs(self):
        g = torch.Generator().manual_seed(0)
        s, t = torch.rand(10, 3, generator=g), torch.rand(10, 3, generator=g)
        w = torch.ones(10)
        w[3] = float("nan")  # NaN used to count as a zero weight and then poison the fit
        with pytest.raises(ValueError, match="NaN"):
            weighted_procrustes(s, t, w)
        s2 = s.clone()
        s2[0, 0] = float("inf")
        with pytest.raises(ValueError, match="NaN or infinite"):
            weighted_procrustes(s2, t)
        with pytest.raises(TypeError, match="floating-point"):
            weighted_procrustes(s.long(), t.long())


def test_apply_transform_shape_and_dtype_errors():
    from pcr_tta.geometry import apply_transform

    with pytest.raises(ValueError, match="T must have shape"):
        apply_transform(torch.eye(3), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="points must have shape"):
        apply_transform(torch.eye(4), torch.zeros(5, 4))
    with pytest.raises(ValueError, match="float64 but points are torch.float32"):
        apply_transform(torch.eye(4, dtype=torch.float64), torch.zeros(5, 3))
