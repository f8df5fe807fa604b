"""Train a shipped recipe again with other training seeds, and export every stage for evaluation.

    python experiments/train_seeds.py --seeds 1 2                 # one process per seed is faster on 2 cores
    python experiments/train_seeds.py --seeds 1 --threads 1 --max-seconds 3600   # one sitting; rerun to resume
    python experiments/train_seeds.py --recipe pointdsc-outdoor --seeds 1 --threads 1
    python experiments/train_seeds.py --recipe pointdsc-outdoor-aux --seeds 1 --threads 1   # after the line above
    python experiments/train_seeds.py --recipe dgr-outdoor --seeds 1 --threads 1

The recipe (``pointdsc-indoor`` unless ``--recipe`` says otherwise) is run with only ``seed`` changed. The seed
drives the weight initialisation, the per-step augmentation and the trainers' per-item draws; the training data
(domain seed 0) and the validation split stay the same. Each run goes to ``runs/seeds/seed<S>/`` (indoor) or
``runs/seeds/<recipe>-seed<S>/`` (resumable: rerun the same command). When a run has finished, each stage it trained
is exported to ``runs/seeds/weights/`` as ``<recipe>-s<S>-<stage>`` (float16, with model cards, exactly as the
shipped models are stored), where the ``indoor-seed<S>*`` / ``outdoor-seed<S>*`` conditions of
``experiments/results.py`` load them:

* ``-primary``: encoder + PointDSC head after primary training only (no auxiliary training: the baseline);
* ``-joint``: after joint training L_pri + L_aux (the paper's "joint auxiliary" row);
* ``-meta``: after meta-auxiliary training (what the shipped model is, for seed 0).

``pointdsc-outdoor`` trains the primary stage only (its joint and meta stages have 0 steps, as the shipped outdoor
model), so it exports ``-primary`` alone; ``pointdsc-outdoor-aux`` then adds the joint and meta stages to that
seed's finished ``pointdsc-outdoor`` run (its ``init``, as the shipped ``pointdsc-outdoor-aux`` starts from the
shipped ``pointdsc-outdoor``; here from the run's float32 ``final.pt``, there from the float16 export) and exports
``-joint`` and ``-meta``. ``dgr-outdoor`` trains its primary stage only (the shipped model is that stage, its
joint stage cut validation recall; docs/training.md), a DGR inlier network with this seed on the shipped
``pointdsc-outdoor-aux``'s encoder and auxiliary heads (its ``init``, kept frozen: so only the head's training varies
across its seeds), and its ``-primary`` export gets the shipped card's test-time settings (GlobalRegistration + ICP,
chosen on seed 0's validation run) unchanged. ``dgr-outdoor-aux`` then adds the joint and meta stages (FCGF's
descriptor loss back on) to that seed's finished ``dgr-outdoor`` run, as ``pointdsc-outdoor-aux`` does, and exports
``-joint`` and ``-meta`` with the same settings. The shipped ``pointdsc-outdoor`` run (seed 0) differs in one way a
retrained seed cannot copy: it was trained 500 steps and then extended to 1000 with a fresh Adam
(``tools/extend_run.py``), while the recipe now runs the 1000 steps with one optimizer.

Seed 0 is the shipped model, so it is not trained again, with two exceptions (:data:`SEED_ZERO`):
``--recipe dgr-outdoor-aux --seeds 0`` runs the shipped run again from the shipped ``dgr-outdoor`` (to export its
joint stage, which the shipped model does not keep; its meta export can be compared with the shipped weights), and
the training-time task ablation (:data:`ABLATIONS`, not shipped at all)::

    python experiments/train_seeds.py --recipe dgr-outdoor-aux-rec --seeds 0 1 2      # reconstruction only
    python experiments/train_seeds.py --recipe dgr-outdoor-aux-rec-cc --seeds 0 1 2   # + correspondence
    python experiments/train_seeds.py --recipe dgr-outdoor-aux-none --seeds 0 1 2     # L_pri alone (control)

Seed 0 of those starts from the shipped ``dgr-outdoor``, seeds 1 and 2 from that seed's ``dgr-outdoor`` run.

The weights are not committed (``runs/`` is ignored): rerunning this script makes them again. The shipped models
are seed 0; the indoor one's intermediate stages were not kept, so its components are not in the ablation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import torch

from pcr_tta._atomic import atomic_write
from pcr_tta.recipes import (FCGF_OFFICIAL_WIDTHS, MID_INDOOR_WIDTHS, STAGES, TrainingRecipe, get_recipe,
                             with_aux_tasks, with_fcgf_widths)
from pcr_tta.training import FINAL, run_recipe
from pcr_tta.zoo import available, export_pretrained, model_card, pretrained

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs" / "seeds"
WEIGHTS = RUNS / "weights"
#: The training-time task ablation (issue 11): ``dgr-outdoor-aux`` trained with fewer auxiliary tasks
#: (:func:`pcr_tta.recipes.with_aux_tasks`), and a control with none (``()``: ``L_aux`` at weight 0 in both stages
#: and no inner steps, so the same schedule of ``L_pri`` steps without any auxiliary task). Not shipped: seed 0 is
#: trained here too, from the shipped ``dgr-outdoor``.
ABLATIONS: dict[str, tuple[str, tuple[str, ...]]] = {
    "dgr-outdoor-aux-none": ("dgr-outdoor-aux", ()),
    "dgr-outdoor-aux-rec": ("dgr-outdoor-aux", ("reconstruction",)),
    "dgr-outdoor-aux-rec-cc": ("dgr-outdoor-aux", ("reconstruction", "correspondence")),
}
#: The encoder's width (issue 8: "say which size you chose and why, accuracy vs time, measured"): ``pointdsc-indoor``'s
#: primary stage with FCGF's widths changed and nothing else (the same pairs, steps, head and seed). ``-half`` halves
#: every width of the recipe's (16, 32, 64, 64) / (32, 32, 32, 64); ``-fcgf`` is FCGF's official (32, 64, 128, 256)
#: / (64, 64, 64, 128). Primary stage only: the comparison is with the recipe's own primary-stage seeds. ``-mid``
#: (3.5 M encoder parameters, 7.5 MB of float16 weights) is the widest that fits the 30 MiB weights budget beside the
#: models already shipped, after the official widths (8.8 M, 18 MB) beat the recipe's and did not fit.
WIDTHS: dict[str, tuple[tuple[int, int, int, int], tuple[int, int, int, int]]] = {
    "pointdsc-indoor-half": ((8, 16, 32, 32), (16, 16, 16, 32)),
    "pointdsc-indoor-mid": MID_INDOOR_WIDTHS,
    "pointdsc-indoor-fcgf": FCGF_OFFICIAL_WIDTHS,
}
#: Low-overlap training (issue 11's low-overlap condition): the shipped ``pointdsc-indoor`` (its ``init``, every
#: module) trained further through the three stages on ``indoor-varied`` with the overlap drawn from 10-90 % instead
#: of 30-90 % and nothing else changed (scenes, view changes, augmentation, head, TTA). The primary stage is a
#: fine-tune: 300 steps at a third of the recipe's learning rate. Not shipped (the weights budget is full), so seed 0
#: is trained here; every seed starts from the shipped weights, so the seed varies the fine-tune's draws only.
OVERLAPS: dict[str, dict[str, Any]] = {"pointdsc-indoor-lo": {"overlap_range": (0.1, 0.9)}}
RECIPES = ("pointdsc-indoor", "pointdsc-outdoor", "pointdsc-outdoor-aux", "dgr-outdoor", "dgr-outdoor-aux",
           *ABLATIONS, *WIDTHS, *OVERLAPS)
#: A recipe that continues another's run of the same seed (its ``init``); for seed 0, the shipped model.
CONTINUES = {"pointdsc-outdoor-aux": "pointdsc-outdoor", "dgr-outdoor-aux": "dgr-outdoor",
             **{name: "dgr-outdoor" for name in ABLATIONS}}
#: A recipe whose shipped model is one of its stages: its seeds train up to that stage only.
SHIPPED_STAGE = {"dgr-outdoor": "primary", **{name: "primary" for name in WIDTHS}}
#: Recipes whose exports take the shipped model's card ``test_time`` settings (chosen on seed 0's validation runs,
#: not chosen again per seed): DGR's refinements, which training never runs.
SHIPPED_TEST_TIME = ("dgr-outdoor", "dgr-outdoor-aux", *ABLATIONS)
#: Recipes whose seed 0 may be trained here too: from the shipped model it continues, so seed 0 is the shipped run
#: again (its stages the shipped model does not keep, e.g. ``dgr-outdoor-aux``'s joint stage), or not shipped at all.
SEED_ZERO = ("dgr-outdoor-aux", *ABLATIONS, *OVERLAPS)


def base_recipe(name: str) -> str:
    """The shipped recipe ``name`` is (itself, or the recipe an ablation or a width variant varies)."""
    if name in WIDTHS or name in OVERLAPS:
        return "pointdsc-indoor"
    return ABLATIONS[name][0] if name in ABLATIONS else name


def get_training_recipe(name: str) -> TrainingRecipe:
    """A recipe of :data:`RECIPES`: a built-in one, or an ablation of :data:`ABLATIONS` or a width variant of
    :data:`WIDTHS` or a low-overlap variant of :data:`OVERLAPS` built from its base."""
    if name in WIDTHS:
        recipe = get_recipe(base_recipe(name))
        channels, tr_channels = WIDTHS[name]
        return with_fcgf_widths(recipe, WIDTHS[name], name,
                                f"{recipe.name} with FCGF widths {channels} / {tr_channels} (primary stage only)")
    if name in OVERLAPS:
        recipe = get_recipe(base_recipe(name))
        return recipe.replace(
            name=name, init=recipe.name, init_modules=(),
            description=f"{recipe.name} trained further at 10-90 % overlap ({OVERLAPS[name]})",
            domain=dataclasses.replace(recipe.domain, overrides={**recipe.domain.overrides, **OVERLAPS[name]}),
            primary=dataclasses.replace(recipe.primary, steps=300, lr=recipe.primary.lr / 3, val_every=100,
                                        cpu_budget_hours=0.3))
    if name not in ABLATIONS:
        return get_recipe(name)
    base, tasks = ABLATIONS[name]
    recipe = get_recipe(base)
    if tasks:
        return with_aux_tasks(recipe, tasks, name=name)
    return recipe.replace(
        name=name, description=f"{recipe.name} without auxiliary tasks: L_pri alone on the same schedule (control)",
        joint=dataclasses.replace(recipe.joint, aux_weight=0.0),
        meta=dataclasses.replace(recipe.meta, aux_weight=0.0, inner_steps=0),
        tta=dataclasses.replace(recipe.tta, steps=0))


def compare_with_shipped(card_path: Path, name: str) -> dict[str, Any]:
    """Seed 0 of a shipped recipe trained again: how many of its exported tensors equal the shipped model's, bit for
    bit (a reproducibility check of the shipped run). Recorded in the export's card as ``reproduces``."""
    ours = pretrained(card_path.stem, directory=card_path.parent).state_dict()
    theirs = pretrained(name).state_dict()
    same = {"model": name, "tensors": len(theirs),
            "equal": sum(k in ours and ours[k].dtype == v.dtype and torch.equal(ours[k], v) for k, v in theirs.items())}
    _set_card_field(card_path, "reproduces", same)
    return same


def _set_card_field(card_path: Path, key: str, value: Any) -> None:
    """Rewrite an exported model card with one top-level field set (atomically, in the exporter's JSON layout)."""
    card = json.loads(card_path.read_text())
    card[key] = value
    with atomic_write(card_path, "w") as fh:
        fh.write(json.dumps(card, indent=2, sort_keys=True) + "\n")


def model_name(seed: int, stage: str, recipe: str = RECIPES[0]) -> str:
    return f"{recipe}-s{seed}-{stage}"


def run_dir(seed: int, recipe: str = RECIPES[0]) -> Path:
    # The indoor runs predate --recipe; their folder name is kept so earlier runs resume.
    return RUNS / (f"seed{seed}" if recipe == RECIPES[0] else f"{recipe}-seed{seed}")


def up_to(recipe: TrainingRecipe, stage: str) -> TrainingRecipe:
    """The recipe with the stages after ``stage`` given 0 steps."""
    later = STAGES[STAGES.index(stage) + 1:]
    return recipe.replace(**{s: dataclasses.replace(getattr(recipe, s), steps=0) for s in later})


def shipped_test_time(card_path: Path, recipe: str) -> None:
    """Give a retrained export the shipped model's test-time settings (see :data:`SHIPPED_TEST_TIME`)."""
    recipe = base_recipe(recipe)
    shipped = model_card(recipe)["test_time"]
    _set_card_field(card_path, "test_time", {
        "settings": shipped["settings"], "split": shipped["split"],
        "chosen_by": f"the shipped {recipe} (training seed 0): {shipped['chosen_by']}",
        "why": "the shipped model's settings, applied unchanged to a retrained seed"})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", required=True, help="training seeds (the shipped model is 0)")
    ap.add_argument("--recipe", choices=RECIPES, default=RECIPES[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-seconds", type=float, default=None, help="budget of this sitting per seed")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if 0 in args.seeds and args.recipe not in SEED_ZERO:
        raise SystemExit("seed 0 is the shipped model; train other seeds")
    torch.set_num_threads(args.threads)
    unfinished = 0
    for seed in args.seeds:
        out = run_dir(seed, args.recipe)
        recipe = get_training_recipe(args.recipe).replace(seed=seed)
        if args.recipe in CONTINUES and seed != 0:  # seed 0 continues the shipped model, the recipe's own init
            init = run_dir(seed, CONTINUES[args.recipe]) / FINAL
            if not init.is_file():
                raise SystemExit(f"seed {seed}: {args.recipe} continues {CONTINUES[args.recipe]}'s run, which has "
                                 f"not finished ({init} is missing): train --recipe {CONTINUES[args.recipe]} first")
            recipe = recipe.replace(init=str(init))
        if args.recipe in SHIPPED_STAGE:
            recipe = up_to(recipe, SHIPPED_STAGE[args.recipe])
        if not (out / FINAL).is_file():
            result = run_recipe(recipe, out, resume=(out / "checkpoint.pt").is_file(), max_seconds=args.max_seconds,
                                progress=not args.no_progress)
            if not result.finished:
                print(f"seed {seed}: stopped at {result.stage} step {result.step}; rerun to resume")
                unfinished += 1
                continue
        for stage in (s for s in STAGES if getattr(recipe, s).steps > 0):
            path = export_pretrained(out, model_name(seed, stage, args.recipe), WEIGHTS, threads=args.threads,
                                     stage=stage)
            if args.recipe in SHIPPED_TEST_TIME:
                shipped_test_time(path.with_suffix(".json"), args.recipe)
            print(f"seed {seed}: {stage} -> {path}")
            if seed == 0 and args.recipe in available() and model_card(args.recipe).get("stage") == stage:
                same = compare_with_shipped(path.with_suffix(".json"), args.recipe)
                print(f"seed {seed}: {stage} export equals the shipped {args.recipe} in {same['equal']} of "
                      f"{same['tensors']} tensors")
    return 3 if unfinished else 0


if __name__ == "__main__":
    sys.exit(main())
