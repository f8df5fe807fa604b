"""Time per pair of each shipped model (plain inference) against FPFH + RANSAC (1M iterations), side by side.

    python benchmarks/bench_vs_ransac.py                           # both models, 20 test pairs each, 1 thread
    python benchmarks/bench_vs_ransac.py --models pointdsc-outdoor --pairs 40 --threads 1

Issue 8's time bar: the model's plain inference at most 1/5 of RANSAC's time per pair. Both methods get the same
thread budget, ``--threads`` (default 1) for torch and for Open3D's TBB pool, and run on the same held-out test
pairs (seed 2 of the model's training domain), one after the other on each pair, so load changes hit both alike.
With one thread RANSAC is seeded per pair (repeatable). A seeded Open3D call runs single-threaded (its threads
share one RNG, :mod:`pcr_tta.baselines`), so with ``--threads`` above 1 RANSAC runs unseeded on that many Open3D
threads: its recall on these pairs may then vary between runs. (Before 2026-12-22 the script seeded RANSAC at
every thread count, so its 2-thread runs gave the model two threads and RANSAC one.) Prints the mean and median seconds per pair, the ratio of the means, and the recall of
both on these pairs (a sanity check; the recall bar is measured on 200+ pairs by ``experiments/results.py``).
Run it on an otherwise idle machine: other jobs slow the two methods differently.

``--malloc`` (default ``tuned``): ``tuned`` applies :func:`pcr_tta.tune_malloc` first, as the command line does;
``default`` keeps glibc's allocator settings; ``both`` runs each model twice, in two fresh subprocesses one after
the other (default, then tuned), and prints both rows, so the allocator's effect is read side by side.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

HEADER = ("| model | malloc | points / cloud (median) | model s/pair mean (median) | RANSAC s/pair mean (median) | "
          "ratio of means | bar ≤ 0.20 | RR model / RANSAC on these pairs |\n|---|---|---|---|---|---|---|---|")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["pointdsc-indoor", "pointdsc-outdoor"])
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--malloc", choices=("tuned", "default", "both"), default="tuned")
    p.add_argument("--_rows", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.malloc == "both":
        print(f"{args.threads} thread(s) each, {args.pairs} test pairs per model (seed {args.seed}), "
              f"{os.cpu_count()} cores; each row a fresh subprocess")
        print(HEADER)
        for name in args.models:
            for malloc in ("default", "tuned"):
                subprocess.run([sys.executable, __file__, "--models", name, "--pairs", str(args.pairs), "--threads",
                                str(args.threads), "--seed", str(args.seed), "--malloc", malloc, "--_rows"],
                               check=True)
        return
    os.environ["OMP_NUM_THREADS"] = str(args.threads)

    import torch

    import pcr_tta
    from pcr_tta import pretrained
    from pcr_tta.data.synthetic import valid_pairs
    from pcr_tta.methods import build_method
    from pcr_tta.metrics import PRESETS, registration_success

    torch.set_num_threads(args.threads)
    if args.malloc == "tuned" and not pcr_tta.tune_malloc():
        raise SystemExit("--malloc tuned: pcr_tta.tune_malloc() did not apply (not glibc, or MALLOC_* set)")
    import open3d as o3d

    o3d.utility.set_max_threads(args.threads)  # Open3D parallelises with TBB
    if not args._rows:
        print(f"{args.threads} thread(s) each, {args.pairs} test pairs per model (seed {args.seed}), "
              f"{os.cpu_count()} cores")
        print(HEADER)
    for name in args.models:
        wrapper = pretrained(name, steps=0)
        preset = wrapper.recipe.domain.thresholds
        thr = PRESETS[preset]
        ransac = build_method("fpfh-ransac", preset=preset, seed=0 if args.threads == 1 else None)
        pairs, _ = valid_pairs(wrapper.recipe.domain.config(), args.pairs, args.seed)
        wrapper.register(pairs[0])  # warm-up (allocator, kernel maps), not timed
        times: dict[str, list[float]] = {"model": [], "ransac": []}
        ok = {"model": 0, "ransac": 0}
        for pair in pairs:
            blind = pair.without_ground_truth()
            for key, fn in (("model", wrapper.register), ("ransac", ransac)):
                t0 = time.perf_counter()
                T = fn(blind).transform
                times[key].append(time.perf_counter() - t0)
                ok[key] += bool(registration_success(T.detach().double(), pair.T_target_source.double(), thr))
        m, r = statistics.mean(times["model"]), statistics.mean(times["ransac"])
        pts = statistics.median(p.source.shape[0] for p in pairs)
        print(f"| {name} | {args.malloc} | {pts:.0f} | {m:.3f} ({statistics.median(times['model']):.3f}) | "
              f"{r:.3f} ({statistics.median(times['ransac']):.3f}) | {m / r:.3f} | "
              f"{'met' if m / r <= 0.2 else 'not met'} | {ok['model']}/{len(pairs)} / {ok['ransac']}/{len(pairs)} |")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
