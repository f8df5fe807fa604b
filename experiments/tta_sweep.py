"""Test-time settings of a shipped model side by side on the same pairs, with paired bootstrap intervals.

    python experiments/tta_sweep.py --model pointdsc-indoor --pairs 40 --seed 1 \\
        plain:steps=0 paper:steps=5,lr=2.5e-5 adam:steps=5,optimizer=adam,lr=1e-4,norm=batch

Each positional argument is ``LABEL:key=value,...``: :class:`~pcr_tta.InnerLoopConfig` settings (``steps``, ``lr``,
``optimizer``, ``grad_clip``) and wrapper settings (``norm`` = frozen | batch, ``accept`` = loss_decreased |
inlier_ratio | none, ``adapt`` = auto | all | a parameter group), model settings (``max_correspondences``,
``max_bins``; ``global_refine`` / ``icp_refine`` = true | false: :data:`pcr_tta.zoo.MODEL_SETTINGS`) and ``from`` =
a folder holding ``MODEL.pt`` / ``MODEL.json`` (an exported, not shipped, version of the model; the first setting's
folder also gives the card, so the split and thresholds). Every setting runs on every pair (one model, the
same pairs, the same seed), so the differences are paired: the table gives each setting's registration recall with
a 95 % bootstrap interval and its difference to the first setting with the paired interval, the median RE / TE over
successful pairs, seconds per pair and how often the fallback fired.

``--merge A.json B.json ...`` prints one table from earlier runs' ``--json`` records on the same pairs (e.g. two
models evaluated by two processes side by side), paired against the first setting of the first file.

Choose settings on the validation split (``--seed`` = the recipe's ``domain.val_seed``, 1) and report them on the
test split (``experiments/pretrained_eval.py``, seed 2): choosing on the test pairs would flatter the result.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

import pcr_tta
from pcr_tta.data.synthetic import valid_pairs
from pcr_tta.evaluation import bootstrap_interval
from pcr_tta.metrics import PRESETS, rotation_error, translation_error
from pcr_tta.zoo import _DGR_SWITCHES, MODEL_SETTINGS

_CONFIG_KEYS = {"steps": int, "lr": float, "optimizer": str, "grad_clip": float}
#: Settings of the wrapped model (pcr_tta.zoo.MODEL_SETTINGS): DGR's switches, and integers for the others.
_MODEL_SWITCHES = _DGR_SWITCHES
_MODEL_KEYS = tuple(k for k in MODEL_SETTINGS if k not in _MODEL_SWITCHES)


def parse_setting(text: str) -> tuple[str, dict[str, object], dict[str, object]]:
    """``"label:k=v,..."`` -> ``(label, inner-loop overrides, wrapper attribute overrides)``."""
    label, _, body = text.partition(":")
    config: dict[str, object] = {}
    wrapper: dict[str, object] = {}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition("=")
        if key in _CONFIG_KEYS:
            config[key] = None if value == "none" else _CONFIG_KEYS[key](value)
        elif key in ("norm", "accept", "adapt", "from"):
            wrapper[key] = None if value == "none" else value
        elif key in _MODEL_KEYS:
            wrapper[key] = None if value == "none" else int(value)
        elif key in _MODEL_SWITCHES:
            if value not in ("true", "false"):
                raise SystemExit(f"{key} takes true or false, got {value!r} in {text!r}")
            wrapper[key] = value == "true"
        else:
            raise SystemExit(f"unknown setting {key!r} in {text!r}")
    return label, config, wrapper


def build(model: str, config: dict, attrs: dict):
    torch.manual_seed(0)
    attrs = dict(attrs)
    directory, adapt = attrs.pop("from", None), attrs.pop("adapt", None)
    w = pcr_tta.pretrained(model, directory=directory, **config, **attrs)  # norm / accept: validated there
    if adapt is not None:
        w.adapt_names = w._resolve(adapt)
    return w


def print_table(records: dict[str, list[dict]]) -> None:
    """Markdown table: RR with its interval, the paired difference to the first setting, medians, s/pair."""
    base = next(iter(records))
    base_ok = np.array([r["success"] for r in records[base]])
    print(f"| setting | RR % [95 %] | minus {base} [paired 95 %] | RE med ° | TE med cm | s/pair | fallback |")
    print("|---|---|---|---|---|---|---|")
    for label, rec in records.items():
        if [r["pair"] for r in rec] != [r["pair"] for r in records[base]]:
            raise SystemExit(f"{label!r} was not run on the same pairs as {base!r}")
        ok = np.array([r["success"] for r in rec])
        lo, hi = bootstrap_interval(ok)
        dlo, dhi = bootstrap_interval(ok, base_ok, seed=1)
        good = [r for r in rec if r["success"]]
        re_med = statistics.median(r["re"] for r in good) if good else float("nan")
        te_med = statistics.median(r["te"] for r in good) if good else float("nan")
        print(f"| {label} | {100 * ok.mean():.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | "
              f"{100 * (ok.mean() - base_ok.mean()):+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}] | {re_med:.2f} | "
              f"{100 * te_med:.1f} | {statistics.median(r['seconds'] for r in rec):.2f} | "
              f"{sum(r['fallback'] for r in rec)} |")


def merge(paths: list[str]) -> int:
    records: dict[str, list[dict]] = {}
    for path in paths:
        run = json.loads(Path(path).read_text())
        for label, rec in run["records"].items():
            records[label if label not in records else f"{label} ({Path(path).stem})"] = rec
        print(f"{path}: {run['model']} on {run['domain']} seed {run['seed']}, settings {run['settings']}")
    print_table(records)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("settings", nargs="+")
    ap.add_argument("--model", default="pointdsc-indoor")
    ap.add_argument("--domain", default=None, help="synthetic domain (default: the model's training domain)")
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1, help="split seed (1: validation; 2: the test split)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="write per-pair records here")
    ap.add_argument("--merge", action="store_true", help="the positional arguments are --json files to merge")
    args = ap.parse_args(argv)
    if args.merge:
        return merge(args.settings)
    torch.set_num_threads(args.threads)
    settings = [parse_setting(s) for s in args.settings]
    # An exported, not yet shipped model has its card beside its weights (the first setting's "from").
    card = pcr_tta.zoo.model_card(args.model, settings[0][2].get("from"))
    domain = args.domain or card["recipe"]["domain"]["name"]
    thr = PRESETS[card["recipe"]["domain"]["thresholds"]]
    pairs, skipped = valid_pairs(domain, args.pairs, seed=args.seed)
    wrappers = [build(args.model, c, a) for _, c, a in settings]
    records: dict[str, list[dict]] = {label: [] for label, _, _ in settings}
    t0 = time.perf_counter()
    for pair in tqdm(pairs, desc=f"{args.model} on {domain}"):
        for (label, _, _), w in zip(settings, wrappers):
            tick = time.perf_counter()
            try:
                r = w(pair) if w.config.steps > 0 else w.register(pair)
                re = float(rotation_error(r.transform, pair.T_target_source))
                te = float(translation_error(r.transform, pair.T_target_source))
                diag = r.extras.get("tta")
                fell_back = bool(diag is not None and not diag.accepted)
            except Exception as exc:  # noqa: BLE001 - a failed registration is a failed pair
                re = te = float("nan")
                fell_back = False
                print(f"{pair.name} {label}: {type(exc).__name__}: {exc}", file=sys.stderr)
            ok = bool(re < thr.rotation_deg and te < thr.translation_m)
            records[label].append({"pair": pair.name, "re": re, "te": te, "success": ok,
                                   "seconds": time.perf_counter() - tick, "fallback": fell_back})
    print(f"\n{args.model} on {len(pairs)} {domain} pairs (seed {args.seed}, {skipped} seeds skipped), "
          f"thresholds {thr}, {time.perf_counter() - t0:.0f} s")
    print_table(records)
    if args.json:
        args.json.write_text(json.dumps({"model": args.model, "domain": domain, "seed": args.seed,
                                         "settings": args.settings, "records": records}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
