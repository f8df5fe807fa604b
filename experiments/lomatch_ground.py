"""Why the outdoor low-overlap condition fails for every method: the ground plane makes it ambiguous.

    python experiments/lomatch_ground.py --pairs 40 --threads 1

`outdoor-lomatch` pairs are LiDAR scans 20-40 m apart with 10-35 % overlap. On them the shipped outdoor models and
FPFH + RANSAC recover the rotation but return a translation near zero (docs/results.md#outdoor-lomatch). This
script measures, on the condition's own test pairs (seed 2), the geometric consensus each candidate answer has
(the fraction of source points within ``--radius`` of a target point once moved) for the ground truth, the
identity and the ground-truth rotation without translation, with and without the ground (Open3D RANSAC plane fit,
points within ``--ground-distance`` of the plane removed); and it runs FPFH + RANSAC (1M iterations) and
``pointdsc-outdoor-aux`` on the clouds with and without ground, to see whether removing it lifts recall.

Prints one table; nothing is written. Consensus is what RANSAC maximises: where the identity scores as high as the
ground truth, a maximum-consensus answer cannot tell them apart.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from pcr_tta import pretrained
from pcr_tta.data.synthetic import valid_pairs
from pcr_tta.methods import build_method
from pcr_tta.metrics import PRESETS, rotation_error, translation_error
from pcr_tta.types import RegistrationPair


def consensus(src: np.ndarray, tgt_tree: cKDTree, T: np.ndarray, radius: float) -> float:
    """Fraction of ``src`` ``(N, 3)`` within ``radius`` (metres) of the target once moved by ``T`` (4x4)."""
    d, _ = tgt_tree.query(src @ T[:3, :3].T + T[:3, 3])
    return float((d < radius).mean())


def without_ground(points: torch.Tensor, distance: float) -> torch.Tensor:
    """``points`` ``(N, 3)`` minus the inliers of the largest plane (Open3D RANSAC, seeded)."""
    import open3d as o3d

    o3d.utility.random.seed(0)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.double().numpy()))
    _, inliers = pcd.segment_plane(distance_threshold=distance, ransac_n=3, num_iterations=1000)
    keep = np.ones(points.shape[0], dtype=bool)
    keep[inliers] = False
    return points[torch.from_numpy(keep)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=40)
    p.add_argument("--radius", type=float, default=0.6, help="consensus radius, metres (outdoor TE threshold)")
    p.add_argument("--ground-distance", type=float, default=0.3, help="plane inlier distance, metres")
    p.add_argument("--model", default="pointdsc-outdoor-aux")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    thr = PRESETS["outdoor"]
    pairs, _ = valid_pairs("outdoor-lomatch", args.pairs, seed=2)
    methods = {"fpfh-ransac": build_method("fpfh-ransac", preset="outdoor", seed=0),
               args.model: pretrained(args.model).register}
    rows: dict[str, list] = {k: [] for k in ("gt", "identity", "rotation only")}
    rows_ng: dict[str, list] = {k: [] for k in rows}
    ok: dict[str, list[bool]] = {f"{m}{s}": [] for m in methods for s in ("", " (no ground)")}
    n = len(pairs)
    for pair in pairs:
        gt = pair.T_target_source.double()
        rot = gt.clone()
        rot[:3, 3] = 0
        candidates = {"gt": gt, "identity": torch.eye(4, dtype=torch.float64), "rotation only": rot}
        ng = RegistrationPair(without_ground(pair.source, args.ground_distance),
                              without_ground(pair.target, args.ground_distance), pair.T_target_source, dict(pair.meta))
        for table, pr in ((rows, pair), (rows_ng, ng)):
            tree = cKDTree(pr.target.double().numpy())
            src = pr.source.double().numpy()
            for k, T in candidates.items():
                table[k].append(consensus(src, tree, T.numpy(), args.radius))
        for m, fn in methods.items():
            for suffix, pr in (("", pair), (" (no ground)", ng)):
                T = fn(pr.without_ground_truth()).transform.detach().double().cpu()
                ok[m + suffix].append(bool(rotation_error(T, gt) < thr.rotation_deg
                                           and translation_error(T, gt) < thr.translation_m))
    print(f"outdoor-lomatch, seed 2, first {n} pairs; consensus radius {args.radius} m, "
          f"ground: plane inliers within {args.ground_distance} m\n")
    print("| clouds | consensus at GT (median) | at identity | at GT rotation, t = 0 | pairs where identity >= GT |")
    print("|---|---|---|---|---|")
    for label, table in (("as generated", rows), ("ground removed", rows_ng)):
        ties = sum(a >= b for a, b in zip(table["identity"], table["gt"]))
        print(f"| {label} | {statistics.median(table['gt']):.2f} | {statistics.median(table['identity']):.2f} | "
              f"{statistics.median(table['rotation only']):.2f} | {ties} / {n} |")
    print("\n| method | RR % |")
    print("|---|---|")
    for m, v in ok.items():
        print(f"| {m} | {100 * sum(v) / len(v):.1f} ({sum(v)} / {len(v)}) |")
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
