"""Cost of test-time adaptation relative to plain inference, side by side, per backbone, size and TTA option.

    python benchmarks/bench_tta_cost.py                                   # all backbones, 5k and 20k points
    python benchmarks/bench_tta_cost.py --models pointdsc --points 5000   # a quick run
    python benchmarks/bench_tta_cost.py --models reference --calls 1000   # + resident memory over 1,000 calls

Models: the native PointDSC, DGR and DHVR backbones with the full-size FCGF encoder (3DMatch widths, untrained,
5 cm voxels; inputs from ``benchmarks/bench_backbones.py``: an indoor scene scaled so that about ``--points``
source points survive voxelisation) and the reference model. Rows (``TTAWrapper`` options, 5 SGD steps, all three
tasks, lr 2.5e-5):

* ``plain``   — ``wrapper.register`` (no adaptation);
* ``before``  — the algorithm of 0.1: fresh draws before every step and nothing reused
  (``resample="step", reuse_encodings=False``, whole encoder + heads adapting);
* ``before+reuse`` — the same maths with the exact reuse of encoder work (``reuse_encodings=True``); its
  ``max|dT|`` column is the largest transform difference from ``before`` (exactness check);
* ``all``     — whole encoder + heads, draws fixed per call (``resample="call"``);
* ``default`` — the library default (``adapt="auto"``: encoder tail + heads); ``max|dT|`` vs the same options
  without reuse;
* ``tail`` / ``heads`` / ``norm`` — ``adapt=("encoder_tail"|–|"norm", "primary", "auxiliary")``;
* ``tail+aux2k`` — ``tail`` with ``aux_points=2048``.

Every (model, size, row) runs in a fresh subprocess with ``--threads`` threads. Peak memory: growth of the resident
size during the first call over the size just before it, sampled every millisecond by a thread
(``benchmarks/_memory.py``; later calls reuse memory the allocator kept resident, which would hide their peak).
Seconds: median of ``--repeats`` calls after ``--warmup`` calls (``before`` rows: a single call, they are slow).
``x plain`` divides by the ``plain`` row (another subprocess, seconds or minutes earlier); ``x own reg`` divides by
the call's own ``register`` phase, one plain inference inside the same call, which is immune to the machine's load
changing between subprocesses. The last columns give the profile of the measured call (``diagnostics.phases``).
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

MODELS = ("pointdsc", "dgr", "dhvr", "reference")
ROWS = {
    "plain": None,
    "before": dict(resample="step", reuse_encodings=False, adapt=("shared", "primary", "auxiliary")),
    "before+reuse": dict(resample="step", adapt=("shared", "primary", "auxiliary")),
    "all": dict(adapt=("shared", "primary", "auxiliary")),
    "default": dict(),
    "tail": dict(adapt=("encoder_tail", "primary", "auxiliary")),
    "heads": dict(adapt=("primary", "auxiliary")),
    "norm": dict(adapt=("norm", "primary", "auxiliary")),
    "tail+aux2k": dict(adapt=("encoder_tail", "primary", "auxiliary"), aux_points=2048),
}
#: Rows whose transform is compared with another row's options without reuse (``max|dT|``).
EXACT = {"before+reuse": "before", "default": "default"}


def _setup(model_name: str, points: int):
    from pcr_tta import ReferenceConfig, ReferenceModel

    if model_name == "reference":
        from pcr_tta.data.synthetic import make_pair, shift

        torch.manual_seed(0)  # parameter initialisation only
        pair = make_pair(shift("object", num_points=points), 0)
        model = ReferenceModel(ReferenceConfig(radius=0.03, inlier_threshold=0.02, max_points=points,
                                               max_correspondences=min(1024, points)))
        return model, pair
    from bench_backbones import build, make_input

    return build(model_name), make_input(points)


def _wrapper(model, options: dict | None, steps: int):
    from pcr_tta import TTAWrapper

    # The task heads are initialised from torch's global RNG: seed it for every build, so rows compared for
    # exactness start from the same heads.
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return TTAWrapper(model, steps=steps, lr=2.5e-5, **(options or {}))


def measure(model_name: str, row: str, points: int, steps: int, repeats: int, warmup: int, threads: int) -> dict:
    """Inside a subprocess: time one row and report its first-call peak memory growth (MiB) and profile."""
    torch.set_num_threads(threads)
    model, pair = _setup(model_name, points)
    options = ROWS[row]
    wrapper = _wrapper(model, options, steps)
    call = wrapper.register if options is None else wrapper
    slow = row.startswith("before")
    before = rss_mib()
    with PeakSampler() as sampler:
        t0 = time.perf_counter()
        out = call(pair)
        first = time.perf_counter() - t0
    times = [first] if slow or warmup == 0 else []
    if not slow:
        for _ in range(max(0, warmup - 1)):
            call(pair)
        for _ in range(repeats - len(times)):
            t0 = time.perf_counter()
            out = call(pair)
            times.append(time.perf_counter() - t0)
    result = {"seconds": statistics.median(times), "peak_growth_mib": max(0.0, sampler.peak - before)}
    with torch.no_grad():
        result["n_src"] = int(model.preprocess(pair.source).shape[0])
        result["n_tgt"] = int(model.preprocess(pair.target).shape[0])
    diag = out.extras.get("tta")
    if diag is not None:
        result["phases"] = {k: round(v, 3) for k, v in diag.phases.items()}
        result["cache_level"] = diag.cache_level
    if row in EXACT:
        reference = dict(ROWS[EXACT[row]] or {}, reuse_encodings=False)
        ref_out = _wrapper(model, reference, steps)(pair)
        result["max_abs_dT"] = float((out.transform - ref_out.transform).abs().max())
    return result


def memory_over_calls(calls: int) -> list[tuple[int, float]]:
    torch.set_num_threads(1)
    model, pair = _setup("reference", 128)
    wrapper = _wrapper(model, {}, 1)
    marks = []
    for i in range(1, calls + 1):
        wrapper(pair)
        if i in (1, 10, 100) or i % max(1, calls // 5) == 0:
            marks.append((i, rss_mib()))
    return marks


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    p.add_argument("--points", type=int, nargs="+", default=[5000, 20000])
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--calls", type=int, default=0, help="also track resident memory over this many TTA calls")
    p.add_argument("--_child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._child:
        model_name, row, points = args._child.split(",")
        out = measure(model_name, row, int(points), args.steps, args.repeats, args.warmup, args.threads)
        print(json.dumps(out))
        return
    print(f"{args.steps} TTA steps (SGD, lr 2.5e-5), reconstruction+byol+correspondence, {args.threads} thread(s), "
          f"median of {args.repeats} after {args.warmup} warm-up ('before' rows: one call); torch {torch.__version__}")
    header = (f"{'model':>9} {'src':>6} {'tgt':>6} {'row':>13} {'seconds':>8} {'x plain':>8} {'x own reg':>9} "
              f"{'MiB':>7} {'max|dT|':>8}  cache / profile (s)")
    print(header)
    print("-" * len(header), flush=True)
    common = ["--steps", str(args.steps), "--repeats", str(args.repeats), "--warmup", str(args.warmup),
              "--threads", str(args.threads)]
    for model_name in args.models:
        for n in args.points:
            rows = ["plain"] + [r for r in args.rows if r != "plain"]
            plain = None
            for row in rows:
                cmd = [sys.executable, __file__, *common, "--_child", f"{model_name},{row},{n}"]
                done = subprocess.run(cmd, capture_output=True, text=True)
                if done.returncode != 0:
                    print(f"{model_name:>9} {n:>6} {'':>6} {row:>13} failed: {done.stderr.strip().splitlines()[-1]}")
                    continue
                res = json.loads(done.stdout.strip().splitlines()[-1])
                plain = res["seconds"] if row == "plain" else plain
                ratio = res["seconds"] / plain if plain else float("nan")
                dT = f"{res['max_abs_dT']:.1e}" if "max_abs_dT" in res else ""
                # The call's own registration phase is one plain inference made seconds earlier in the same
                # process: a ratio to it is immune to load changing between the subprocesses.
                own = res["seconds"] / res["phases"]["register"] if res.get("phases", {}).get("register") else 1.0
                prof = ""
                if "phases" in res:
                    prof = res["cache_level"] + " " + " ".join(f"{k}={v:.2f}" for k, v in res["phases"].items()
                                                               if v >= 0.005)
                print(f"{model_name:>9} {res['n_src']:>6d} {res['n_tgt']:>6d} {row:>13} {res['seconds']:>8.2f} "
                      f"{ratio:>8.1f} {own:>9.1f} {res['peak_growth_mib']:>7.0f} {dT:>8}  {prof}", flush=True)
    if args.calls:
        print(f"\nresident memory over {args.calls} consecutive TTA calls (reference model, 128 points, 1 step):")
        for i, mib in memory_over_calls(args.calls):
            print(f"  after call {i:>5d}: {mib:8.1f} MiB")


if __name__ == "__main__":
    main()
