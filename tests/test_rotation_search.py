"""RotationSearch: candidate sets, the support score, and a search that is K exact registrations, best kept."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from helpers import snapshot, surface_pair, tiny_model
from pcr_tta import RotationSearch, TTAWrapper
from pcr_tta.geometry import apply_transform, make_transform
from pcr_tta.metrics import rotation_error, translation_error
from pcr_tta.rotation_search import RotationSearchDiagnostics, search_rotations, support
from pcr_tta.types import RegistrationResult


def _yaw(deg: float) -> torch.Tensor:
    return torch.from_numpy(Rotation.from_euler("z", deg, degrees=True).as_matrix())


def _result(T: torch.Tensor, src: torch.Tensor, tgt: torch.Tensor, corr: torch.Tensor) -> RegistrationResult:
    return RegistrationResult(transform=T, correspondences=corr, inlier_logits=torch.zeros(corr.shape[0]),
                              source_points=src, target_points=tgt)


class TestCandidates:
    @pytest.mark.parametrize("k", [1, 4, 8, 12])
    def test_yaw_is_a_ring_of_k_rotations_about_the_axis_identity_first(self, k):
        s = RotationSearch.yaw(k)
        assert s.rotations.shape == (k, 3, 3) and s.rotations.dtype == torch.float64
        assert torch.equal(s.rotations[0], torch.eye(3, dtype=torch.float64))
        for i in range(k):
            expected = _yaw(360.0 * i / k)
            assert torch.allclose(s.rotations[i], expected, atol=1e-12)
        assert s.spec == f"yaw:{k}:z" and len(s) == k

    def test_yaw_about_another_axis_keeps_that_axis_fixed(self):
        for axis, v in (("y", [0, 1.0, 0]), ([1.0, 1.0, 0.0], [1 / math.sqrt(2), 1 / math.sqrt(2), 0])):
            R = RotationSearch.yaw(6, axis).rotations
            a = torch.tensor(v, dtype=torch.float64)
            assert torch.allclose(R @ a, a.expand(6, 3), atol=1e-12)
            assert float(rotation_error(R[1], torch.eye(3, dtype=torch.float64))) == pytest.approx(60.0)

    @pytest.mark.parametrize("name, size, radius", [("T", 12, 90.0), ("O", 24, 62.8), ("I", 60, 44.5)])
    def test_groups_cover_every_rotation_within_their_stated_radius(self, name, size, radius):
        s = RotationSearch.group(name)
        assert len(s) == size and torch.allclose(s.rotations[0], torch.eye(3, dtype=torch.float64))
        probes = torch.from_numpy(Rotation.random(3000, random_state=0).as_matrix())
        # angle(P, G) for every probe and candidate; the worst probe's nearest candidate
        cos = ((torch.einsum("pij,gij->pg", probes, s.rotations) - 1) / 2).clamp(-1, 1)
        worst = float(torch.rad2deg(torch.arccos(cos)).amin(dim=1).amax())
        assert radius - 8.0 < worst <= radius

    def test_parse_takes_what_the_command_line_takes(self):
        assert RotationSearch.parse("yaw:8").spec == "yaw:8:z"
        assert RotationSearch.parse("yaw:12:y").spec == "yaw:12:y"
        assert len(RotationSearch.parse("group:I")) == 60
        assert RotationSearch.parse("yaw:4", threshold=0.2).threshold == 0.2
        # A measured up vector (a tilted camera's gravity) round-trips through the spec the search records.
        tilted = RotationSearch.yaw(6, (0.0, -0.88, -0.46))
        again = RotationSearch.parse(tilted.spec)
        assert again.spec == tilted.spec and torch.allclose(again.rotations, tilted.rotations, atol=1e-5)
        for bad in ("yaw", "yaw:0", "yaw:x", "yaw:8:w", "yaw:8:1,2", "yaw:8:0,0,0", "yaw:8:a,b,c", "group:Q",
                    "spin:8", ""):
            with pytest.raises(ValueError, match="bad rotation search spec"):
                RotationSearch.parse(bad)
        with pytest.raises(TypeError, match="spec must be a str"):
            RotationSearch.parse(8)  # type: ignore[arg-type]

    def test_bad_rotations_and_thresholds_are_refused_by_name(self):
        with pytest.raises(ValueError, match=r"shape \(K, 3, 3\)"):
            RotationSearch(torch.eye(3))
        with pytest.raises(TypeError, match="floating"):
            RotationSearch(torch.eye(3, dtype=torch.int64)[None])
        reflection = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))[None]
        with pytest.raises(ValueError, match=r"rotations\[0\] is not a rotation .*det = -1"):
            RotationSearch(reflection)
        with pytest.raises(ValueError, match="NaN"):
            RotationSearch(torch.full((1, 3, 3), float("nan")))
        with pytest.raises(ValueError, match="threshold"):
            RotationSearch.yaw(4, threshold=0.0)

    def test_rotations_are_copied_in_float64(self):
        R = torch.eye(3)[None].clone()
        s = RotationSearch(R)
        R[0, 0, 0] = 5.0
        assert s.rotations.dtype == torch.float64 and float(s.rotations[0, 0, 0]) == 1.0

    def test_candidates_turn_the_cloud_about_its_centroid(self):
        src = surface_pair(0).source + torch.tensor([3.0, -2.0, 1.0])
        A = RotationSearch.yaw(5).candidates(src)
        assert A.shape == (5, 4, 4)
        c = src.double().mean(0)
        for k in range(5):
            moved = apply_transform(A[k], src.double())
            assert torch.allclose(moved.mean(0), c, atol=1e-9)


class TestSupport:
    def test_counts_correspondences_within_the_threshold_under_the_results_own_transform(self):
        src = torch.rand(10, 3, dtype=torch.float64)
        T = make_transform(_yaw(30.0), torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64))
        tgt = apply_transform(T, src)
        tgt[7:] += 1.0  # three correspondences off by sqrt(3) m
        corr = torch.arange(10).repeat(2, 1).T
        assert support(_result(T, src, tgt, corr), 0.1) == 7
        assert support(_result(T, src, tgt, corr), 2.0) == 10
        assert support(_result(T, src, tgt, corr[:0]), 0.1) == 0

    def test_needs_the_points_the_indices_refer_to(self):
        r = RegistrationResult(torch.eye(4), torch.zeros(3, 2, dtype=torch.long), torch.zeros(3))
        with pytest.raises(ValueError, match="source_points"):
            support(r, 0.1)


class _OrientedRegistrar:
    """A model that succeeds only near the canonical orientation: given a turned copy ``A x`` of ``source0`` it
    returns the exact ``T_target_source`` and identity correspondences when ``A`` turns by at most ``tolerance``
    degrees, else a transform 10 m off. Records the clouds it was called with."""

    def __init__(self, source0: torch.Tensor, T_target_source0: torch.Tensor, tolerance_deg: float = 20.0,
                 fail_on: int | None = None):
        self.source0 = source0.double()
        self.T = T_target_source0
        self.tol = tolerance_deg
        self.fail_on = fail_on
        self.calls: list[torch.Tensor] = []

    def __call__(self, source: torch.Tensor, target: torch.Tensor) -> RegistrationResult:
        from pcr_tta.geometry import weighted_procrustes

        self.calls.append(source)
        if self.fail_on is not None and len(self.calls) - 1 == self.fail_on:
            raise RuntimeError("too few correspondences")
        A = weighted_procrustes(self.source0, source.double(), torch.ones(source.shape[0], dtype=torch.float64))
        corr = torch.arange(source.shape[0]).repeat(2, 1).T
        if float(rotation_error(A.transform, torch.eye(4, dtype=torch.float64))) <= self.tol:
            T = self.T @ torch.linalg.inv(A.transform)
        else:
            T = make_transform(torch.eye(3, dtype=torch.float64), torch.tensor([10.0, 0.0, 0.0], dtype=torch.float64))
        return _result(T.float(), source, target, corr)


class TestSearch:
    def _case(self, applied_yaw: float, **kw):
        pair = surface_pair(1, max_angle_deg=0.0)
        src = pair.source.double()
        c = src.mean(0)
        R = _yaw(applied_yaw)
        A = make_transform(R, c - R @ c)
        rotated = apply_transform(A, src).float()
        T_gt = pair.T_target_source.double() @ torch.linalg.inv(A)
        target = apply_transform(pair.T_target_source.double(), src).float()  # exact, full overlap
        return rotated, target, T_gt, _OrientedRegistrar(src, pair.T_target_source.double(), **kw)

    def test_recovers_a_pair_turned_beyond_the_models_range_and_says_which_candidate(self):
        rotated, target, T_gt, reg = self._case(135.0)
        out = search_rotations(reg, rotated, target, RotationSearch.yaw(8), threshold=0.01)
        assert float(rotation_error(out.transform.double(), T_gt)) < 0.05
        assert float(translation_error(out.transform.double(), T_gt)) < 1e-4
        diag = out.extras["rotation_search"]
        assert isinstance(diag, RotationSearchDiagnostics)
        assert diag.index == 5 and len(diag.supports) == 8 and len(reg.calls) == 8  # 5 x 45 = 225 = -135
        assert diag.supports[5] == rotated.shape[0] and max(diag.supports[:5] + diag.supports[6:]) < diag.supports[5]
        assert diag.threshold == 0.01 and diag.spec == "yaw:8:z"

    def test_the_result_lives_in_the_original_source_frame(self):
        rotated, target, T_gt, reg = self._case(90.0)
        out = search_rotations(reg, rotated, target, RotationSearch.yaw(4), threshold=0.01)
        assert torch.allclose(out.source_points.double(), rotated.double(), atol=1e-5)
        assert support(out, 0.01) == out.extras["rotation_search"].supports[out.extras["rotation_search"].index]

    def test_each_candidate_is_exactly_the_registration_of_the_rotated_source(self):
        rotated, target, _, reg = self._case(0.0)
        search = RotationSearch.yaw(3)
        search_rotations(reg, rotated, target, search, threshold=0.01)
        A = search.candidates(rotated)
        for k, seen in enumerate(reg.calls):
            expected = (rotated.double() @ A[k, :3, :3].T + A[k, :3, 3]).float()
            assert torch.equal(seen, expected)

    def test_ties_keep_the_earliest_candidate(self):
        rotated, target, _, reg = self._case(0.0, tolerance_deg=400.0)  # every candidate "succeeds"
        out = search_rotations(reg, rotated, target, RotationSearch.yaw(4), threshold=10.0)
        assert out.extras["rotation_search"].index == 0

    def test_a_failing_candidate_is_skipped_and_all_failing_raises(self):
        rotated, target, T_gt, reg = self._case(90.0, fail_on=0)
        out = search_rotations(reg, rotated, target, RotationSearch.yaw(4), threshold=0.01)
        assert out.extras["rotation_search"].supports[0] == -1
        assert float(rotation_error(out.transform.double(), T_gt)) < 0.05

        def broken(s, t):
            raise RuntimeError("no matches")

        with pytest.raises(RuntimeError, match="no matches"):
            search_rotations(broken, rotated, target, RotationSearch.yaw(2), threshold=0.01)

    def test_a_threshold_is_required(self):
        rotated, target, _, reg = self._case(0.0)
        with pytest.raises(ValueError, match="no support threshold"):
            search_rotations(reg, rotated, target, RotationSearch.yaw(2))
        with pytest.raises(TypeError, match="RotationSearch"):
            search_rotations(reg, rotated, target, "yaw:2")  # type: ignore[arg-type]


class TestWrapper:
    def test_the_wrapper_keeps_the_best_supported_of_its_own_registrations(self, pair):
        model = tiny_model()
        before = snapshot(model)
        plain = TTAWrapper(model, aux_tasks=["reconstruction"], steps=0)
        searching = TTAWrapper(model, aux_tasks=["reconstruction"], steps=0, rotation_search="yaw:4")
        out = searching.register(pair.source, pair.target)
        diag = out.extras["rotation_search"]
        A = searching.rotation_search.candidates(pair.source)
        supports = []
        for k in range(4):
            rotated = (pair.source.double() @ A[k, :3, :3].T + A[k, :3, 3]).float()
            r = plain.register(rotated, pair.target)
            supports.append(support(r, model.inlier_threshold))
            if k == diag.index:
                assert torch.equal(out.transform, (r.transform.double() @ A[k]).float())
        assert diag.supports == supports and diag.index == int(np.argmax(supports))
        assert all(torch.equal(v, snapshot(model)[k]) for k, v in before.items())

    def test_tta_searches_the_adapted_registration_too(self, pair):
        w = TTAWrapper(tiny_model(), aux_tasks=["reconstruction"], steps=1, lr=1e-3, rotation_search="yaw:2")
        out = w(pair.source, pair.target)
        assert out.extras["tta"].accepted and "rotation_search" in out.extras
        assert len(out.extras["rotation_search"].supports) == 2

    def test_the_setting_is_validated_and_can_be_switched_off(self):
        w = TTAWrapper(tiny_model(), aux_tasks=["reconstruction"], steps=0)
        assert w.rotation_search is None
        w.rotation_search = "group:T"
        assert len(w.rotation_search) == 12
        w.rotation_search = None
        assert w.rotation_search is None
        with pytest.raises(ValueError, match="bad rotation search spec"):
            w.rotation_search = "yaw:-1"
        with pytest.raises(TypeError, match="rotation_search must be"):
            TTAWrapper(tiny_model(), aux_tasks=["reconstruction"], rotation_search=8)


@pytest.mark.slow
def test_a_real_3dmatch_pair_turned_half_way_round_registers_again(shared_data):
    # The shipped indoor model registers this pair as it comes and fails it turned by 180 deg about z (it was
    # trained with 30 deg of rotation augmentation); a ring of 4 yaws contains the candidate that turns it back.
    from pcr_tta import pretrained
    from pcr_tta.data import FolderPairs

    pair = FolderPairs(shared_data / "pairs" / "3dmatch_redkitchen")[0]
    src = pair.source.double()
    c = src.mean(0)
    R = _yaw(180.0)
    A = make_transform(R, c - R @ c)
    turned = apply_transform(A, src).float()
    T_gt = pair.T_target_source.double() @ torch.linalg.inv(A)
    plain = pretrained("pointdsc-indoor", steps=0)
    T_plain = plain.register(turned, pair.target).transform.double()
    assert float(rotation_error(T_plain, T_gt)) > 15.0
    plain.rotation_search = "yaw:4"
    T = plain.register(turned, pair.target).transform.double()
    assert float(rotation_error(T, T_gt)) < 15.0 and float(translation_error(T, T_gt)) < 0.3
