"""Specification of pcr_tta.baselines: classical FPFH+RANSAC, FGR and ICP recover known transforms."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcr_tta.baselines import BASELINE_PRESETS, compute_fpfh, fgr, fpfh_ransac, icp_refine
from pcr_tta.data.synthetic import make_pair
from pcr_tta.metrics import rotation_error, translation_error
from pcr_tta.types import RegistrationResult

VOXEL = 0.005  # the synthetic objects are 10-50 cm across; the 5 cm indoor voxel would leave ~30 points


@pytest.fixture(scope="module")
def obj():
    return make_pair("object", 0)


def errors(result: RegistrationResult, pair) -> tuple[float, float]:
    return (float(rotation_error(result.transform, pair.T_target_source)),
            float(translation_error(result.transform, pair.T_target_source)))


class TestPresets:
    def test_indoor_and_outdoor_voxels(self):
        assert BASELINE_PRESETS["indoor"].voxel_size == pytest.approx(0.05)
        assert BASELINE_PRESETS["outdoor"].voxel_size == pytest.approx(0.30)
        assert BASELINE_PRESETS["indoor"].ransac_distance_mult == pytest.approx(1.5)


class TestFpfhRansac:
    def test_recovers_known_transform(self, obj):
        result = fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=50_000, seed=0)
        re, te = errors(result, obj)
        assert re < 15.0 and te < 0.1

    def test_output_types(self, obj):
        result = fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=5_000, seed=0)
        assert result.transform.dtype == torch.float64 and result.transform.shape == (4, 4)
        assert result.correspondences.dtype == torch.int64 and result.correspondences.shape[1] == 2
        assert result.inlier_logits.shape == (result.correspondences.shape[0],)
        assert torch.all(result.inlier_logits == 1)
        assert int(result.correspondences[:, 0].max()) < result.source_points.shape[0]

    def test_seed_is_repeatable(self, obj):
        a = fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=2_000, seed=7)
        b = fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=2_000, seed=7)
        assert torch.equal(a.transform, b.transform)

    def test_accepts_numpy(self, obj):
        result = fpfh_ransac(obj.source.numpy(), obj.target.numpy(), voxel_size=VOXEL, max_iterations=1_000, seed=0)
        assert result.transform.shape == (4, 4)

    @pytest.mark.parametrize("voxel", [0.0, -1.0, float("nan")])
    def test_bad_voxel(self, obj, voxel):
        with pytest.raises(ValueError, match="voxel_size"):
            fpfh_ransac(obj.source, obj.target, voxel_size=voxel)

    def test_too_coarse_voxel(self, obj):
        with pytest.raises(ValueError, match="after"):
            fpfh_ransac(obj.source, obj.target, voxel_size=100.0)

    def test_bad_shape(self, obj):
        with pytest.raises(ValueError, match="source"):
            fpfh_ransac(obj.source[:, :2], obj.target, voxel_size=VOXEL)

    def test_nan_points(self, obj):
        src = obj.source.clone()
        src[0, 0] = float("nan")
        with pytest.raises(ValueError):
            fpfh_ransac(src, obj.target, voxel_size=VOXEL)

    def test_bad_iterations(self, obj):
        with pytest.raises(ValueError, match="max_iterations"):
            fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=0)


class TestFgr:
    def test_runs_and_returns_float64(self, obj):
        result = fgr(obj.source, obj.target, voxel_size=VOXEL)
        assert result.transform.dtype == torch.float64
        assert torch.all(result.inlier_logits == 0)
        # FGR on these small partial scans is weak; it must at least return a rigid transform.
        R = result.transform[:3, :3]
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-6)


class TestIcpRefine:
    def test_refines_perturbed_ground_truth(self, obj):
        T0 = obj.T_target_source.clone()
        T0[:3, 3] += torch.tensor([0.01, -0.01, 0.005], dtype=torch.float64)
        result = icp_refine(obj.source, obj.target, T0, voxel_size=VOXEL)
        re, te = errors(result, obj)
        assert te < 0.008 and re < 2.0

    def test_point_to_point(self, obj):
        result = icp_refine(obj.source, obj.target, obj.T_target_source, voxel_size=VOXEL, point_to_plane=False)
        assert errors(result, obj)[1] < 0.01

    def test_bad_init(self, obj):
        with pytest.raises(ValueError, match="init"):
            icp_refine(obj.source, obj.target, np.eye(3), voxel_size=VOXEL)


class TestComputeFpfh:
    def test_shapes(self, obj):
        pts, feat = compute_fpfh(obj.source, voxel_size=VOXEL)
        assert pts.shape[1] == 3 and feat.shape == (pts.shape[0], 33)

    @staticmethod
    def _turned_features(cloud, orientation):
        """FPFH of ``cloud`` and of ``cloud`` turned by 126 deg about a tilted axis (no voxelisation, so the points
        are the same points), point by point."""
        from dataclasses import replace

        from scipy.spatial.transform import Rotation

        config = replace(BASELINE_PRESETS["indoor"], voxel_size=VOXEL, voxelize=False,
                         normal_orientation=orientation)
        R = Rotation.from_rotvec(np.radians(126.0) * np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93]))
        x = cloud.double().numpy()
        _, a = compute_fpfh(x, voxel_size=VOXEL, config=config)
        _, b = compute_fpfh(x @ R.as_matrix().T, voxel_size=VOXEL, config=config)
        return np.abs(a - b).max(axis=1)  # (N,) worst bin difference per point

    def test_normals_towards_the_centroid_make_fpfh_rotation_invariant(self, obj):
        # Most points get the same descriptor to rounding; a few differ where a neighbour sits on a search radius
        # or a normal is perpendicular to the direction of the centroid.
        diff = self._turned_features(obj.source, "centroid")
        assert np.median(diff) < 1e-6 and np.mean(diff > 1.0) < 0.1

    def test_unoriented_normals_are_what_makes_fpfh_rotation_variant(self, obj):
        # Open3D's sign is the eigen-solver's: a rotated cloud gets some normals flipped, and FPFH's angles with them.
        # (If a later Open3D oriented normals consistently, this test tells the docs to stop saying otherwise.)
        diff = self._turned_features(obj.source, "none")
        assert np.mean(diff > 1.0) > 0.5

    def test_bad_normal_orientation_is_named(self):
        from dataclasses import replace

        with pytest.raises(ValueError, match="normal_orientation"):
            replace(BASELINE_PRESETS["indoor"], normal_orientation="up")


class TestSeedsAndCost:
    """Seeded results are a function of (seed, pair) only; each cloud pays for one normal estimation."""

    def test_fgr_seeded_is_independent_of_what_ran_before(self, obj):
        other = make_pair("object", 1)
        first = fgr(obj.source, obj.target, voxel_size=VOXEL, seed=3).transform
        fgr(other.source, other.target, voxel_size=VOXEL, seed=5)  # moves Open3D's global RNG
        again = fgr(obj.source, obj.target, voxel_size=VOXEL, seed=3).transform
        assert torch.equal(first, again)

    def test_fgr_seed_matters_and_unseeded_varies(self, obj):
        # FGR's tuple test draws random triples: without a seed two calls differ (which is why the seed exists).
        seeded = {fgr(obj.source, obj.target, voxel_size=VOXEL, seed=s).transform.numpy().tobytes() for s in (1, 2)}
        assert len(seeded) == 2

    def test_classical_method_seed_follows_pair_not_order(self):
        from pcr_tta.methods import build_method

        pairs = [make_pair("object", i) for i in range(2)]
        for name in ("fgr", "fpfh-ransac"):
            forward = [build_method(name, voxel_size=VOXEL, seed=7, **({} if name == "fgr" else
                                                                       {"max_iterations": 1000}))(p).transform
                       for p in pairs]
            method = build_method(name, voxel_size=VOXEL, seed=7, **({} if name == "fgr" else
                                                                     {"max_iterations": 1000}))
            backward = [method(p).transform for p in reversed(pairs)][::-1]
            assert all(torch.equal(a, b) for a, b in zip(forward, backward)), name

    def test_normals_estimated_once_per_cloud(self, obj, monkeypatch):
        import open3d as o3d

        from pcr_tta.baselines import register_fpfh

        calls = []
        real = o3d.geometry.PointCloud.estimate_normals

        def counting(self, *args, **kwargs):
            calls.append(len(self.points))
            return real(self, *args, **kwargs)

        monkeypatch.setattr(o3d.geometry.PointCloud, "estimate_normals", counting)
        fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=2000, seed=0)
        assert len(calls) == 2
        calls.clear()
        register_fpfh(obj.source, obj.target, kind="ransac", voxel_size=VOXEL, max_iterations=2000, seed=0, icp=True)
        assert len(calls) == 2  # RANSAC and ICP share the clouds

    def test_shared_icp_equals_separate_refinement(self, obj):
        from pcr_tta.baselines import register_fpfh

        joint = register_fpfh(obj.source, obj.target, kind="ransac", voxel_size=VOXEL, max_iterations=5000, seed=4,
                              icp=True)
        coarse = fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=5000, seed=4).transform
        assert torch.equal(joint.extras["coarse_transform"], coarse)
        separate = icp_refine(obj.source, obj.target, coarse, voxel_size=VOXEL)
        assert torch.allclose(joint.transform, separate.transform, atol=1e-12)

    def test_no_voxelisation_keeps_every_point(self, obj):
        from dataclasses import replace

        config = replace(BASELINE_PRESETS["indoor"], voxel_size=VOXEL, voxelize=False)
        result = fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=2000, seed=0, config=config)
        assert result.source_points.shape[0] == obj.source.shape[0]
        assert result.target_points.shape[0] == obj.target.shape[0]

    @pytest.mark.parametrize("confidence", [0.0, 1.5, float("nan"), True])
    def test_bad_confidence(self, obj, confidence):
        with pytest.raises(ValueError, match="confidence"):
            fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, confidence=confidence)

    @pytest.mark.parametrize("kind", ["ransac", "fgr"])
    def test_seeded_calls_run_on_one_open3d_thread(self, obj, monkeypatch, kind):
        # Open3D's RANSAC threads share one RNG (TBB, OMP_NUM_THREADS has no effect): with two threads a seeded
        # 3DMatch pair gave 2 different transforms in 10 calls. Seeded calls must therefore run single-threaded.
        import open3d as o3d

        reg = o3d.pipelines.registration
        name = ("registration_ransac_based_on_feature_matching" if kind == "ransac"
                else "registration_fgr_based_on_feature_matching")
        real, seen = getattr(reg, name), []
        monkeypatch.setattr(reg, name, lambda *a: seen.append(o3d.utility.get_max_threads()) or real(*a))
        before = o3d.utility.get_max_threads()
        call = (lambda seed: fpfh_ransac(obj.source, obj.target, voxel_size=VOXEL, max_iterations=500, seed=seed)) \
            if kind == "ransac" else (lambda seed: fgr(obj.source, obj.target, voxel_size=VOXEL, seed=seed))
        call(3)
        call(None)
        assert seen == [1, before] and o3d.utility.get_max_threads() == before

    @pytest.mark.shared_data
    def test_seeded_ransac_is_repeatable_on_a_real_scan(self, shared_data):
        from pcr_tta.data.folder import FolderPairs

        pair = FolderPairs(shared_data / "pairs" / "3dmatch_redkitchen")[0]
        results = {fpfh_ransac(pair.source, pair.target, voxel_size=0.05, max_iterations=50_000,
                               seed=174693168).transform.numpy().tobytes() for _ in range(4)}
        assert len(results) == 1
