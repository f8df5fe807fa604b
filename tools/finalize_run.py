"""Finish a training run under a recipe that ends earlier: ``python tools/finalize_run.py RUN_DIR RECIPE``.

For a run whose later stages should not happen (they diverged, or there is no time for them): when every stage the
run has completed is identical in ``RECIPE`` and in the run's own recipe, the run's checkpoint is re-labelled with
``RECIPE`` and resumed, so the remaining stages are ``RECIPE``'s (typically 0 steps) and ``final.pt`` is written.
Refused when a completed stage, the data, model or TTA settings differ: the weights would not be what ``RECIPE``
trains. The original checkpoint is kept as ``checkpoint.before-finalize.pt``. A completed joint / meta stage whose
normalisation statistics were not yet re-estimated (runs from before ``pcr_tta.training.recalibrate_norm``) gets
that re-estimation, on the same pairs ``run_recipe`` now uses, and a validation record of the result.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import torch

from pcr_tta.recipes import STAGES, get_recipe
from pcr_tta.training import (
    CHECKPOINT,
    FINAL,
    RECALIBRATED_STAGES,
    _Data,
    _save_weights,
    load_trained,
    recalibrate_norm,
    recalibration_pairs,
    run_recipe,
    validate,
)


def main(argv: list[str]) -> int:
    run, recipe = Path(argv[0]), get_recipe(argv[1])
    state = torch.load(run / CHECKPOINT, map_location="cpu", weights_only=True)
    old = state["recipe"]
    new = recipe.to_dict()
    cursor = state["cursor"]
    done = STAGES[: STAGES.index(cursor["stage"]) + (cursor["step"] >= old[cursor["stage"]]["steps"])]
    same = ["format", "name", "domain", "model", "tta", "seed", *done]
    diff = [k for k in same if old.get(k) != new.get(k)]
    if cursor["step"] not in (0, old[cursor["stage"]]["steps"]):
        raise SystemExit(f"the run is inside stage {cursor['stage']!r} (step {cursor['step']}): finish that stage first")
    if diff:
        raise SystemExit(f"refused: {diff} differ between the run's recipe and {argv[1]}")
    shutil.copy2(run / CHECKPOINT, run / "checkpoint.before-finalize.pt")
    state["recipe"] = new
    torch.save(state, run / CHECKPOINT)
    recipe.save(run / "recipe.json")
    result = run_recipe(recipe, run, resume=True, progress=False)
    if any(s in RECALIBRATED_STAGES for s in done) and not state.get("norm_recalibrated"):
        # A run that ended its joint/meta stage before run_recipe re-estimated normalisation statistics gets the
        # same re-estimation (same pairs) now, and a validation record of the result.
        wrapper, _ = load_trained(run / FINAL)
        data = _Data(recipe, run)
        recalibrate_norm(wrapper, recalibration_pairs(recipe, data.train))
        record = {"stage": done[-1], "step": recipe.stage(done[-1]).steps, "global_step": None,
                  **validate(wrapper, data.val, recipe.domain.thresholds), "note": "norm statistics re-estimated"}
        _save_weights(run / FINAL, recipe, wrapper, record)
        print(f"re-estimated normalisation statistics: validation RR {record['recall']:.3f}")
    print(f"{run}: finished={result.finished} (completed stages {done}, tta settings of {recipe.name})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
