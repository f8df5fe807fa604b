"""Specification of multiway registration: synthetic trajectories, the pose graph and the trajectory error.

The pose-graph tests register with callables that return the ground truth (optionally perturbed on chosen edges),
so they check the graph, not a registration method; the CLI test runs a real (cheap) method.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from pcr_tta import cli
from pcr_tta.data.synthetic import measure_overlap
from pcr_tta.multiway import (
    MultiwayResult,
    Trajectory,
    absolute_trajectory_error,
    multiway_register,
    synthetic_trajectory,
)
from pcr_tta.types import RegistrationResult

F = 6


@pytest.fixture(scope="module")
def trajectory() -> Trajectory:
    return synthetic_trajectory("indoor-varied", F, seed=0)


def motion(deg: float, t: tuple[float, float, float], axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
           ) -> torch.Tensor:
    """``(4, 4)`` float64 rigid motion: ``deg`` degrees about ``axis``, then translation ``t`` (metres)."""
    ax = torch.tensor(axis, dtype=torch.float64)
    ax = ax / ax.norm()
    a = math.radians(deg)
    K = torch.tensor([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.eye(3, dtype=torch.float64) + math.sin(a) * K + (1 - math.cos(a)) * K @ K
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def result_of(T: torch.Tensor) -> RegistrationResult:
    return RegistrationResult(T, torch.zeros(0, 2, dtype=torch.long), torch.zeros(0))


def ground_truth(trajectory: Trajectory, perturb: dict | None = None):
    """A ``register`` callable returning the ground truth, ``perturb[(i, j)] @ T_gt`` on the perturbed edges; it
    records the pairs it was given in ``.pairs``."""
    perturb = perturb or {}

    def register(pair):
        register.pairs.append(pair)
        i, j = pair.meta["source_index"], pair.meta["target_index"]
        T = trajectory.T_target_source(i, j)
        return result_of(perturb[(i, j)] @ T if (i, j) in perturb else T)

    register.pairs = []
    return register


def relative_to_first(T: torch.Tensor) -> torch.Tensor:
    return torch.linalg.inv(T[0]) @ T


# ------------------------------------------------------------------------------------------------ trajectories


class TestSyntheticTrajectory:
    def test_shapes_dtypes_and_metadata(self, trajectory):
        assert len(trajectory) == F and trajectory.domain == "indoor-varied" and trajectory.seed == 0
        for cloud in trajectory.fragments:
            assert cloud.dtype == torch.float32 and cloud.dim() == 2 and cloud.shape[1] == 3
            assert cloud.shape[0] >= 500 and bool(torch.isfinite(cloud).all())  # the domain's min_points
        T = trajectory.T_world_fragment
        assert T.shape == (F, 4, 4) and T.dtype == torch.float64
        R = T[:, :3, :3]
        assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(F, 3, 3), atol=1e-9)
        assert trajectory.overlap.shape == (F, F) and torch.all(trajectory.overlap.diagonal() == 1)

    def test_deterministic_for_a_seed(self, trajectory):
        again = synthetic_trajectory("indoor-varied", F, seed=0)
        assert all(torch.equal(a, b) for a, b in zip(trajectory.fragments, again.fragments))
        assert torch.equal(trajectory.T_world_fragment, again.T_world_fragment)
        other = synthetic_trajectory("indoor-varied", F, seed=1)
        assert not torch.equal(trajectory.T_world_fragment, other.T_world_fragment)

    def test_consecutive_fragments_overlap_and_some_others_too(self, trajectory):
        O = trajectory.overlap
        consecutive = torch.stack([O[k + 1, k] for k in range(F - 1)])
        assert bool(((consecutive >= 0.4) & (consecutive <= 0.85)).all()), consecutive
        both_ways = torch.minimum(O, O.T)
        loops = [(i, j) for i in range(F) for j in range(i + 2, F) if both_ways[i, j] > 0.2]
        assert len(loops) >= 2, loops

    def test_ground_truth_makes_overlapping_fragments_coincide(self, trajectory):
        axes = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]
        nudges = [motion(3.0, (0.0, 0.0, 0.0), axis=a) for a in axes] + [motion(0.0, tuple(0.05 * v for v in a))
                                                                          for a in axes]
        for k in range(F - 1):
            src, tgt = trajectory.fragments[k + 1].numpy(), trajectory.fragments[k].numpy()
            T = trajectory.T_target_source(k + 1, k).numpy()
            stored = measure_overlap(src, tgt, T, trajectory.overlap_radius)
            assert stored == pytest.approx(float(trajectory.overlap[k + 1, k]), abs=1e-6)
            # Within 3 cm (0.6 voxel), the ground truth lines up more points than 3 degrees or 5 cm off it does.
            right = measure_overlap(src, tgt, T, 0.03)
            assert right >= 0.4
            assert all(measure_overlap(src, tgt, N.numpy() @ T, 0.03) < right for N in nudges)
        pair = trajectory.pair(1, 3)
        assert pair.source is trajectory.fragments[1] and pair.target is trajectory.fragments[3]
        W = trajectory.T_world_fragment
        assert torch.allclose(W[3] @ pair.T_target_source, W[1], atol=1e-12)

    @pytest.mark.parametrize("domain", ["outdoor-varied", "object"])
    def test_other_scene_kinds(self, domain):
        t = synthetic_trajectory(domain, 3, seed=0)
        assert len(t.fragments) == 3 and t.T_world_fragment.shape == (3, 4, 4)
        assert all(float(t.overlap[k + 1, k]) >= 0.4 for k in range(2))

    @pytest.mark.parametrize("kwargs, message", [
        (dict(fragments=1), "fragments must be an integer >= 2"),
        (dict(seed=-1), "seed must be a non-negative integer"),
        (dict(orbit_step_deg=0.0), "orbit_step_deg"),
        (dict(overlap_range=(0.9, 0.1)), "overlap_range"),
        (dict(domain="no-such-domain"), "unknown synthetic domain"),
        (dict(domain="outdoor-varied", fragments=30), "does not fit"),
    ])
    def test_bad_arguments(self, kwargs, message):
        with pytest.raises(ValueError, match=message):
            synthetic_trajectory(**{"domain": "indoor-varied", "fragments": 3, **kwargs})


# ------------------------------------------------------------------------------------------------ pose graph


class TestMultiwayRegister:
    def test_ground_truth_edges_give_zero_trajectory_error(self, trajectory):
        register = ground_truth(trajectory)
        result = multiway_register(trajectory.fragments, register)
        assert isinstance(result, MultiwayResult)
        assert result.T_world_fragment.shape == (F, 4, 4) and result.T_world_fragment.dtype == torch.float64
        assert torch.allclose(result.T_world_fragment[0], torch.eye(4, dtype=torch.float64), atol=1e-12)
        for poses in (result.T_world_fragment, result.T_world_fragment_odometry):
            ate = absolute_trajectory_error(poses, trajectory.T_world_fragment)
            assert ate.translation_rmse < 1e-6 and ate.rotation_mean_deg < 1e-4
        # Every pair once, odometry first; edges are (source i, target j) with i < j; no ground truth is passed.
        assert len(result.edges) == F * (F - 1) // 2
        assert [(e.source, e.target) for e in result.edges[: F - 1]] == [(k, k + 1) for k in range(F - 1)]
        for pair, edge in zip(register.pairs, result.edges):
            assert pair.T_target_source is None
            assert torch.equal(pair.source, trajectory.fragments[edge.source])
            assert torch.equal(pair.target, trajectory.fragments[edge.target])
            assert torch.allclose(edge.T_target_source, trajectory.T_target_source(edge.source, edge.target))
        assert {e.status for e in result.edges[F - 1:]} <= {"kept", "rejected"} and result.pruned == []
        assert all(e.confidence > 0.9 for e in result.edges if e.status in ("odometry", "kept"))
        assert result.loop_closures and result.seconds >= result.optimization_seconds >= 0

    def test_a_wrong_loop_closure_is_pruned(self, trajectory):
        register = ground_truth(trajectory, {(1, 3): motion(10.0, (0.2, 0.0, 0.0))})
        result = multiway_register(trajectory.fragments, register, min_overlap=0.0)
        edge = next(e for e in result.edges if (e.source, e.target) == (1, 3))
        assert edge.status == "pruned" and (1, 3) in result.pruned and (1, 3) not in result.loop_closures
        ate = absolute_trajectory_error(result.T_world_fragment, trajectory.T_world_fragment)
        assert ate.translation_rmse < 1e-3  # the bad loop did not pull the trajectory

    def test_loop_closures_reduce_the_error_of_noisy_odometry(self, trajectory):
        register = ground_truth(trajectory, {(2, 3): motion(2.0, (0.05, 0.0, 0.0), axis=(0.3, 0.2, 1.0))})
        edges = [(k, k + 1) for k in range(F - 1)] + [(1, 3), (2, 4), (0, 2), (3, 5), (1, 4)]
        result = multiway_register(trajectory.fragments, register, edges=edges, min_overlap=0.0)
        odometry = absolute_trajectory_error(result.T_world_fragment_odometry, trajectory.T_world_fragment)
        optimised = absolute_trajectory_error(result.T_world_fragment, trajectory.T_world_fragment)
        assert odometry.translation_rmse > 0.03
        assert optimised.translation_rmse < 0.6 * odometry.translation_rmse
        assert optimised.rotation_mean_deg < odometry.rotation_mean_deg

    def test_odometry_is_the_chained_pairwise_estimates(self, trajectory):
        register = ground_truth(trajectory, {(k, k + 1): motion(1.0, (0.02, 0.0, 0.0)) for k in range(F - 1)})
        result = multiway_register(trajectory.fragments, register, edges="consecutive")
        assert len(register.pairs) == F - 1
        chained = [torch.eye(4, dtype=torch.float64)]
        for e in result.edges:
            chained.append(chained[-1] @ torch.linalg.inv(e.T_target_source))
        assert torch.allclose(result.T_world_fragment_odometry, torch.stack(chained), atol=1e-12)
        # A chain has no redundancy: optimising it changes nothing.
        assert torch.allclose(result.T_world_fragment, result.T_world_fragment_odometry, atol=1e-6)

    def test_loop_gap_limits_the_candidates(self, trajectory):
        register = ground_truth(trajectory)
        multiway_register(trajectory.fragments, register, max_loop_gap=2)
        pairs = [(p.meta["source_index"], p.meta["target_index"]) for p in register.pairs]
        assert pairs == [(k, k + 1) for k in range(F - 1)] + [(k, k + 2) for k in range(F - 2)]

    def test_numpy_fragments_are_accepted(self, trajectory):
        clouds = [c.numpy() for c in trajectory.fragments[:3]]
        result = multiway_register(clouds, ground_truth(trajectory), edges="consecutive")
        assert result.T_world_fragment.shape == (3, 4, 4)

    def test_a_failing_loop_closure_is_recorded_and_skipped(self, trajectory):
        truth = ground_truth(trajectory)

        def register(pair):
            if pair.meta["edge_kind"] == "loop" and pair.meta["source_index"] == 0:
                raise RuntimeError("solver diverged")
            if (pair.meta["source_index"], pair.meta["target_index"]) == (1, 3):
                return result_of(torch.full((4, 4), float("nan"), dtype=torch.float64))
            return truth(pair)

        result = multiway_register(trajectory.fragments, register)
        failed = {(e.source, e.target): e.error for e in result.edges if e.status == "failed"}
        assert set(failed) == {(0, j) for j in range(2, F)} | {(1, 3)}
        assert "solver diverged" in failed[(0, 2)] and "NaN" in failed[(1, 3)]
        assert absolute_trajectory_error(result.T_world_fragment, trajectory.T_world_fragment).translation_rmse < 1e-6

    def test_a_failing_odometry_edge_raises(self, trajectory):
        def register(pair):
            raise ValueError("too few points")

        with pytest.raises(RuntimeError, match=r"odometry edge \(0, 1\) failed: ValueError: too few points"):
            multiway_register(trajectory.fragments[:3], register)
        with pytest.raises(RuntimeError, match="must return a RegistrationResult"):
            multiway_register(trajectory.fragments[:3], lambda pair: torch.eye(4))

    @pytest.mark.parametrize("change, error, message", [
        (dict(fragments="one"), ValueError, "at least 2 point clouds"),
        (dict(fragments="shape"), ValueError, r"fragments\[1\] must have shape \(N, 3\)"),
        (dict(fragments="nan"), ValueError, r"fragments\[0\] contains NaN"),
        (dict(fragments="tensor"), TypeError, "must be a list of"),
        (dict(edges=[(0, 1), (1, 2), (0, 7)]), ValueError, r"edge \(0, 7\) is out of range"),
        (dict(edges=[(0, 1), (1, 2), (1, 1)]), ValueError, "joins a fragment to itself"),
        (dict(edges=[(0, 1), (1, 2), (2, 1)]), ValueError, "given twice"),
        (dict(edges=[(0, 1), (0, 2)]), ValueError, r"every consecutive pair .* missing \[\(1, 2\)\]"),
        (dict(edges=[(0, 1, 2)]), ValueError, r"\(i, j\) pairs"),
        (dict(edges="everything"), ValueError, "edges must be one of"),
        (dict(voxel_size=0.0), ValueError, "voxel_size"),
        (dict(min_overlap=1.5), ValueError, "min_overlap"),
        (dict(max_loop_gap=1), ValueError, "max_loop_gap"),
        (dict(edge_prune_threshold=float("nan")), ValueError, "edge_prune_threshold"),
        (dict(register=None), TypeError, "register must be a callable"),
    ])
    def test_bad_input_is_refused_before_any_registration(self, trajectory, change, error, message):
        register = ground_truth(trajectory)
        clouds = list(trajectory.fragments[:3])
        kind = change.pop("fragments", None)
        if kind == "one":
            clouds = clouds[:1]
        elif kind == "shape":
            clouds[1] = clouds[1][:, :2]
        elif kind == "nan":
            clouds[0] = clouds[0].clone()
            clouds[0][5, 1] = float("nan")
        elif kind == "tensor":
            clouds = torch.stack([c[:100] for c in clouds])
        kwargs = {"register": register, **change}
        with pytest.raises(error, match=message):
            multiway_register(clouds, kwargs.pop("register"), **kwargs)
        assert register.pairs == []


# ------------------------------------------------------------------------------------------------ trajectory error


class TestAbsoluteTrajectoryError:
    def test_zero_for_the_same_trajectory_in_another_world_frame(self, trajectory):
        gt = trajectory.T_world_fragment
        moved = motion(70.0, (3.0, -2.0, 0.5), axis=(1.0, 2.0, 0.5)) @ gt
        for align in ("first", "umeyama"):
            ate = absolute_trajectory_error(moved, gt, align=align)
            assert ate.translation_rmse < 1e-9 and ate.rotation_mean_deg < 1e-5 and ate.align == align
        assert absolute_trajectory_error(relative_to_first(gt).numpy(), gt).translation_rmse < 1e-9

    def test_first_pose_alignment_measures_drift_from_fragment_0(self, trajectory):
        gt = trajectory.T_world_fragment
        est = gt.clone()
        est[2] = motion(0.0, (0.1, 0.0, 0.0)) @ est[2]  # fragment 2 is 10 cm off, the others exact
        ate = absolute_trajectory_error(est, gt)
        assert torch.allclose(ate.translation_errors, torch.tensor([0, 0, 0.1, 0, 0, 0], dtype=torch.float64))
        assert ate.translation_rmse == pytest.approx(0.1 / math.sqrt(F))
        assert ate.rotation_mean_deg == pytest.approx(0.0, abs=1e-5)
        est[0] = motion(5.0, (0.0, 0.0, 0.0)) @ est[0]  # a wrong first pose moves every other fragment
        assert absolute_trajectory_error(est, gt).rotation_errors[1:].min() == pytest.approx(5.0, abs=1e-6)

    def test_umeyama_fits_positions_at_least_as_well_as_the_first_pose(self, trajectory):
        gt = trajectory.T_world_fragment
        g = torch.Generator().manual_seed(0)
        noise = [motion(3.0 * float(torch.rand(1, generator=g)), tuple((0.05 * torch.randn(3, generator=g)).tolist()))
                 for _ in range(F)]
        est = torch.stack([N @ T for N, T in zip(noise, gt)])
        first, umeyama = (absolute_trajectory_error(est, gt, align=a) for a in ("first", "umeyama"))
        assert umeyama.translation_rmse <= first.translation_rmse + 1e-12

    @pytest.mark.parametrize("est, gt, align, error, message", [
        ("short", "gt", "first", ValueError, "T_est has 5 poses but T_gt has 6"),
        ("flat", "gt", "first", ValueError, r"must have shape \(F, 4, 4\)"),
        ("nan", "gt", "first", ValueError, r"T_est\[1\] contains NaN"),
        ("scaled", "gt", "first", ValueError, r"T_est\[1\] is not a rigid transform"),
        ("gt", "list", "first", TypeError, "T_gt must be a"),
        ("gt", "gt", "best", ValueError, "align must be"),
        ("two", "two", "umeyama", ValueError, "at least 3 poses"),
    ])
    def test_bad_input(self, trajectory, est, gt, align, error, message):
        T = trajectory.T_world_fragment
        nan, scaled = T.clone(), T.clone()
        nan[1, 0, 0] = float("nan")
        scaled[1, :3, :3] *= 1.1
        poses = {"gt": T, "short": T[:5], "flat": T.reshape(F, 16), "nan": nan, "scaled": scaled,
                 "list": T.tolist(), "two": T[:2]}
        with pytest.raises(error, match=message):
            absolute_trajectory_error(poses[est], poses[gt], align=align)


# ------------------------------------------------------------------------------------------------ CLI


class TestCLI:
    def test_synthetic_trajectory(self, tmp_path, capsys):
        out = tmp_path / "poses.json"
        assert cli.main(["multiway", "--synthetic", "3", "--method", "fgr", "--no-progress", "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert "3 fragments (synthetic indoor-varied, seed 0" in printed and "RE (deg)" in printed
        assert "ATE (aligned by fragment 0" in printed and "odometry only RMSE" in printed
        doc = json.loads(out.read_text())
        assert doc["method"] == "fgr" and len(doc["fragments"]) == 3 and len(doc["edges"]) == 3
        assert np.allclose(doc["T_world_fragment"][0], np.eye(4)) and len(doc["T_world_fragment_odometry"]) == 3
        assert set(doc["ate"]) == {"odometry", "optimised"}
        assert doc["edges"][0]["kind"] == "odometry" and "rotation_error" in doc["edges"][0]

    def test_folder_of_files_in_natural_order(self, tmp_path, capsys, trajectory):
        folder = tmp_path / "fragments"
        folder.mkdir()
        for k, name in enumerate(["frag_2.npy", "frag_10.npy", "frag_1.npy"]):
            np.save(folder / name, trajectory.fragments[(1, 2, 0)[k]].numpy())
        out = tmp_path / "poses.json"
        assert cli.main(["multiway", str(folder), "--method", "fgr", "--edges", "consecutive", "--no-progress",
                         "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert "T_world_fragment (optimised" in printed and "ATE" not in printed
        doc = json.loads(out.read_text())
        assert [p.rsplit("/", 1)[-1] for p in doc["fragments"]] == ["frag_1.npy", "frag_2.npy", "frag_10.npy"]
        assert doc["ate"] is None and doc["T_world_fragment_gt"] is None

    @pytest.mark.parametrize("argv, message", [
        (["--synthetic", "3", "x.npy"], "not both"),
        ([], "give either --synthetic FRAGMENTS or a folder"),
        (["--synthetic", "1"], "--synthetic must be >= 2"),
        (["--synthetic", "3", "--domain", "mars"], "unknown --domain 'mars'"),
        (["--synthetic", "3", "--method", "fgr", "--tta"], "classical and has nothing to adapt"),
        (["--synthetic", "3", "--min-overlap", "2"], "--min-overlap must lie in"),
        (["only.npy"], "'only.npy': no such file"),
    ])
    def test_errors_are_one_line(self, argv, message, capsys):
        with pytest.raises(SystemExit) as exc:
            cli.main(["multiway", *argv])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and message in err
