"""Descriptor nearest-neighbour search: the library's ``nearest_neighbors(exact=False)`` against ``torch.cdist`` +
``min`` (what it used before 0.2.0), side by side on the same unit-norm descriptors, interleaved repeats.

    python benchmarks/bench_matching.py                      # 5k and 11k points, C = 32, 2 threads
    python benchmarks/bench_matching.py --points 20000 --threads 1

Prints the median seconds of each and their ratio, and checks that both pick the same neighbours.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from pcr_tta.matching import nearest_neighbors


def cdist_min(query: torch.Tensor, reference: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    return torch.cat([torch.cdist(query[s : s + chunk], reference).min(dim=1).indices
                      for s in range(0, query.shape[0], chunk)])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, nargs="+", default=[5000, 11000])
    p.add_argument("--channels", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    print("| points | cdist + min, s | nearest_neighbors, s | ratio | same neighbours |")
    print("|---|---|---|---|---|")
    for n in args.points:
        a = torch.nn.functional.normalize(torch.randn(n, args.channels, generator=g), dim=1)
        b = torch.nn.functional.normalize(torch.randn(n, args.channels, generator=g), dim=1)
        same = (nearest_neighbors(a, b, exact=False)[0] == cdist_min(a, b)).float().mean().item()
        times: dict[str, list[float]] = {"cdist": [], "ours": []}
        for _ in range(args.repeats):
            for key, fn in (("cdist", lambda: cdist_min(a, b)), ("ours", lambda: nearest_neighbors(a, b, exact=False))):
                t0 = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - t0)
        c, o = statistics.median(times["cdist"]), statistics.median(times["ours"])
        print(f"| {n} | {c:.3f} | {o:.3f} | {c / o:.2f}x | {100 * same:.2f} % |")


if __name__ == "__main__":
    main()
