"""Cost of one meta-auxiliary training step, second order vs first order, side by side.

    python benchmarks/bench_meta_step.py                            # reference + pointdsc, 2k points, 2 scopes
    python benchmarks/bench_meta_step.py --models pointdsc --points 5000

One ``MetaAuxTrainer.meta_step`` on one pair (``inner_steps`` inner steps, all three tasks), for the default scope
(``adapt="auto"``: encoder tail + heads) and the paper's (``adapt="all"``), with ``first_order=True`` and ``False``.
Median of ``--repeats`` steps after one warm-up step, all in one process with ``--threads`` threads. The last column
is the second-order / first-order time ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


def step_seconds(model_name: str, points: int, adapt: str, first_order: bool, inner_steps: int, repeats: int) -> float:
    from bench_tta_cost import _setup

    from pcr_tta import MetaAuxTrainer, TTAWrapper

    model, pair = _setup(model_name, points)
    wrapper = TTAWrapper(model, adapt=adapt, steps=inner_steps, lr=2.5e-5)
    trainer = MetaAuxTrainer(wrapper, inner_steps=inner_steps, first_order=first_order, outer_optimizer="sgd")
    trainer.meta_step([pair])  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        trainer.meta_step([pair])
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=["reference", "pointdsc"])
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--scopes", nargs="+", default=["auto", "all"])
    p.add_argument("--inner-steps", type=int, default=5)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"one meta_step, 1 pair, {args.inner_steps} inner steps, {args.threads} thread(s), median of {args.repeats}")
    print(f"{'model':>10} {'points':>7} {'adapt':>6} {'1st-order s':>12} {'2nd-order s':>12} {'2nd/1st':>8}")
    for name in args.models:
        for scope in args.scopes:
            first = step_seconds(name, args.points, scope, True, args.inner_steps, args.repeats)
            second = step_seconds(name, args.points, scope, False, args.inner_steps, args.repeats)
            print(f"{name:>10} {args.points:>7} {scope:>6} {first:>12.2f} {second:>12.2f} {second / first:>8.2f}",
                  flush=True)


if __name__ == "__main__":
    main()
