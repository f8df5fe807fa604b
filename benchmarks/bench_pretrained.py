"""Encode / plain / TTA time and peak memory of each shipped model (``pcr_tta.pretrained``) at 5k and 20k points.

    python benchmarks/bench_pretrained.py                              # both models, 5k and 20k points
    python benchmarks/bench_pretrained.py --models pointdsc-indoor --points 5000 --threads 1

Input: the indoor scene of ``benchmarks/bench_backbones.py`` scaled so that about ``--points`` points per cloud
survive the model's own voxel size (5 cm indoor, 30 cm outdoor: the outdoor input is the same scene scaled 6x).
Rows, each in a fresh subprocess with ``--threads`` threads:

* ``encode`` — the FCGF encoder on the voxelised source cloud (``model.encode``, no gradient);
* ``plain``  — ``wrapper.register(pair)``: voxelise, encode both clouds, match, PointDSC, SVD;
* ``tta``    — ``wrapper(pair)`` with the model's shipped test-time settings (the ones it was meta-trained with).

Seconds: median of ``--repeats`` calls after one warm-up call; ``x plain`` divides by the ``plain`` row of the same
model and size. ``x own reg`` divides a TTA call by its own registration phase (``diagnostics.phases["register"]``,
one plain inference inside the same call), which is immune to the machine's load changing between subprocesses.
Peak: growth of the resident set during the first call (``benchmarks/_memory.py``). That is what the process
costs, but glibc's allocator keeps freed heap blocks (its mmap threshold rises to 32 MiB after the first large
free), so it also counts memory that is free but not returned. ``--live-peak`` adds a ``live MiB`` column from a
second subprocess per row whose allocator returns every block of 64 KiB or more at once
(``mallopt(M_MMAP_THRESHOLD)``): the resident set then follows the live tensors. Linux/glibc only.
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

ROWS = ("encode", "plain", "tta")


def _input(wrapper, points: int):
    from bench_backbones import VOXEL, make_input

    from pcr_tta.types import RegistrationPair

    pair = make_input(points)
    s = wrapper.model.voxel_size / VOXEL
    T = pair.T_target_source.clone()
    T[:3, 3] *= s
    return RegistrationPair(pair.source * s, pair.target * s, T, dict(pair.meta))


def measure(name: str, row: str, points: int, repeats: int, threads: int) -> dict:
    from pcr_tta import pretrained

    torch.set_num_threads(threads)
    wrapper = pretrained(name)
    pair = _input(wrapper, points)
    model = wrapper.model
    src = model.preprocess(pair.source)
    if row == "encode":
        def call():
            with torch.no_grad():
                return model.encode(src)
    elif row == "plain":
        def call():
            return wrapper.register(pair)
    else:
        def call():
            return wrapper(pair)
    before = rss_mib()
    with PeakSampler() as sampler:
        out = call()
    if repeats == 0:  # a live-peak child: only the first call's peak is wanted
        return {"peak_growth_mib": max(0.0, sampler.peak - before)}
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - t0)
    result = {"seconds": statistics.median(times), "peak_growth_mib": max(0.0, sampler.peak - before),
              "n_src": int(src.shape[0]), "n_tgt": int(model.preprocess(pair.target).shape[0])}
    diag = getattr(out, "extras", {}).get("tta") if row == "tta" else None
    if diag is not None:
        result["own_register"] = diag.phases.get("register")
    return result


def main() -> None:
    from pcr_tta.zoo import available

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=None, help="shipped model names (default: all)")
    p.add_argument("--points", type=int, nargs="+", default=[5000, 20000])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--live-peak", action="store_true",
                   help="also measure each first call's peak with an allocator that returns large blocks at once")
    p.add_argument("--_child", help=argparse.SUPPRESS)
    p.add_argument("--_mmap", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._child:
        if args._mmap:
            import ctypes

            M_MMAP_THRESHOLD = -3  # glibc's malloc.h
            if ctypes.CDLL("libc.so.6").mallopt(M_MMAP_THRESHOLD, 1 << 16) != 1:
                raise SystemExit("mallopt(M_MMAP_THRESHOLD) failed (not glibc?)")
        name, row, points = json.loads(args._child)
        print(json.dumps(measure(name, row, points, 0 if args._mmap else args.repeats, args.threads)))
        return
    names = args.models or available()
    print(f"torch {torch.__version__}, {args.threads} thread(s), median of {args.repeats} calls after one warm-up")
    print(f"{'model':<18} {'points':>6} {'src/tgt':>11} {'row':<7} {'seconds':>8} {'x plain':>8} {'x own reg':>9} "
          f"{'peak MiB':>9}" + (f" {'live MiB':>9}" if args.live_peak else ""))
    for name in names:
        for points in args.points:
            plain = None
            for row in ROWS:
                cmd = [sys.executable, __file__, "--_child", json.dumps([name, row, points]),
                       "--repeats", str(args.repeats), "--threads", str(args.threads)]
                r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
                live = ""
                if args.live_peak:
                    out = subprocess.run([*cmd, "--_mmap"], check=True, capture_output=True, text=True).stdout
                    live = f" {json.loads(out.splitlines()[-1])['peak_growth_mib']:>9.0f}"
                if row == "plain":
                    plain = r["seconds"]
                ratio = f"{r['seconds'] / plain:.2f}" if plain and row != "encode" else "-"
                own = f"{r['seconds'] / r['own_register']:.2f}" if r.get("own_register") else "-"
                print(f"{name:<18} {points:>6} {r['n_src']:>5}/{r['n_tgt']:<5} {row:<7} {r['seconds']:>8.3f} "
                      f"{ratio:>8} {own:>9} {r['peak_growth_mib']:>9.0f}{live}", flush=True)


if __name__ == "__main__":
    main()
