"""Descriptor nearest-neighbour search: the library's ``nearest_neighbors(exact=False)`` against ``torch.cdist`` +
``min`` (what it used before 0.2.0) and against the same blocked matrix product reduced by one ``argmax`` per row
(what it used until the two-stage argmax), side by side on the same unit-norm descriptors, interleaved repeats;
then both directions (DHVR's bidirectional matching): two one-way searches against
``bidirectional_nearest_neighbors`` (one pass).

    python benchmarks/bench_matching.py                      # 5k and 11k points, C = 32, 2 threads
    python benchmarks/bench_matching.py --points 20000 --threads 1

Prints the median seconds of each, the ratios to the library's, and checks that all pick the same neighbours.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from pcr_tta.matching import bidirectional_nearest_neighbors, nearest_neighbors


def cdist_min(query: torch.Tensor, reference: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    return torch.cat([torch.cdist(query[s : s + chunk], reference).min(dim=1).indices
                      for s in range(0, query.shape[0], chunk)])


def addmm_argmax(query: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    rows = max(32, min(4096, (1 << 20) // reference.shape[0]))
    neg_half_r2 = (-0.5 * (reference * reference).sum(1)).unsqueeze(0)
    reference_t = reference.T.contiguous()
    return torch.cat([torch.addmm(neg_half_r2, query[s : s + rows], reference_t).argmax(dim=1)
                      for s in range(0, query.shape[0], rows)])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, nargs="+", default=[5000, 9000, 11000])
    p.add_argument("--channels", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    print("| points | cdist + min, s | addmm + argmax, s | nearest_neighbors, s | cdist / ours | argmax / ours "
          "| same neighbours |")
    print("|---|---|---|---|---|---|---|")
    for n in args.points:
        a = torch.nn.functional.normalize(torch.randn(n, args.channels, generator=g), dim=1)
        b = torch.nn.functional.normalize(torch.randn(n, args.channels, generator=g), dim=1)
        ours = nearest_neighbors(a, b, exact=False)[0]
        same = min((ours == cdist_min(a, b)).float().mean().item(), (ours == addmm_argmax(a, b)).float().mean().item())
        fns = {"cdist": lambda: cdist_min(a, b), "argmax": lambda: addmm_argmax(a, b),
               "ours": lambda: nearest_neighbors(a, b, exact=False)}
        times: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(args.repeats):
            for key, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - t0)
        c, x, o = (statistics.median(times[k]) for k in ("cdist", "argmax", "ours"))
        print(f"| {n} | {c:.3f} | {x:.3f} | {o:.3f} | {c / o:.2f}x | {x / o:.2f}x | {100 * same:.2f} % |")
    print()
    print("| points | two one-way searches, s | bidirectional_nearest_neighbors, s | ratio | same neighbours |")
    print("|---|---|---|---|---|")
    for n in args.points:
        a = torch.nn.functional.normalize(torch.randn(n, args.channels, generator=g), dim=1)
        b = torch.nn.functional.normalize(torch.randn(n - n // 10, args.channels, generator=g), dim=1)
        fns = {"two": lambda: (nearest_neighbors(a, b, exact=False)[0], nearest_neighbors(b, a, exact=False)[0]),
               "one": lambda: bidirectional_nearest_neighbors(a, b)[::2]}
        (i1, j1), (i2, j2) = fns["two"](), fns["one"]()
        same = torch.cat([i1 == i2, j1 == j2]).float().mean().item()
        times = {k: [] for k in fns}
        for _ in range(args.repeats):
            for key, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - t0)
        two, one = statistics.median(times["two"]), statistics.median(times["one"])
        print(f"| {n} / {b.shape[0]} | {two:.3f} | {one:.3f} | {two / one:.2f}x | {100 * same:.2f} % |")

if __name__ == "__main__":
    main()
