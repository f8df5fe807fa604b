"""Plain and TTA time of the faithful DGR / DHVR heads (the official 6-D sparse ConvNets) next to the k-NN heads.

    python benchmarks/bench_faithful.py                       # ~5k points, 5 TTA steps, all four heads
    python benchmarks/bench_faithful.py --steps 1 --heads dgr-sparse dgr-knn

Heads (untrained weights at the official widths, which is fine for timing):

* ``dgr-sparse``: DGR's inlier network, ``ResUNetBN2C(1, 1, D=6)`` (~236M parameters, 3^6 = 729 offsets per kernel)
  on the voxelised 6-D correspondence coordinates -- what an official DGR checkpoint loads into;
* ``dgr-knn``: :class:`~pcr_tta.backbones.dgr.KNNGraphInlierNet`, the fast alternative;
* ``dhvr-sparse``: DHVR's refiner, ``SimpleNetBN(1, 1, D=6)``, on the occupied Hough bins;
* ``dhvr-knn``: :class:`~pcr_tta.backbones.dhvr.HoughRefiner`.

Everything else is shared: the full FCGF encoder (3DMatch widths) at 5 cm, the same pair as
``bench_backbones.py`` (``make_input``), :class:`~pcr_tta.backbones.dgr.DGRConfig` defaults for both DGR heads
(no GlobalRegistration / ICP, so the rows compare the heads) and 20k triplets for both DHVR heads. Each
measurement runs in a fresh 1-thread subprocess; ``plain`` is :meth:`TTAWrapper.register`, ``tta`` is
``wrapper(pair)`` with ``--steps`` SGD steps on ``--tasks``; the first call (kernel maps built) and the median of
``--repeats`` later calls are reported, with the peak resident-memory growth of the first call.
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
from bench_backbones import VOXEL, make_input  # noqa: E402

HEADS = ("dgr-sparse", "dgr-knn", "dhvr-sparse", "dhvr-knn")


def build(head: str):
    from pcr_tta.backbones import (
        DGRModel,
        DGRSparseInlierNet,
        DHVRConfig,
        DHVRModel,
        DHVRSparseRefiner,
        FCGFConfig,
        FCGFEncoder,
        HoughRefiner,
        KNNGraphInlierNet,
    )

    torch.manual_seed(0)  # parameter initialisation only
    encoder = FCGFEncoder(FCGFConfig(voxel_size=VOXEL))
    if head.startswith("dgr"):
        net = DGRSparseInlierNet() if head == "dgr-sparse" else KNNGraphInlierNet()
        return DGRModel(encoder, net, voxel_size=VOXEL)
    if head.startswith("dhvr"):
        refiner = DHVRSparseRefiner() if head == "dhvr-sparse" else HoughRefiner()
        return DHVRModel(encoder, refiner, voxel_size=VOXEL, config=DHVRConfig(num_trial=20_000))
    raise ValueError(f"unknown head {head!r}; choose from {HEADS}")


def measure(head: str, mode: str, points: int, steps: int, tasks: list[str], repeats: int) -> dict:
    from pcr_tta import TTAWrapper

    torch.set_num_threads(1)
    pair = make_input(points)
    model = build(head)
    wrapper = TTAWrapper(model, aux_tasks=tasks, steps=steps, lr=2.5e-5)
    call = wrapper.register if mode == "plain" else wrapper
    before = rss_mib()
    with PeakSampler() as sampler:
        t0 = time.perf_counter()
        result = call(pair)
        first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call(pair)
        times.append(time.perf_counter() - t0)
    with torch.no_grad():
        n_src = int(model.preprocess(pair.source).shape[0])
    n_params = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("encoder."))
    return {"first": first, "seconds": statistics.median(times) if times else first,
            "peak_growth_mib": max(0.0, sampler.peak - before), "n_src": n_src, "head_params": n_params,
            "solver": str(result.extras.get("solver", ""))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--points", type=int, default=5000, help="source points after voxelisation")
    p.add_argument("--heads", nargs="+", default=list(HEADS), choices=HEADS)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--tasks", nargs="+", default=["reconstruction", "byol", "correspondence"])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--_child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._child:
        head, mode = args._child.split(",")
        print(json.dumps(measure(head, mode, args.points, args.steps, args.tasks, args.repeats)))
        return
    print(f"full FCGF encoder, voxel {VOXEL} m, ~{args.points} points, {args.steps} TTA steps (SGD) on "
          f"{'+'.join(args.tasks)}, 1 thread, median of {args.repeats} after the first call; torch {torch.__version__}")
    header = (f"{'head':>12} {'head params':>12} {'src pts':>8} {'plain 1st s':>11} {'plain s':>8} {'TTA 1st s':>10} "
              f"{'TTA s':>8} {'TTA/plain':>10} {'plain MiB':>10} {'TTA MiB':>8}")
    print(header)
    print("-" * len(header), flush=True)
    common = ["--points", str(args.points), "--steps", str(args.steps), "--repeats", str(args.repeats),
              "--tasks", *args.tasks]
    for head in args.heads:
        res = {}
        for mode in ("plain", "tta"):
            cmd = [sys.executable, __file__, *common, "--_child", f"{head},{mode}"]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True)
            res[mode] = json.loads(out.stdout.strip().splitlines()[-1])
        pl, tt = res["plain"], res["tta"]
        print(f"{head:>12} {pl['head_params'] / 1e6:>11.2f}M {pl['n_src']:>8d} {pl['first']:>11.2f} "
              f"{pl['seconds']:>8.2f} {tt['first']:>10.2f} {tt['seconds']:>8.2f} {tt['seconds'] / pl['seconds']:>10.1f} "
              f"{pl['peak_growth_mib']:>10.0f} {tt['peak_growth_mib']:>8.0f}", flush=True)


if __name__ == "__main__":
    main()
