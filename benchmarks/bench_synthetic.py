"""Throughput of the synthetic pair generator, per domain (pairs per second on one process).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_synthetic.py [--pairs 30] [--domains object indoor-rgbd]
        [--pairs-per-scene 1 8]

Prints a Markdown table: pairs/s, mean points per cloud and mean measured overlap. Seeds are fixed, so reruns
generate the same pairs; the numbers vary only with the machine and its load.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pcr_tta.data import synthetic
from pcr_tta.data.synthetic import DOMAINS, make_pair, shift


def bench(domain: str, pairs: int, pairs_per_scene: int) -> dict[str, float]:
    cfg = shift(domain, pairs_per_scene=pairs_per_scene) if pairs_per_scene != 1 else DOMAINS[domain]
    synthetic._SCENE_CACHE.clear()
    make_pair(cfg, 10_000)  # warm-up: imports, Embree initialisation, cached ray directions
    points, overlaps = [], []
    start = time.perf_counter()
    for seed in range(pairs):
        p = make_pair(cfg, seed)
        points.append((p.source.shape[0] + p.target.shape[0]) / 2)
        overlaps.append(p.meta["overlap"])
    elapsed = time.perf_counter() - start
    return {"pairs_per_s": pairs / elapsed, "ms_per_pair": 1000 * elapsed / pairs, "points": float(np.mean(points)),
            "overlap": float(np.mean(overlaps)), "overlap_p10": float(np.percentile(overlaps, 10)),
            "overlap_p90": float(np.percentile(overlaps, 90))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=30, help="pairs generated per domain")
    parser.add_argument("--domains", nargs="*", default=sorted(DOMAINS), help="domain names (default: all)")
    parser.add_argument("--pairs-per-scene", nargs="*", type=int, default=[1], help="scene reuse settings to time")
    args = parser.parse_args()
    print("| domain | pairs/scene | pairs/s | ms/pair | points/cloud | overlap mean (p10-p90) |")
    print("|---|---|---|---|---|---|")
    for name in args.domains:
        for k in args.pairs_per_scene:
            r = bench(name, args.pairs, k)
            print(f"| {name} | {k} | {r['pairs_per_s']:.1f} | {r['ms_per_pair']:.1f} | {r['points']:.0f} | "
                  f"{r['overlap']:.2f} ({r['overlap_p10']:.2f}-{r['overlap_p90']:.2f}) |", flush=True)


if __name__ == "__main__":
    main()
