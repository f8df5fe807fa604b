"""Specification of the scene variety (scene_detail=1), the sensor artefacts and the overlap control."""

import math

import numpy as np
import open3d as o3d
import pytest

from pcr_tta.data.scenes import build_scene, ground_height
from pcr_tta.data.sensors import SpinningLidar, biased_ring_directions, cast_scan, quantize_depth
from pcr_tta.data.synthetic import DOMAINS, DomainConfig, make_pair, shift

# Fingerprints of the domains that existed before scene_detail and the sensor artefacts were added: new knobs at
# their defaults must leave every existing domain (its config hash, hence its cache files) unchanged. The pairs
# themselves were checked bit-identical against the previous generator when the knobs were added.
EXISTING_FINGERPRINTS = {
    "indoor-lomatch": "3e50983ea962", "indoor-noisy": "041b04c56a48", "indoor-rgbd": "db9e696f8e24",
    "object": "0348199640e0", "object-lomatch": "3857490b6b49", "object-noisy": "500028a060f4",
    "object-partial": "5eb1705a461c", "object-rotated": "06b5d8a2860c", "object-sparse": "44ebaa4d090e",
    "outdoor-lidar": "f29971fb1098", "outdoor-lidar32": "907c4eaca76f", "outdoor-lomatch": "db3a2d496145",
}


def cast(scene, origin, direction):
    rays = np.concatenate([origin, direction])[None].astype(np.float32)
    return float(scene.raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()[0])


def test_existing_domains_keep_their_fingerprints():
    assert {n: DOMAINS[n].fingerprint() for n in EXISTING_FINGERPRINTS} == EXISTING_FINGERPRINTS


@pytest.mark.parametrize("kind", ["indoor", "outdoor"])
def test_detailed_scenes_are_seeded(kind):
    a = build_scene(kind, np.random.default_rng(3), detail=1)
    b = build_scene(kind, np.random.default_rng(3), detail=1)
    c = build_scene(kind, np.random.default_rng(4), detail=1)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)
    assert a.info["detail"] == 1


def test_rooms_have_doors_and_windows_one_can_see_through():
    seen = {"door": 0, "window": 0}
    for seed in range(6):
        scene = build_scene("indoor", np.random.default_rng(seed), detail=1)
        W, D, _ = scene.info["size"]
        assert any(z0 == 0.0 for _, _, _, z0, _ in scene.info["openings"])  # every room has a door
        for wall, u0, u1, z0, z1 in scene.info["openings"]:
            u, z = (u0 + u1) / 2, (z0 + z1) / 2
            # From just inside the wall, straight out through the middle of the hole: nothing but sky.
            origin, direction = {
                0: ([u, 0.05, z], [0, -1, 0]), 1: ([u, D - 0.05, z], [0, 1, 0]),
                2: ([0.05, u, z], [-1, 0, 0]), 3: ([W - 0.05, u, z], [1, 0, 0]),
            }[wall]
            assert math.isinf(cast(scene, np.array(origin, float), np.array(direction, float)))
            seen["door" if z0 == 0.0 else "window"] += 1
    assert seen["door"] >= 6 and seen["window"] >= 1


def test_street_ground_slopes_and_has_kerbs():
    grades = []
    for seed in range(4):
        scene = build_scene("outdoor", np.random.default_rng(seed), detail=1)
        info = scene.info
        for x, y in [(-30.0, 0.0), (12.0, 0.5 * info["road_half_width"]), (40.0, -0.9 * info["road_half_width"])]:
            hit = cast(scene, np.array([x, y, 30.0]), np.array([0.0, 0.0, -1.0]))
            assert abs((30.0 - hit) - float(ground_height(info, x, y))) < 0.02
        # The sidewalk is a kerb height above the road edge.
        y = info["road_half_width"] + 0.3
        walk = 30.0 - cast(scene, np.array([5.0, y, 30.0]), np.array([0.0, 0.0, -1.0]))
        edge = float(ground_height(info, 5.0, info["road_half_width"]))
        assert walk - edge == pytest.approx(info["kerb"], abs=0.02)
        grades.append(info["grade"])
    assert len(set(np.sign(grades))) == 2 or max(map(abs, grades)) > 0.01  # slopes really vary


def test_flat_streets_report_zero_ground_height():
    scene = build_scene("outdoor", np.random.default_rng(0))
    assert float(ground_height(scene.info, 10.0, 1.0)) == 0.0


def test_quantize_depth_steps_grow_quadratically():
    z = np.linspace(0.5, 4.0, 2000)
    q = quantize_depth(z, 0.003)
    assert np.all(np.abs(q - z) <= 0.6 * 0.003 * z**2 + 1e-12)
    near, far = np.diff(np.unique(q[z < 1.0])), np.diff(np.unique(q[z > 3.0]))
    assert far.mean() > 8 * near.mean()
    with pytest.raises(ValueError, match="step_at_1m"):
        quantize_depth(z, 0.0)


def test_ring_bias_moves_the_cast_beams_only():
    lidar = SpinningLidar(rings=4, columns=8)
    assert np.allclose(biased_ring_directions(lidar, np.zeros(4)), lidar.directions())
    d = biased_ring_directions(lidar, np.array([0.5, 0.0, 0.0, 0.0])).reshape(4, 8, 3)
    el = np.degrees(np.arcsin(d[:, 0, 2])) - np.degrees(np.arcsin(lidar.directions().reshape(4, 8, 3)[:, 0, 2]))
    assert el == pytest.approx([0.5, 0.0, 0.0, 0.0], abs=1e-9)
    with pytest.raises(ValueError, match="one entry per ring"):
        biased_ring_directions(lidar, np.zeros(3))
    scene = build_scene("outdoor", np.random.default_rng(0))
    with pytest.raises(ValueError, match="measured_directions"):
        cast_scan(scene.raycaster, lidar, np.eye(4), lidar.directions(), measured_directions=np.zeros((3, 3)))


@pytest.mark.parametrize("name", ["indoor-varied", "outdoor-varied"])
def test_varied_domains_hold_overlap_in_30_to_90_percent(name):
    cfg = DOMAINS[name]
    assert cfg.overlap_range == (0.3, 0.9) and cfg.strict_overlap and cfg.scene_detail == 1
    for seed in range(4):
        pair = make_pair(name, seed)
        assert pair.meta["overlap_in_range"]
        assert 0.3 <= pair.meta["overlap"] <= 0.9


def test_strict_overlap_flag_is_honest_for_a_narrow_range():
    cfg = shift("object", overlap_range=(0.55, 0.65), strict_overlap=True, max_view_tries=6)
    hits = 0
    for seed in range(6):
        meta = make_pair(cfg, seed).meta
        assert meta["overlap_in_range"] == (0.55 <= meta["overlap"] <= 0.65)
        hits += meta["overlap_in_range"]
    assert hits >= 3


def test_varied_pairs_are_deterministic():
    a, b = make_pair("indoor-varied", 5), make_pair("indoor-varied", 5)
    assert np.array_equal(a.source.numpy(), b.source.numpy())
    assert np.array_equal(a.T_target_source.numpy(), b.T_target_source.numpy())


def test_dropout_removes_returns():
    base = make_pair(shift("object", num_points=None, voxel_size=None), 0)
    dropped = make_pair(shift("object", num_points=None, voxel_size=None, dropout_ratio=0.5), 0)
    ratio = dropped.source.shape[0] / base.source.shape[0]
    assert 0.4 < ratio < 0.6


@pytest.mark.parametrize("knob, value", [("scene_detail", 2), ("dropout_ratio", 0.95), ("depth_quantization", -1.0),
                                         ("lidar_ring_bias_deg", 10.0), ("strict_overlap", "yes")])
def test_new_knobs_are_validated(knob, value):
    with pytest.raises(ValueError, match=knob):
        DomainConfig(name="x", scene="indoor", sensor="pinhole", **{knob: value})
