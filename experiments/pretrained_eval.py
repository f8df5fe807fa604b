"""Evaluate the shipped pretrained models: held-out synthetic test splits and the real samples, next to classical
baselines, with bootstrap intervals. Writes ``docs/pretrained.md`` (+ plots) and the model cards' ``evaluation``.

For each model (``pcr_tta.pretrained``), on its own domain:

* a fixed synthetic test split: ``--pairs`` pairs of :class:`~pcr_tta.data.synthetic.SyntheticPairs` with
  ``--seed`` (refused when it equals the recipe's training or validation seed, so the scenes differ from training);
  methods: the model without adaptation, FPFH + RANSAC (1M iterations, confidence 0.999) and FGR (Open3D, same
  5 cm / 30 cm voxel presets); optionally the model with test-time adaptation on the first ``--tta-pairs``;
* the real pairs of ``../shared/data/pairs`` that fit the domain (3DMatch for indoor, KITTI for outdoor) when the
  folder is present: the model with and without adaptation, FPFH + RANSAC and FGR, pair by pair.

Registration recall uses the recipe's thresholds (indoor 15 deg / 30 cm, outdoor 5 deg / 60 cm). Intervals: 95 %
percentile bootstrap over pairs (10 000 resamples, seeded); "paired" differences resample the same pairs for both
methods. Seconds are wall time per pair with ``--threads`` torch threads (Open3D uses its own thread pool).

    python experiments/pretrained_eval.py                       # both models, 200 pairs each, docs/pretrained.md
    python experiments/pretrained_eval.py --pairs 20 --out /tmp/p.md --no-cards   # a quick look
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from _provenance import commit

import pcr_tta
from pcr_tta._atomic import atomic_write
from pcr_tta.data.folder import FolderPairs
from pcr_tta.data.synthetic import valid_pairs
from pcr_tta.evaluation import bootstrap_interval, score_method, summarize
from pcr_tta.methods import _wrapper_method, build_method
from pcr_tta.metrics import PRESETS
from pcr_tta.zoo import available, model_card, pretrained, weights_dir

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "pairs"
REAL = {"indoor": ["3dmatch_redkitchen"], "outdoor": ["kitti_seq00"]}


def bootstrap(success: np.ndarray, other: np.ndarray | None = None, *, resamples: int = 10_000,
              seed: int = 0) -> tuple[float, float]:
    """95 % percentile interval of the mean of ``success`` (or of ``success - other`` on the same pairs)."""
    return bootstrap_interval(success, other, resamples=resamples, seed=seed)


def _model_method(wrapper, tta: bool):
    return _wrapper_method(wrapper, tta, {}, "pretrained_eval")


def evaluate_model(name: str, args: argparse.Namespace) -> dict:
    wrapper = pretrained(name, directory=args.directory)
    recipe = wrapper.recipe
    preset = recipe.domain.thresholds
    thr = PRESETS[preset]
    if args.seed in (recipe.domain.train_seed, recipe.domain.val_seed):
        raise SystemExit(f"--seed {args.seed} is the training or validation seed of {name}; choose another")
    methods = {
        name: _model_method(wrapper, False),
        "fpfh-ransac-1m": build_method("fpfh-ransac", preset=preset, seed=0),
        "fgr": build_method("fgr", preset=preset, seed=0),
    }
    # The other norm policy on the same pairs: running BatchNorm statistics vs the pair's own (what training used,
    # one pair per batch); its paired difference says what the default's policy is worth.
    other_norm = "frozen" if wrapper.norm == "batch" else "batch"
    other = f"{name} (norm={other_norm})"
    methods[other] = _model_method(pretrained(name, directory=args.directory, norm=other_norm), False)
    pairs, skipped = valid_pairs(recipe.domain.config(), args.pairs, args.seed)
    t0 = time.perf_counter()
    # Pair by pair, every method in turn: a change of the machine's load then hits all methods alike (method by
    # method, the time ratio to RANSAC compared different stretches of the run).
    scores: dict[str, list] = {m: [] for m in methods}
    for pair in tqdm(pairs, desc=name, disable=args.no_progress, dynamic_ncols=True):
        for m, fn in methods.items():
            scores[m] += score_method(m, fn, [pair], thr, progress=False)
    if args.tta_pairs:
        k = min(args.tta_pairs, len(pairs))
        scores[f"{name}+tta"] = score_method(f"{name}+tta", _model_method(wrapper, True), pairs[:k], thr,
                                             progress=not args.no_progress, total=k)
    synthetic_seconds = time.perf_counter() - t0
    ok = {m: np.array([s.success for s in rows]) for m, rows in scores.items()}
    rows = []
    for m, s in scores.items():
        summ = summarize(s)
        lo, hi = bootstrap(ok[m])
        rows.append({"method": m, "pairs": summ.pairs, "recall": summ.recall, "ci": [lo, hi],
                     "median_re_deg": summ.median_re, "median_te_m": summ.median_te,
                     "seconds_per_pair": summ.seconds_per_pair, "failed": summ.failed})
    ransac = ok["fpfh-ransac-1m"]
    diff = float(ok[name].mean() - ransac.mean())
    diff_ci = bootstrap(ok[name], ransac, seed=1)
    sec = {m: summarize(s).seconds_per_pair for m, s in scores.items()}
    bar = {
        "recall_minus_ransac": diff, "recall_minus_ransac_ci": list(diff_ci),
        "time_ratio_to_ransac": sec[name] / sec["fpfh-ransac-1m"],
        "recall_at_least_ransac": bool(ok[name].mean() >= ransac.mean()),
        "time_at_most_one_fifth": bool(sec[name] <= sec["fpfh-ransac-1m"] / 5),
    }
    bar["norm_policy"] = wrapper.norm
    bar["default_minus_other_norm"] = float(ok[name].mean() - ok[other].mean())
    bar["default_minus_other_norm_ci"] = list(bootstrap(ok[name], ok[other], seed=3))
    if args.tta_pairs:
        k = len(scores[f"{name}+tta"])
        bar["tta_minus_plain"] = float(ok[f"{name}+tta"].mean() - ok[name][:k].mean())
        bar["tta_minus_plain_ci"] = list(bootstrap(ok[f"{name}+tta"], ok[name][:k], seed=2))
    curves = {m: sorted(x.rotation_error if math.isfinite(x.rotation_error) else 180.0 for x in s)
              for m, s in scores.items()}
    real_rows = []
    for dataset in ([] if args.no_real else REAL[preset]):
        folder = SHARED / dataset
        if not folder.is_dir():
            continue
        real = FolderPairs(folder)
        real_pairs = [real[i] for i in range(len(real))]
        real_methods = {name: methods[name], f"{name}+tta": _model_method(wrapper, True),
                        "fpfh-ransac-1m": methods["fpfh-ransac-1m"], "fgr": methods["fgr"]}
        for m, fn in real_methods.items():
            for s in score_method(m, fn, real_pairs, thr, progress=False):
                real_rows.append({"dataset": dataset, "pair": s.pair, "method": m, "success": s.success,
                                  "re_deg": s.rotation_error, "te_m": s.translation_error, "seconds": s.seconds,
                                  "error": s.error})
    return {"model": name, "domain": recipe.domain.name, "preset": preset, "test_seed": args.seed,
            "skipped_seeds": skipped,
            "sha256": wrapper.model_card["sha256"], "timing": "interleaved", "synthetic": rows, "bar": bar, "real": real_rows,
            "curves": curves, "seconds": time.perf_counter() - t0, "synthetic_seconds": synthetic_seconds,
            "thresholds": {"rotation_deg": thr.rotation_deg, "translation_m": thr.translation_m}}


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for m, errs in result["curves"].items():
        errs = np.asarray(errs)
        grid = np.linspace(0, 30, 301)
        ax.plot(grid, [(errs < g).mean() for g in grid], label=m)
    ax.axvline(result["thresholds"]["rotation_deg"], color="grey", ls=":", lw=1)
    ax.set_xlabel("rotation error threshold (deg)")
    ax.set_ylabel("fraction of pairs")
    ax.set_title(f"{result['model']} on {result['domain']} test split (seed {result['test_seed']})", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def render(results: list[dict]) -> str:
    out = ["# Pretrained models: measured", "",
           "Each section is generated by `experiments/pretrained_eval.py` (its command, commit, date, machine and "
           "seconds are given); do not edit by hand: rerun the command. RR: registration recall with the model's "
           "thresholds; [lo, hi]: 95 % bootstrap interval over pairs; RE / TE: medians over successful pairs; "
           "s/pair: median wall seconds per pair. Test pairs are generated from a seed that neither training nor "
           "validation used (other scenes). The time ratios to RANSAC come from these evaluation runs (one thread, "
           "on a 2-core machine often running other jobs; each section says whether its methods ran pair by pair "
           "in turn or each over all pairs, when load changes between methods enter the ratio); the time bar's "
           "measurement is `benchmarks/bench_vs_ransac.py` on an idle machine (docs/benchmarks.md).", ""]
    for r in results:
        t = r["thresholds"]
        m = r["meta"]
        out += [f"## {r['model']} (sha256 `{r['sha256'][:12]}`)", "",
                f"`{r['command']}` at commit `{m['commit']}` on {m['date']} ({m['machine']}, torch {m['torch']}, "
                f"{m['threads']} torch thread(s)); {r['seconds']:.0f} s; "
                + ("methods interleaved pair by pair." if r.get("timing") == "interleaved" else
                   "each method ran over all pairs in turn (before interleaving), so the time ratio compares "
                   "different stretches of the run."), "",
                f"Synthetic test split: {r['synthetic'][0]['pairs']} pairs of `{r['domain']}`, seed {r['test_seed']}, "
                f"RE < {t['rotation_deg']:g} deg and TE < {100 * t['translation_m']:g} cm "
                f"(the first {r['synthetic'][0]['pairs']} items the generator could produce; {r['skipped_seeds']} "
                "seed(s) yielded no pair and were skipped).", "",
                "| method | pairs | RR % | 95 % interval | RE med (deg) | TE med (cm) | s/pair | failed |",
                "|---|---|---|---|---|---|---|---|"]
        for row in r["synthetic"]:
            lo, hi = row["ci"]
            out.append(f"| {row['method']} | {row['pairs']} | {_pct(row['recall'])} | [{_pct(lo)}, {_pct(hi)}] | "
                       f"{row['median_re_deg']:.2f} | {100 * row['median_te_m']:.1f} | "
                       f"{row['seconds_per_pair']:.2f} | {row['failed']} |")
        b = r["bar"]
        lo, hi = b["recall_minus_ransac_ci"]
        out += ["", f"Model − FPFH+RANSAC (paired, same pairs): {100 * b['recall_minus_ransac']:+.1f} RR points, "
                    f"95 % interval [{100 * lo:+.1f}, {100 * hi:+.1f}]; time per pair "
                    f"{b['time_ratio_to_ransac']:.2f}x RANSAC's. Bar (RR ≥ RANSAC at ≤ 1/5 of its time): "
                    f"recall {'met' if b['recall_at_least_ransac'] else 'NOT met'}, "
                    f"time {'met' if b['time_at_most_one_fifth'] else 'NOT met'}."]
        if "default_minus_other_norm" in b:
            lo, hi = b["default_minus_other_norm_ci"]
            out.append(f"Default norm policy ({b['norm_policy']}) − the other (paired): "
                       f"{100 * b['default_minus_other_norm']:+.1f} RR points, [{100 * lo:+.1f}, {100 * hi:+.1f}].")
        if "tta_minus_plain" in b:
            lo, hi = b["tta_minus_plain_ci"]
            out.append(f"TTA − no TTA (paired, first pairs): {100 * b['tta_minus_plain']:+.1f} RR points, "
                       f"[{100 * lo:+.1f}, {100 * hi:+.1f}].")
        out += ["", f"![recall curves](pretrained/{r['model']}.png)", ""]
        if r["real"]:
            out += ["Real pairs (`../shared/data/pairs`, never used for training):", "",
                    "| dataset | pair | method | ok | RE (deg) | TE (cm) | s |", "|---|---|---|---|---|---|---|"]
            for row in r["real"]:
                out.append(f"| {row['dataset']} | {row['pair'].split('/')[-1]} | {row['method']} | "
                           f"{'yes' if row['success'] else 'no'} | {row['re_deg']:.2f} | {100 * row['te_m']:.1f} | "
                           f"{row['seconds']:.2f} |")
            out.append("")
        else:
            out += ["Real pairs: not evaluated on this run (`--no-real`, or `../shared/data` absent).", ""]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=None, help="shipped model names (default: all)")
    p.add_argument("--directory", default=None, help="read models from this folder instead of the package")
    p.add_argument("--pairs", type=int, default=200, help="synthetic test pairs per model")
    p.add_argument("--seed", type=int, default=2, help="SyntheticPairs seed of the test split")
    p.add_argument("--tta-pairs", type=int, default=0, help="also run the model with TTA on the first N pairs")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "docs" / "pretrained.md"))
    p.add_argument("--no-cards", action="store_true", help="do not write the results into the model cards")
    p.add_argument("--no-real", action="store_true", help="skip the real pairs of ../shared/data")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--render", action="store_true", help="only rewrite the page from the stored per-model results")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    pcr_tta.tune_malloc()  # faster CPU inference, same results (pcr_tta.runtime)
    names = args.models or available(args.directory)
    if not names:
        raise SystemExit(f"no pretrained models in {args.directory or weights_dir()}")
    out = Path(args.out)
    folder = out.parent / out.stem  # per-model results and plots: docs/pretrained/<model>.json|png
    folder.mkdir(parents=True, exist_ok=True)
    command = ("python experiments/pretrained_eval.py " + " ".join(sys.argv[1:] if argv is None else argv)).strip()
    commit()  # read now: the code that runs is this commit's, however long the run takes
    for n in [] if args.render else names:
        r = evaluate_model(n, args)
        r["command"] = command
        r["meta"] = {"commit": commit(), "date": time.strftime("%Y-%m-%d"),
                     "machine": f"{platform.machine()}, {os.cpu_count()} cores", "torch": torch.__version__,
                     "threads": args.threads}
        _plot(r, folder / f"{n}.png")
        (folder / f"{n}.json").write_text(json.dumps(r, indent=1, default=float) + "\n")
        if not args.no_cards and args.directory is None:
            card = model_card(n)
            card["evaluation"] = {"command": command, "commit": r["meta"]["commit"], "date": r["meta"]["date"],
                                  "synthetic": r["synthetic"], "bar": r["bar"], "real": r["real"],
                                  "weights_sha256": r["sha256"], "details": f"docs/{out.stem}.md"}
            with atomic_write(weights_dir() / f"{n}.json", "w") as fh:
                fh.write(json.dumps(card, indent=2, sort_keys=True, default=float) + "\n")
    # The page shows every model evaluated so far whose weights are still the shipped ones.
    results = []
    for path in sorted(folder.glob("*.json")):
        r = json.loads(path.read_text())
        if args.directory is not None or (r["model"] in available() and model_card(r["model"])["sha256"] == r["sha256"]):
            results.append(r)
    out.write_text(render(results))
    print(out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
