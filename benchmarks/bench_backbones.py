"""Cost of test-time adaptation on the native backbones (PointDSC, DGR, DHVR with a full-size FCGF encoder).

    python benchmarks/bench_backbones.py                                  # all backbones, ~5k and ~20k points
    python benchmarks/bench_backbones.py --points 5000 --backbones dgr    # a quick run

Every backbone uses the default :class:`~pcr_tta.backbones.FCGFConfig` (3DMatch widths, 32-dim output; untrained
weights, which is fine for timing) at 5 cm voxels. Input: a ``make_pair("indoor-rgbd", seed)`` scene rendered at
320x240 without voxelisation, then scaled (source, target and the translation of ``T_target_source`` alike) so
that about ``--points`` source points survive the model's 5 cm voxelisation, and the voxelised target subsampled
to at most ``--points``; the table reports the counts that actually reach the encoder.

Each measurement (backbone x size x mode) runs in a fresh subprocess with 1 thread, so peak resident memory
is attributable: a background thread samples the resident size every millisecond during each measured call
(benchmarks/_memory.py; ``ru_maxrss`` would include imports and input generation), and the reported figure is the
growth during the *first* call over the resident size right before it (later calls reuse memory the allocator kept
resident, which would hide their peak). With ``--warmup 0`` the first call is also the first timed one. ``plain`` is :meth:`TTAWrapper.register` (no adaptation); ``tta`` is ``wrapper(pair)`` with
``--steps`` SGD steps on ``--tasks``. Times are the median of ``--repeats`` calls after ``--warmup`` calls.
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

BACKBONES = ("pointdsc", "dgr", "dhvr")
VOXEL = 0.05


def _count_after_voxel(points: torch.Tensor, voxel: float) -> int:
    return int(torch.unique(torch.floor(points / voxel).long(), dim=0).shape[0])


def make_input(points: int, seed: int = 0):
    """An indoor pair scaled so that about ``points`` source points survive 5 cm voxelisation (metres).

    The target view is usually larger than the source; after the same scaling and voxelisation it is subsampled
    (seeded) to at most ``points`` so both clouds reaching the encoder are about the requested size.
    """
    import numpy as np

    from pcr_tta.data.preprocessing import voxel_downsample
    from pcr_tta.data.synthetic import make_pair, shift
    from pcr_tta.types import RegistrationPair

    pair = make_pair(shift("indoor-rgbd", image_width=320, image_height=240, voxel_size=None), seed)
    lo, hi = 0.05, 50.0
    for _ in range(20):  # geometric bisection on the scale factor; the voxel count grows with it
        mid = (lo * hi) ** 0.5
        if _count_after_voxel(pair.source * mid, VOXEL) < points:
            lo = mid
        else:
            hi = mid
    s = hi
    T = pair.T_target_source.clone()
    T[:3, 3] *= s
    src = voxel_downsample((pair.source * s).contiguous(), VOXEL)
    tgt = voxel_downsample((pair.target * s).contiguous(), VOXEL)
    if tgt.shape[0] > points:
        keep = np.sort(np.random.default_rng(seed).choice(tgt.shape[0], points, replace=False))
        tgt = tgt[torch.from_numpy(keep)]
    return RegistrationPair(src.contiguous(), tgt.contiguous(), T, dict(pair.meta))


def build(backbone: str):
    from pcr_tta.backbones import (
        DGRModel,
        DHVRConfig,
        DHVRModel,
        FCGFConfig,
        FCGFEncoder,
        PointDSCModel,
    )

    torch.manual_seed(0)  # parameter initialisation only
    encoder = FCGFEncoder(FCGFConfig(voxel_size=VOXEL))
    if backbone == "pointdsc":
        return PointDSCModel(encoder, voxel_size=VOXEL)  # PointDSC's defaults: 12 layers, K <= 5000
    if backbone == "dgr":
        return DGRModel(encoder, voxel_size=VOXEL)
    if backbone == "dhvr":
        # 20k triplets instead of DHVR's 100k/200k: the vote count scales the rejector linearly on one CPU core.
        return DHVRModel(encoder, voxel_size=VOXEL, config=DHVRConfig(num_trial=20_000))
    raise ValueError(f"unknown backbone {backbone!r}; choose from {BACKBONES}")


def measure(backbone: str, mode: str, points: int, steps: int, tasks: list[str], repeats: int, warmup: int) -> dict:
    """Run inside a subprocess: time ``mode`` ('plain' or 'tta') and report its peak memory growth (MiB)."""
    from pcr_tta import TTAWrapper

    torch.set_num_threads(1)
    pair = make_input(points)
    model = build(backbone)
    wrapper = TTAWrapper(model, aux_tasks=tasks, steps=steps, lr=2.5e-5)
    call = wrapper.register if mode == "plain" else wrapper
    # Memory from the first call: later calls reuse memory the allocator kept resident, which hides their peak.
    before = rss_mib()
    with PeakSampler() as sampler:
        first = time.perf_counter()
        call(pair)
        first = time.perf_counter() - first
    for _ in range(max(0, warmup - 1)):
        call(pair)
    times = [first] if warmup == 0 else []
    for _ in range(repeats if warmup > 0 else repeats - 1):
        t0 = time.perf_counter()
        call(pair)
        times.append(time.perf_counter() - t0)
    with torch.no_grad():
        n_src = int(model.preprocess(pair.source).shape[0])
        n_tgt = int(model.preprocess(pair.target).shape[0])
    return {"seconds": statistics.median(times), "peak_growth_mib": max(0.0, sampler.peak - before),
            "n_src": n_src, "n_tgt": n_tgt}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--points", type=int, nargs="+", default=[5000, 20000], help="source points after voxelisation")
    p.add_argument("--backbones", nargs="+", default=list(BACKBONES), choices=BACKBONES)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--tasks", nargs="+", default=["reconstruction", "byol", "correspondence"])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--_child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._child:
        backbone, mode, points = args._child.split(",")
        out = measure(backbone, mode, int(points), args.steps, args.tasks, args.repeats, args.warmup)
        print(json.dumps(out))
        return
    print(f"full FCGF encoder, voxel {VOXEL} m, {args.steps} TTA steps (SGD) on {'+'.join(args.tasks)}, 1 thread, "
          f"median of {args.repeats} after {args.warmup} warm-up; torch {torch.__version__}")
    header = (f"{'backbone':>9} {'src pts':>8} {'tgt pts':>8} {'plain s':>8} {'TTA s':>8} {'TTA/plain':>10} "
              f"{'plain MiB':>10} {'TTA MiB':>8} {'MiB ratio':>10}")
    print(header)
    print("-" * len(header), flush=True)
    common = ["--steps", str(args.steps), "--repeats", str(args.repeats), "--warmup", str(args.warmup),
              "--tasks", *args.tasks]
    for backbone in args.backbones:
        for n in args.points:
            res = {}
            for mode in ("plain", "tta"):
                cmd = [sys.executable, __file__, *common, "--_child", f"{backbone},{mode},{n}"]
                out = subprocess.run(cmd, check=True, capture_output=True, text=True)
                res[mode] = json.loads(out.stdout.strip().splitlines()[-1])
            pl, tt = res["plain"], res["tta"]
            mem_ratio = tt["peak_growth_mib"] / pl["peak_growth_mib"] if pl["peak_growth_mib"] > 0 else float("nan")
            print(f"{backbone:>9} {pl['n_src']:>8d} {pl['n_tgt']:>8d} {pl['seconds']:>8.2f} {tt['seconds']:>8.2f} "
                  f"{tt['seconds'] / pl['seconds']:>10.1f} {pl['peak_growth_mib']:>10.1f} "
                  f"{tt['peak_growth_mib']:>8.1f} {mem_ratio:>10.1f}", flush=True)


if __name__ == "__main__":
    main()
