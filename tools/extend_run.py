"""Give a finished training run more training: ``python tools/extend_run.py RUN_DIR RECIPE [--dry-run]``.

For a run whose last trained stage was still improving, or that skipped later stages (e.g. the meta stage): when
what the run has done is identical in ``RECIPE`` — every stage before its last trained one, the data, the model,
the seed — and ``RECIPE`` differs only in that stage's ``steps`` (more) and ``cpu_budget_hours``, in the stages after
it (which the run left empty) and in the test-time settings (read only by the meta stage and at inference), the
checkpoint is re-labelled with ``RECIPE`` and resumed: the extra steps see the batches an uninterrupted run of
``RECIPE`` sees (the batch order depends only on the step) and the later stages are ``RECIPE``'s.

The optimizer state comes from ``checkpoint-<stage>-end.pt`` (written by ``run_recipe`` when the stage ended), so
the extension continues exactly as an uninterrupted run of ``RECIPE`` would. Runs from before that file existed
have only the empty later stage's checkpoint, which holds no optimizer: their extension starts a fresh Adam at the
stage's learning rate. The checkpoint records which (``extensions``: stage, from/to step, ``"optimizer"``:
``"kept"`` or ``"fresh"``), and so does the model card that ``pcr_tta.zoo.export_pretrained`` writes from the run.
The original checkpoint is kept as ``checkpoint.before-extend.pt``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from dataclasses import asdict
from pathlib import Path

import torch

from pcr_tta.recipes import STAGES, get_recipe
from pcr_tta.trainer import MetaAuxTrainer
from pcr_tta.training import CHECKPOINT, STAGE_CHECKPOINT, _trainer_config, build_wrapper, run_recipe

_FREE = {"steps", "cpu_budget_hours"}


def _tta_entry(recipe) -> dict:
    """The ``tta`` entry a checkpoint of ``recipe`` holds (what ``load_checkpoint`` compares the wrapper with)."""
    return MetaAuxTrainer(build_wrapper(recipe), config=_trainer_config(recipe, "meta"))._tta()


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("recipe")
    parser.add_argument("--dry-run", action="store_true", help="check and re-label only; do not train")
    args = parser.parse_args(argv)
    run, recipe = args.run, get_recipe(args.recipe)
    state = torch.load(run / CHECKPOINT, map_location="cpu", weights_only=True)
    old, new = state["recipe"], recipe.to_dict()
    cursor = state["cursor"]
    trained = [s for s in STAGES if old[s]["steps"] > 0]
    if not trained:
        raise SystemExit("the run has no trained stage to extend")
    stage = trained[-1]
    later = STAGES[STAGES.index(stage) + 1:]
    at_end = cursor["stage"] == STAGES[-1] and cursor["step"] >= old[STAGES[-1]]["steps"]
    if not at_end:
        raise SystemExit(f"the run is not finished (cursor {cursor}): finish it, then extend it")
    # What the run has done must be what RECIPE does; what it has not done yet (the empty later stages, and the
    # test-time settings, which only the meta stage and inference read) may change.
    diff = sorted(k for k in old.keys() | new.keys()
                  if k not in (stage, *later, "tta", "description") and old.get(k) != new.get(k))
    stage_diff = sorted(k for k in old[stage].keys() | new[stage].keys()
                        if k not in _FREE and old[stage].get(k) != new[stage].get(k))
    if diff or stage_diff:
        raise SystemExit(f"refused: {diff + [f'{stage}.{k}' for k in stage_diff]} differ between the run's recipe "
                         f"and {args.recipe}; only {stage}.steps / cpu_budget_hours, the stages after it and the "
                         "test-time settings may change")
    done, more = old[stage]["steps"], new[stage]["steps"]
    if more < done:
        raise SystemExit(f"{args.recipe} gives {stage} {more} steps; the run has done {done}: cannot undo steps")
    following = [s for s in later if new[s]["steps"] > 0]
    if more == done and not following:
        raise SystemExit(f"{args.recipe} adds no steps to {stage} or after it: nothing to extend")
    stage_end = run / STAGE_CHECKPOINT.format(stage=stage)
    kept = stage_end.exists()
    if more > done:
        what = f"{stage} from {done} to {more} steps ({'optimizer state kept' if kept else 'fresh optimizer'})"
    else:
        what = f"no more {stage} steps"
    then = ", ".join(f"{s} {new[s]['steps']} steps" for s in following) or "nothing"
    print(f"extending: {what}; then {then}")
    if args.dry_run:
        return 0
    shutil.copy2(run / CHECKPOINT, run / "checkpoint.before-extend.pt")
    extensions = list(state.get("extensions", []))
    if more > done:
        extensions.append({"stage": stage, "from_step": done, "to_step": more, "optimizer": "kept" if kept else "fresh"})
        if kept:
            state = torch.load(stage_end, map_location="cpu", weights_only=True)
            state.update(cursor={"stage": stage, "step": done})
        else:
            state.update(cursor={"stage": stage, "step": done}, step=done, phase=None, optimizer=None,
                         config=asdict(_trainer_config(recipe, stage)))
    else:
        first = following[0]
        state.update(cursor={"stage": first, "step": 0}, step=0, phase=None, optimizer=None,
                     config=asdict(_trainer_config(recipe, first)))
    extensions += [{"stage": s, "from_step": 0, "to_step": new[s]["steps"], "optimizer": "fresh"} for s in following]
    state.update(recipe=new, extensions=extensions, tta=_tta_entry(recipe))
    torch.save(state, run / CHECKPOINT)
    recipe.save(run / "recipe.json")
    result = run_recipe(recipe, run, resume=True, progress=True)
    print(f"{run}: finished={result.finished} at {result.stage} step {result.step}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
