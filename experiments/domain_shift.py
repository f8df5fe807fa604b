"""Train the reference model on one synthetic domain, test on a shifted one: no TTA vs TTA, joint vs meta-aux.

    python experiments/domain_shift.py                       # defaults: object -> object-noisy
    python experiments/domain_shift.py --test-domain object-sparse --train-pairs 128 --out runs/sparse.json

Prints the summary table and writes per-pair scores + training history as JSON. Numbers reported in the docs come
from this script; rerun it to reproduce them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from pcr_tta.pipelines import DomainShiftConfig, run_domain_shift


def main(argv: list[str] | None = None) -> None:
    defaults = DomainShiftConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(DomainShiftConfig):
        if f.name in ("model", "thresholds"):
            continue
        value = getattr(defaults, f.name)
        kind = type(value)
        if kind is bool:
            p.add_argument(f"--{f.name.replace('_', '-')}", action="store_true", default=value)
        else:
            p.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=value)
    p.add_argument("--out", type=Path, default=Path("runs/domain_shift.json"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)  # parameter initialisation of the freshly built model
    kwargs = {f.name: getattr(args, f.name) for f in dataclasses.fields(DomainShiftConfig) if hasattr(args, f.name)}
    config = DomainShiftConfig(**kwargs)
    t0 = time.perf_counter()
    report = run_domain_shift(config, progress=not args.no_progress, checkpoint_dir=args.out.with_suffix(""))
    print(f"\ntrain {config.train_domain} -> test {config.test_domain} ({config.test_pairs} pairs, "
          f"{config.num_points} points, TTA {config.tta_steps} x {config.tta_optimizer} lr {config.tta_lr})")
    print(report.table())
    print(f"training seconds: {report.train_seconds}; total {time.perf_counter() - t0:.0f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "config": dataclasses.asdict(config),
        "summaries": [dataclasses.asdict(s) for s in report.summaries],
        "scores": [s.as_row() for s in report.scores],
        "history": report.history,
        "train_seconds": report.train_seconds,
    }, indent=1, default=str))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
