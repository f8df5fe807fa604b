"""Cost of test-time adaptation relative to plain inference, side by side on the same pairs, and its memory.

    python benchmarks/bench_tta_cost.py                 # reference model, 512 and 2048 points, 5 TTA steps
    python benchmarks/bench_tta_cost.py --calls 1000    # also: resident memory over 1,000 consecutive TTA calls

For each size, every measurement runs in a fresh subprocess. Peak memory is sampled during each measured call by
a background thread reading the resident size every millisecond (``ru_maxrss`` cannot be used: it is the peak of
the whole process lifetime, set by imports, data generation and the warm-up call); the reported figure is the
growth over the resident size just before the *first* call (later calls reuse memory the allocator kept resident,
which would hide their peak). Times are the median over ``--repeats`` further calls. Prints a table of seconds, ratios and MiB.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _memory import PeakSampler, rss_mib  # noqa: E402


def _setup(points: int, steps: int):
    from pcr_tta import ReferenceConfig, ReferenceModel, TTAWrapper
    from pcr_tta.data.synthetic import make_pair, shift

    torch.manual_seed(0)
    pair = make_pair(shift("object", num_points=points), 0)
    model = ReferenceModel(ReferenceConfig(radius=0.03, inlier_threshold=0.02, max_points=points,
                                           max_correspondences=min(1024, points)))
    return TTAWrapper(model, steps=steps, lr=1e-3, optimizer="adam"), pair


def measure(mode: str, points: int, steps: int, repeats: int) -> dict:
    """Run inside a subprocess: time ``mode`` ('plain' or 'tta') and report its peak memory growth."""
    torch.set_num_threads(1)
    wrapper, pair = _setup(points, steps)
    call = wrapper.register if mode == "plain" else wrapper
    # Memory from the first call: later calls reuse memory the allocator kept resident, which hides their peak.
    before = rss_mib()
    with PeakSampler() as sampler:
        call(pair)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call(pair)
        times.append(time.perf_counter() - t0)
    return {"seconds": statistics.median(times), "peak_growth_mib": max(0.0, sampler.peak - before),
            "n_src": int(pair.source.shape[0])}


def memory_over_calls(calls: int) -> list[tuple[int, float]]:
    torch.set_num_threads(1)
    wrapper, pair = _setup(128, 1)
    marks = []
    for i in range(1, calls + 1):
        wrapper(pair)
        if i in (1, 10, 100) or i % max(1, calls // 5) == 0:
            marks.append((i, rss_mib()))
    return marks


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--points", type=int, nargs="+", default=[512, 2048])
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--calls", type=int, default=0, help="also track resident memory over this many TTA calls")
    p.add_argument("--_child", nargs=4, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._child:
        mode, points, steps, repeats = args._child
        print(json.dumps(measure(mode, int(points), int(steps), int(repeats))))
        return
    print(f"reference model, {args.steps} TTA steps (Adam), 1 thread, median of {args.repeats}; torch {torch.__version__}")
    header = f"{'points':>7} {'plain s':>9} {'TTA s':>9} {'TTA/plain':>10} {'plain MiB':>10} {'TTA MiB':>9} {'MiB ratio':>10}"
    print(header)
    print("-" * len(header))
    for n in args.points:
        res = {}
        for mode in ("plain", "tta"):
            out = subprocess.run(
                [sys.executable, __file__, "--_child", mode, str(n), str(args.steps), str(args.repeats)],
                check=True, capture_output=True, text=True,
            )
            res[mode] = json.loads(out.stdout.strip().splitlines()[-1])
        pl, tt = res["plain"], res["tta"]
        mem_ratio = tt["peak_growth_mib"] / pl["peak_growth_mib"] if pl["peak_growth_mib"] > 0 else float("nan")
        print(f"{pl['n_src']:>7d} {pl['seconds']:>9.3f} {tt['seconds']:>9.3f} {tt['seconds'] / pl['seconds']:>10.1f} "
              f"{pl['peak_growth_mib']:>10.1f} {tt['peak_growth_mib']:>9.1f} {mem_ratio:>10.1f}")
    if args.calls:
        print(f"\nresident memory over {args.calls} consecutive TTA calls (128 points, 1 step):")
        for i, mib in memory_over_calls(args.calls):
            print(f"  after call {i:>5d}: {mib:8.1f} MiB")


if __name__ == "__main__":
    main()
