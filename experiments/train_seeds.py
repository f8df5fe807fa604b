"""Train the shipped indoor recipe again with other training seeds, and export every stage for evaluation.

    python experiments/train_seeds.py --seeds 1 2                 # one process per seed is faster on 2 cores
    python experiments/train_seeds.py --seeds 1 --threads 1 --max-seconds 3600   # one sitting; rerun to resume

The recipe is `pointdsc-indoor` with only ``seed`` changed. The seed drives the weight initialisation, the
per-step augmentation and the trainers' per-item draws; the training data (domain seed 0) and the validation
split stay the same. Each run goes to ``runs/seeds/seed<S>/`` (resumable: rerun the same command). When a run has
finished, its three stages are exported to ``runs/seeds/weights/`` as ``pointdsc-indoor-s<S>-<stage>`` (float16,
with model cards, exactly as the shipped model is stored), where the ``indoor-seed<S>*`` conditions of
``experiments/results.py`` load them:

* ``-primary``: encoder + PointDSC head after primary training only (no auxiliary training: the baseline);
* ``-joint``: after joint training L_pri + L_aux (the paper's "joint auxiliary" row);
* ``-meta``: after meta-auxiliary training (what the shipped model is, for seed 0).

The weights are not committed (``runs/`` is ignored): rerunning this script makes them again. The shipped model
is seed 0; its intermediate stages were not kept, so its components are not in the ablation.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from pcr_tta.recipes import STAGES, get_recipe
from pcr_tta.training import FINAL, run_recipe
from pcr_tta.zoo import export_pretrained

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs" / "seeds"
WEIGHTS = RUNS / "weights"
RECIPE = "pointdsc-indoor"


def model_name(seed: int, stage: str) -> str:
    return f"{RECIPE}-s{seed}-{stage}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", required=True, help="training seeds (the shipped model is 0)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-seconds", type=float, default=None, help="budget of this sitting per seed")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if 0 in args.seeds:
        raise SystemExit("seed 0 is the shipped model; train other seeds")
    torch.set_num_threads(args.threads)
    unfinished = 0
    for seed in args.seeds:
        out = RUNS / f"seed{seed}"
        if not (out / FINAL).is_file():
            recipe = get_recipe(RECIPE).replace(seed=seed)
            result = run_recipe(recipe, out, resume=(out / "checkpoint.pt").is_file(), max_seconds=args.max_seconds,
                                progress=not args.no_progress)
            if not result.finished:
                print(f"seed {seed}: stopped at {result.stage} step {result.step}; rerun to resume")
                unfinished += 1
                continue
        for stage in STAGES:
            path = export_pretrained(out, model_name(seed, stage), WEIGHTS, threads=args.threads, stage=stage)
            print(f"seed {seed}: {stage} -> {path}")
    return 3 if unfinished else 0


if __name__ == "__main__":
    sys.exit(main())
