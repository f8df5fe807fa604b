"""Where plain inference spends its time: the stages of one ``register`` call, per native backbone.

    python benchmarks/profile_plain.py                          # all backbones at 20k points, 2 threads
    python benchmarks/profile_plain.py --models dhvr --points 5000 --threads 1

Runs one warm-up call, then profiles a second call with ``cProfile`` and prints the cumulative seconds of the
pipeline's stage functions (voxelisation and kernel maps, the FCGF network, feature matching, the rejection head,
the solver), largest first, plus the wall time of the call. Inputs and models as in ``bench_tta_cost.py``.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

#: (file suffix, function name) -> label. Cumulative times overlap where stages nest (the network inside encode).
STAGES = {
    ("data/preprocessing.py", "voxel_downsample"): "preprocess (voxel downsampling)",
    ("backbones/sparse.py", "voxelize"): "encoder voxelisation",
    ("backbones/sparse.py", "_build_map"): "kernel maps (all sparse convs)",
    ("backbones/fcgf.py", "forward_trunk"): "FCGF trunk",
    ("backbones/fcgf.py", "forward_tail"): "FCGF tail",
    ("matching.py", "match_features"): "feature matching",
    ("backbones/pointdsc.py", "features"): "PointDSC SCNonlocal",
    ("backbones/pointdsc.py", "_solve"): "PointDSC seeds + hypotheses",
    ("backbones/dgr.py", "reject"): "DGR inlier network",
    ("backbones/dhvr.py", "sample_triplets"): "DHVR triplet sampling",
    ("backbones/dhvr.py", "hough_vote"): "DHVR Hough voting",
    ("backbones/dhvr.py", "forward"): "DHVR refiner (and other forwards in dhvr.py)",
    ("geometry.py", "weighted_procrustes"): "weighted Procrustes",
    ("_open3d.py", "ransac"): "RANSAC safeguard",
}


def main() -> None:
    from bench_tta_cost import _setup

    from pcr_tta import TTAWrapper

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=["pointdsc", "dgr", "dhvr"])
    p.add_argument("--points", type=int, default=20000)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    for name in args.models:
        model, pair = _setup(name, args.points)
        wrapper = TTAWrapper(model, steps=0)
        wrapper.register(pair)
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        wrapper.register(pair)
        prof.disable()
        wall = time.perf_counter() - t0
        stats = pstats.Stats(prof).stats  # {(file, line, func): (cc, nc, tt, ct, callers)}
        rows: dict[str, float] = {}
        for (file, _, func), (_, _, _, cumulative, _) in stats.items():
            for (suffix, fname), label in STAGES.items():
                if func == fname and file.endswith(suffix):
                    rows[label] = rows.get(label, 0.0) + cumulative
        print(f"\n{name}: one plain register call, {args.points} requested points, {args.threads} thread(s): "
              f"{wall:.2f} s wall (profiled)")
        for label, sec in sorted(rows.items(), key=lambda kv: -kv[1]):
            print(f"  {label:<34} {sec:7.2f} s  {100 * sec / wall:5.1f} %")


if __name__ == "__main__":
    main()
