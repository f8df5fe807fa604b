"""Specification of the synthetic registration-pair generator (scenes, sensors, domains, make_pair, dataset)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pcr_tta.data import synthetic
from pcr_tta.metrics import rotation_error
from pcr_tta.data.dataset import collate_pairs, load_pair_npz, save_pair_npz
from pcr_tta.data.preprocessing import voxel_downsample
from pcr_tta.data.scenes import build_scene
from pcr_tta.data.sensors import PinholeCamera, SpinningLidar, cast_scan, lidar_pose, look_at_camera
from pcr_tta.data.synthetic import (
    DOMAINS,
    DomainConfig,
    SyntheticPairs,
    get_domain,
    make_pair,
    measure_overlap,
    shift,
)
from pcr_tta.types import RegistrationPair

# A cheap LiDAR variant so outdoor tests stay well under a second.
FAST_LIDAR = shift("outdoor-lidar", lidar_rings=32, lidar_columns=360, name="fast-lidar")


def _apply(T: torch.Tensor, x: torch.Tensor) -> np.ndarray:
    T = T.numpy()
    return x.numpy().astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def _median_nn(source: np.ndarray, target: torch.Tensor) -> float:
    d, _ = cKDTree(target.numpy()).query(source)
    return float(np.median(d))


class TestDomains:
    def test_required_domains_exist(self):
        for name in ("indoor-rgbd", "outdoor-lidar", "object", "object-noisy", "object-sparse", "indoor-lomatch"):
            assert name in DOMAINS and DOMAINS[name].name == name

    def test_shifted_variants_differ_from_their_base_in_the_advertised_knob(self):
        base = DOMAINS["object"]
        assert DOMAINS["object-noisy"].noise_std == pytest.approx(3 * base.noise_std)
        assert DOMAINS["object-noisy"].outlier_ratio > 0 == base.outlier_ratio
        assert DOMAINS["object-sparse"].voxel_size > base.voxel_size
        assert DOMAINS["indoor-lomatch"].overlap_range[1] <= 0.3 < DOMAINS["indoor-rgbd"].overlap_range[0] + 0.01

    def test_sensors_match_the_domain_family(self):
        assert DOMAINS["indoor-rgbd"].sensor == "pinhole" and DOMAINS["outdoor-lidar"].sensor == "lidar"


class TestDomainConfig:
    def test_is_frozen(self):
        with pytest.raises(dataclasses.FrozenInstanceError):
            DOMAINS["object"].noise_std = 1.0  # type: ignore[misc]

    def test_lists_are_normalised_to_float_tuples(self):
        cfg = DomainConfig(name="x", scene="object", sensor="pinhole", overlap_range=[0.2, 1])
        assert cfg.overlap_range == (0.2, 1.0) and isinstance(cfg.overlap_range, tuple)

    @pytest.mark.parametrize(
        "knob, value, match",
        [
            ("noise_std", -0.1, "noise_std"),
            ("noise_std", float("nan"), "noise_std"),
            ("outlier_ratio", 1.0, "outlier_ratio"),
            ("partiality", 0.95, "partiality"),
            ("voxel_size", 0.0, "voxel_size"),
            ("num_points", 2, "num_points"),
            ("num_points", True, "num_points"),
            ("overlap_range", (0.8, 0.2), "overlap_range"),
            ("overlap_range", (0.1, 1.5), "overlap_range"),
            ("view_rotation_deg", (0.0, 200.0), "view_rotation_deg"),
            ("max_rotation_deg", 181.0, "max_rotation_deg"),
            ("rotation_axis", "sideways", "rotation_axis"),
            ("scene", "forest", "scene"),
            ("sensor", "sonar", "sensor"),
            ("image_width", 0, "image_width"),
            ("max_range", 0.04, "min_range"),
            ("object_scale_m", (0.0, 0.5), "object_scale_m"),
        ],
    )
    def test_invalid_knobs_raise_value_error_naming_the_knob(self, knob, value, match):
        with pytest.raises(ValueError, match=match):
            shift("object", **{knob: value})

    def test_an_up_axis_extra_rotation_is_a_yaw_of_the_same_pair(self):
        # rotation_axis="up" changes only the axis of the extra motion: same views, noise and angle.
        def pair(**knobs):
            return SyntheticPairs(shift("object", num_points=300, **knobs), 1, seed=3)[0]

        def extra(p):  # source = A source_base, so T = T_base A^-1 and A = T^-1 T_base
            return torch.linalg.inv(p.T_target_source.double()) @ base.T_target_source.double()

        base = pair()
        up, free = pair(max_rotation_deg=180.0, rotation_axis="up"), pair(max_rotation_deg=180.0)
        z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        A_up, A_free = extra(up), extra(free)
        assert torch.equal(up.target, base.target) and torch.equal(free.target, base.target)
        assert torch.allclose(up.source.double(), base.source.double() @ A_up[:3, :3].T + A_up[:3, 3], atol=1e-4)
        assert torch.allclose(A_up[:3, :3] @ z, z, atol=1e-9)
        assert not torch.allclose(A_free[:3, :3] @ z, z, atol=1e-3)
        angle = [float(rotation_error(A, torch.eye(4, dtype=torch.float64))) for A in (A_up, A_free)]
        assert angle[0] > 1.0 and angle[0] == pytest.approx(angle[1], abs=1e-6)

    def test_z_is_the_former_up_bit_for_bit(self):
        def pair(axis):
            return SyntheticPairs(shift("object", num_points=300, max_rotation_deg=180.0, rotation_axis=axis), 1,
                                  seed=3)[0]

        up, z = pair("up"), pair("z")
        assert torch.equal(up.source, z.source) and torch.equal(up.T_target_source, z.T_target_source)

    def test_a_vertical_extra_rotation_turns_about_the_worlds_up_in_the_source_frame(self):
        # Pinhole frames are x right, y down, z forward; the synthetic indoor cameras look 5-35 deg down with
        # ~2 deg of roll, so the world's up in the camera frame lies 5-35 deg from -y, nearly in the y-z plane.
        # "z" would turn the camera about its optical axis instead.
        cfg = shift("indoor-rgbd", image_width=40, image_height=30, min_points=50)
        base = SyntheticPairs(cfg, 3, seed=11)
        turned = SyntheticPairs(shift(cfg, max_rotation_deg=180.0, rotation_axis="vertical"), 3, seed=11)
        for i in range(3):
            A = torch.linalg.inv(turned[i].T_target_source.double()) @ base[i].T_target_source.double()
            R = A[:3, :3]
            angle = float(rotation_error(A, torch.eye(4, dtype=torch.float64)))
            assert angle > 1.0
            w = torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
            axis = w / w.norm()
            axis = axis if axis[1] < 0 else -axis  # the sense toward up (-y)
            from_minus_y = math.degrees(math.acos(float(-axis[1])))
            assert 4.0 < from_minus_y < 36.0, from_minus_y
            assert abs(float(axis[0])) < math.sin(math.radians(8.0))
            assert torch.equal(turned[i].target, base[i].target)

    def test_fingerprint_changes_with_any_knob(self):
        assert DOMAINS["object"].fingerprint() != shift("object", noise_std=0.0021).fingerprint()
        assert DOMAINS["object"].fingerprint() == dataclasses.replace(DOMAINS["object"]).fingerprint()


class TestShift:
    def test_returns_modified_copy_and_leaves_base_alone(self):
        cfg = shift("object", noise_std=0.01)
        assert cfg.noise_std == 0.01 and DOMAINS["object"].noise_std != 0.01
        assert cfg.name == "object+noise_std=0.01"

    def test_explicit_name_wins(self):
        assert shift(DOMAINS["object"], partiality=0.2, name="obj-p").name == "obj-p"

    def test_unknown_knob_lists_valid_ones(self):
        with pytest.raises(ValueError, match="unknown DomainConfig knob.*noise_sigma.*valid knobs"):
            shift("object", noise_sigma=0.1)


class TestGetDomain:
    def test_unknown_name_lists_known(self):
        with pytest.raises(ValueError, match="unknown synthetic domain 'kitti'.*object"):
            get_domain("kitti")

    def test_wrong_type(self):
        with pytest.raises(TypeError):
            get_domain(3)  # type: ignore[arg-type]


class TestScenes:
    @pytest.mark.parametrize("kind", ["indoor", "outdoor", "object"])
    def test_builds_a_deterministic_open3d_mesh(self, kind):
        a = build_scene(kind, np.random.default_rng(4))
        b = build_scene(kind, np.random.default_rng(4))
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)
        mesh = a.mesh
        assert mesh.vertex.positions.shape[0] == a.vertices.shape[0] > 8
        assert int(a.triangles.max()) < a.vertices.shape[0]

    def test_object_diameter_in_the_requested_range(self):
        for s in range(5):
            scene = build_scene("object", np.random.default_rng(s), scale_range=(0.1, 0.5))
            diameter = np.linalg.norm(np.ptp(scene.vertices, axis=0))
            assert 0.1 - 1e-4 <= diameter <= 0.5 + 1e-4

    def test_unknown_kind(self):
        with pytest.raises(ValueError, match="unknown scene kind"):
            build_scene("forest", np.random.default_rng(0))


class TestSensors:
    def test_pinhole_directions_are_unit_forward_rays(self):
        cam = PinholeCamera(width=16, height=12, fov_deg=60.0)
        d = cam.directions()
        assert d.shape == (192, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
        assert (d[:, 2] > 0).all()
        # Horizontal fov: the outermost pixel centres sit just inside +-30 degrees.
        half = np.degrees(np.arctan2(np.abs(d[:, 0]), d[:, 2])).max()
        assert 27.0 < half < 30.0

    def test_lidar_rings_span_the_vertical_fov(self):
        d = SpinningLidar(rings=8, columns=32, vertical_fov_deg=(-20.0, 4.0)).directions()
        el = np.degrees(np.arcsin(d[:, 2]))
        assert d.shape == (256, 3) and el.min() == pytest.approx(-20.0) and el.max() == pytest.approx(4.0)
        assert len(np.unique(np.round(el, 6))) == 8

    def test_look_at_camera_is_a_rotation_looking_at_the_target(self):
        T = look_at_camera(np.array([1.0, 2.0, 1.5]), np.array([3.0, 2.0, 1.0]), roll=0.3)
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], np.array([2.0, 0.0, -0.5]) / math.hypot(2.0, 0.5), atol=1e-12)

    def test_cast_scan_measures_the_distance_to_a_wall(self):
        scene = build_scene("indoor", np.random.default_rng(0))
        W, D, _ = scene.info["size"]
        # Camera in front of the x = 0 wall looking straight at it from 1 m; the central ray hits the wall
        # unless furniture is in the way, so check the median over the central pixels instead of one ray.
        T = look_at_camera(np.array([1.0, D / 2, 2.3]), np.array([0.0, D / 2, 2.3]))
        cam = PinholeCamera(width=9, height=9, fov_deg=10.0, min_range=0.1, max_range=5.0)
        scan = cast_scan(scene.raycaster, cam, T)
        assert np.median(scan.ranges * scan.directions[:, 2]) == pytest.approx(1.0, abs=1e-4)

    def test_lidar_drops_returns_closer_than_min_range(self):
        scene = build_scene("outdoor", np.random.default_rng(1))
        lidar = SpinningLidar(rings=16, columns=90, min_range=5.0, max_range=30.0)
        scan = cast_scan(scene.raycaster, lidar, lidar_pose(np.array([0.0, 0.0, 1.73]), 0.0))
        assert scan.ranges.size > 0 and scan.ranges.min() >= 5.0 and scan.ranges.max() <= 30.0


class TestMakePair:
    def test_shapes_dtypes_and_meta(self):
        p = make_pair("object", 3)
        assert isinstance(p, RegistrationPair)
        assert p.source.dtype == p.target.dtype == torch.float32
        assert p.source.shape[1] == p.target.shape[1] == 3
        assert p.T_target_source.dtype == torch.float64 and p.T_target_source.shape == (4, 4)
        R = p.T_target_source[:3, :3]
        torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-9, rtol=0)
        for key in ("name", "domain", "seed", "overlap", "sensor"):
            assert key in p.meta
        assert p.meta["domain"] == "object" and p.meta["seed"] == 3 and p.meta["sensor"] == "pinhole"
        assert 0.0 <= p.meta["overlap"] <= 1.0

    def test_object_pairs_are_learnable_size(self):
        sizes = [min(make_pair("object", s).source.shape[0], make_pair("object", s).target.shape[0])
                 for s in range(6)]
        assert max(sizes) <= 2048 and np.median(sizes) >= 1000

    @pytest.mark.parametrize("domain", ["object", "indoor-rgbd", FAST_LIDAR])
    def test_deterministic_by_seed(self, domain):
        a, b = make_pair(domain, 11), make_pair(domain, 11)
        assert torch.equal(a.source, b.source) and torch.equal(a.target, b.target)
        assert torch.equal(a.T_target_source, b.T_target_source) and a.meta == b.meta

    def test_different_seeds_differ(self):
        a, b = make_pair("object", 1), make_pair("object", 2)
        assert a.source.shape != b.source.shape or not torch.equal(a.source, b.source)
        assert not torch.equal(a.T_target_source, b.T_target_source)

    def test_does_not_touch_global_rng(self):
        torch.manual_seed(0)
        np.random.seed(0)
        expect_t, expect_n = torch.rand(1), np.random.rand()
        torch.manual_seed(0)
        np.random.seed(0)
        make_pair("object", 5)
        assert torch.rand(1) == expect_t and np.random.rand() == expect_n

    @pytest.mark.parametrize("domain", ["object", "indoor-rgbd", FAST_LIDAR, "object-rotated"])
    def test_ground_truth_maps_source_onto_target(self, domain):
        p = make_pair(domain, 2)
        T = p.T_target_source
        d_gt = _median_nn(_apply(T, p.source), p.target)
        d_id = _median_nn(p.source.numpy(), p.target)
        d_inv = _median_nn(_apply(torch.linalg.inv(T), p.source), p.target)
        assert d_gt < 0.5 * d_id and d_gt < 0.5 * d_inv
        r = p.meta["overlap_radius"]
        src, tgt, Tn = p.source.numpy(), p.target.numpy(), T.numpy()
        ov_gt = measure_overlap(src, tgt, Tn, r)
        assert ov_gt == pytest.approx(p.meta["overlap"])
        assert ov_gt > measure_overlap(src, tgt, np.eye(4), r) + 0.25
        assert ov_gt > measure_overlap(src, tgt, np.linalg.inv(Tn), r) + 0.25

    def test_clouds_live_in_their_own_sensor_frames(self):
        p = make_pair("object", 0)
        # A pinhole camera sees only points in front of it, and the sensor moved between the views.
        assert (p.source[:, 2] > 0).all() and (p.target[:, 2] > 0).all()
        assert not torch.allclose(p.T_target_source, torch.eye(4, dtype=torch.float64), atol=1e-2)
        lidar = make_pair(FAST_LIDAR, 0)
        r = lidar.target.norm(dim=1)
        # Ranges respect the LiDAR limits (plus range noise), and the ground lies ~1.73 m below the sensor.
        assert r.min() > FAST_LIDAR.min_range - 0.2 and r.max() < FAST_LIDAR.max_range + 0.2
        assert abs(float(torch.quantile(lidar.target[:, 2], 0.1)) + 1.73) < 0.3

    def test_num_points_caps_each_cloud(self):
        cfg = shift("indoor-rgbd", num_points=300)
        p = make_pair(cfg, 0)
        assert p.source.shape[0] <= 300 and p.target.shape[0] <= 300
        assert make_pair("indoor-rgbd", 0).source.shape[0] > 300

    def test_low_overlap_domain_has_lower_measured_overlap(self):
        low = [make_pair("object-lomatch", s).meta["overlap"] for s in range(6)]
        high = [make_pair("object", s).meta["overlap"] for s in range(6)]
        assert np.mean(low) < np.mean(high) - 0.3
        lo_indoor = np.mean([make_pair("indoor-lomatch", s).meta["overlap"] for s in range(4)])
        hi_indoor = np.mean([make_pair("indoor-rgbd", s).meta["overlap"] for s in range(4)])
        assert lo_indoor < 0.4 < hi_indoor

    def test_overlap_range_is_approximately_respected(self):
        cfg = shift("object", overlap_range=(0.6, 0.8), max_view_tries=30)
        ov = [make_pair(cfg, s).meta["overlap"] for s in range(6)]
        assert 0.5 < np.median(ov) < 0.9

    def test_noise_knob_increases_residual_under_ground_truth(self):
        def residual(cfg: DomainConfig) -> float:
            p = make_pair(cfg, 4)
            return _median_nn(_apply(p.T_target_source, p.source), p.target)

        clean = residual(shift("object", noise_std=0.0))
        noisy = residual(shift("object", noise_std=0.02))
        assert noisy > 2 * clean

    def test_noise_does_not_move_the_viewpoints(self):
        a, b = make_pair("object", 4), make_pair(shift("object", noise_std=0.02), 4)
        torch.testing.assert_close(a.T_target_source, b.T_target_source)

    def test_outlier_ratio_sets_the_fraction_of_far_points(self):
        def far_fraction(cfg: DomainConfig) -> float:
            p = make_pair(cfg, 1)
            moved = _apply(p.T_target_source, p.source)
            clean = make_pair(shift(cfg, outlier_ratio=0.0), 1)
            d, _ = cKDTree(_apply(clean.T_target_source, clean.source)).query(moved)
            return float(np.mean(d > 0.01))

        assert far_fraction(shift("object", noise_std=0.0)) == 0.0
        frac = far_fraction(shift("object", noise_std=0.0, outlier_ratio=0.2))
        assert 0.15 < frac <= 0.21

    def test_partiality_removes_points(self):
        full = make_pair(shift("object", num_points=None), 0)
        part = make_pair(shift("object", num_points=None, partiality=0.5), 0)
        assert part.source.shape[0] < 0.7 * full.source.shape[0]

    def test_extra_rotation_knob_makes_the_transform_larger(self):
        def angle(cfg: DomainConfig | str, seed: int) -> float:
            R = make_pair(cfg, seed).T_target_source[:3, :3]
            return math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(R)) - 1) / 2))))

        base = [angle("object", s) for s in range(5)]
        rotated = [angle("object-rotated", s) for s in range(5)]
        assert np.mean(rotated) > np.mean(base) + 20

    def test_pairs_per_scene_is_order_independent(self):
        cfg = shift("indoor-rgbd", pairs_per_scene=4)
        synthetic._SCENE_CACHE.clear()
        direct = make_pair(cfg, 6)
        synthetic._SCENE_CACHE.clear()
        make_pair(cfg, 5)  # warms the cache with the shared scene
        cached = make_pair(cfg, 6)
        assert torch.equal(direct.source, cached.source) and direct.meta["scene_seed"] == 1
        assert make_pair(cfg, 4).meta["scene_seed"] == make_pair(cfg, 7).meta["scene_seed"]

    @pytest.mark.parametrize("seed", [-1, 1.5, True, "3"])
    def test_bad_seed(self, seed):
        with pytest.raises(ValueError, match="seed"):
            make_pair("object", seed)


class TestMeasureOverlap:
    def test_identical_disjoint_and_half(self):
        pts = np.random.default_rng(0).uniform(size=(200, 3))
        eye = np.eye(4)
        assert measure_overlap(pts, pts, eye, 0.01) == 1.0
        far = eye.copy()
        far[:3, 3] = 10.0
        assert measure_overlap(pts, pts, far, 0.01) == 0.0
        assert measure_overlap(pts, pts[pts[:, 0] < 0.5], eye, 1e-6) == pytest.approx(np.mean(pts[:, 0] < 0.5))

    def test_uses_the_transform_direction_source_to_target(self):
        pts = np.random.default_rng(1).uniform(size=(100, 3))
        T = np.eye(4)
        T[:3, 3] = [1.0, 0.0, 0.0]
        assert measure_overlap(pts, pts + [1.0, 0.0, 0.0], T, 1e-6) == 1.0
        assert measure_overlap(pts, pts + [1.0, 0.0, 0.0], np.linalg.inv(T), 1e-6) < 0.1

    def test_bad_radius(self):
        with pytest.raises(ValueError, match="radius"):
            measure_overlap(np.zeros((3, 3)), np.zeros((3, 3)), np.eye(4), 0.0)


class TestVoxelise:
    def test_agrees_with_voxel_downsample(self):
        pts = np.random.default_rng(3).normal(size=(5000, 3)) * 2.0
        kept, idx = synthetic._voxelise(pts, 0.25)
        ref, ref_idx = voxel_downsample(torch.from_numpy(pts), 0.25, return_index=True)
        assert np.array_equal(idx, ref_idx.numpy()) and np.array_equal(kept, ref.numpy())


class TestSyntheticPairs:
    def test_length_and_item_derivation(self):
        ds = SyntheticPairs("object", 3, seed=2)
        assert len(ds) == 3
        item = ds[1]
        ref = make_pair("object", 2 * 1_000_003 + 1)
        assert torch.equal(item.source, ref.source) and item.meta == ref.meta
        assert torch.equal(ds[-1].source, ds[2].source)

    def test_index_errors(self):
        ds = SyntheticPairs("object", 2)
        with pytest.raises(IndexError):
            ds[2]
        with pytest.raises(IndexError):
            ds[-3]
        with pytest.raises(ValueError, match="length"):
            SyntheticPairs("object", -1)
        with pytest.raises(ValueError, match="seed"):
            SyntheticPairs("object", 1, seed=-2)

    def test_cache_round_trip_loads_instead_of_regenerating(self, tmp_path, monkeypatch):
        ds = SyntheticPairs("object", 2, seed=1, cache_dir=tmp_path)
        first = ds[0]
        path = tmp_path / "object-1-0.npz"
        assert path.is_file() and ds.cache_path(0) == path

        def boom(*args, **kwargs):
            raise AssertionError("cache hit must not regenerate")

        monkeypatch.setattr(synthetic, "make_pair", boom)
        again = ds[0]
        assert torch.equal(first.source, again.source) and torch.equal(first.target, again.target)
        assert torch.equal(first.T_target_source, again.T_target_source) and first.meta == again.meta

    def test_corrupt_cache_file_is_regenerated_with_a_warning(self, tmp_path):
        ds = SyntheticPairs("object", 1, cache_dir=tmp_path)
        expected = ds[0]
        path = ds.cache_path(0)
        path.write_bytes(b"not a zip file")
        with pytest.warns(RuntimeWarning, match=str(path.name)):
            item = ds[0]
        assert torch.equal(item.source, expected.source)
        assert torch.equal(load_pair_npz(path).source, expected.source)  # overwritten with a good file

    def test_cache_from_another_config_is_not_reused(self, tmp_path):
        a = SyntheticPairs(shift("object", noise_std=0.0, name="obj"), 1, cache_dir=tmp_path)[0]
        b = SyntheticPairs(shift("object", noise_std=0.02, name="obj"), 1, cache_dir=tmp_path)[0]
        assert not torch.equal(a.source, b.source)

    def test_shifted_names_make_safe_file_names(self, tmp_path):
        ds = SyntheticPairs(shift("object", overlap_range=(0.2, 0.4)), 1, cache_dir=tmp_path)
        assert "/" not in ds.cache_path(0).name and " " not in ds.cache_path(0).name

    def test_works_with_a_dataloader(self):
        loader = torch.utils.data.DataLoader(SyntheticPairs("object", 3), batch_size=2, collate_fn=collate_pairs)
        batches = list(loader)
        assert [len(b) for b in batches] == [2, 1] and isinstance(batches[0][0], RegistrationPair)

    def test_saved_pair_round_trips(self, tmp_path):
        p = make_pair("object", 9)
        q = load_pair_npz(save_pair_npz(p, tmp_path / "p.npz"))
        assert torch.equal(p.source, q.source) and q.meta == p.meta


def test_valid_pairs_skips_seeds_without_a_pair(monkeypatch):
    from pcr_tta.data import synthetic

    real = synthetic.make_pair

    def flaky(config, seed):
        if seed % 3 == 1:
            raise synthetic.PairGenerationError(f"seed {seed}")
        return real(config, seed)

    monkeypatch.setattr(synthetic, "make_pair", flaky)
    pairs, skipped = synthetic.valid_pairs(synthetic.shift("object", num_points=128), 3, seed=0)
    assert len(pairs) == 3 and skipped == 1
    assert [p.meta["seed"] for p in pairs] == [0, 2, 3]
