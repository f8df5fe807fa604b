"""Generate docs/api.md from the public docstrings (``python tools/gen_api_docs.py``; a test checks it is current)."""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "docs" / "api.md"

SECTIONS = [
    ("Protocol and results", "pcr_tta", ["RegistrationModel", "RegistrationResult", "RegistrationPair", "inlier_labels"]),
    ("Test-time adaptation", "pcr_tta", ["TTAWrapper", "TTADiagnostics", "Adaptation"]),
    ("Training", "pcr_tta", ["MetaAuxTrainer", "TrainerConfig"]),
    ("Pretrained models", "pcr_tta.zoo", ["pretrained", "available", "model_card", "export_pretrained",
                                          "weights_dir", "PretrainedIntegrityError"]),
    ("Training recipes", "pcr_tta.recipes", ["TrainingRecipe", "get_recipe"]),
    ("Training runs", "pcr_tta.training", ["run_recipe", "RunResult", "load_trained"]),
    ("Auxiliary tasks", "pcr_tta.auxiliary", ["AuxiliaryTask", "AuxContext", "Reconstruction", "BYOL",
                                             "CorrespondenceClassification", "InlierEntropy", "LossBalancer", "register_task",
                                             "build_task", "available_tasks", "EncodingCache", "cache_level"]),
    ("Shared inner loop", "pcr_tta.functional", ["inner_loop", "InnerLoopConfig", "InnerLoopResult", "call_method"]),
    ("Geometry", "pcr_tta.geometry", ["apply_transform", "inverse_transform", "compose_transforms", "make_transform",
                                      "random_rotation", "random_translation", "random_transform",
                                      "weighted_procrustes", "pairwise_distances"]),
    ("Metrics", "pcr_tta.metrics", ["rotation_error", "translation_error", "registration_recall",
                                    "registration_success", "RecallThresholds"]),
    ("Matching", "pcr_tta.matching", ["match_features", "nearest_neighbors", "mutual_nearest_neighbors"]),
    ("Reference model", "pcr_tta.models.reference", ["ReferenceModel", "ReferenceConfig"]),
    ("Evaluation", "pcr_tta.evaluation", ["score_method", "summarize", "format_table"]),
    ("Multiway registration", "pcr_tta.multiway", ["synthetic_trajectory", "Trajectory", "multiway_register",
                                                   "MultiwayResult", "MultiwayEdge", "absolute_trajectory_error",
                                                   "TrajectoryError"]),
    ("Runtime (process-wide, opt-in)", "pcr_tta.runtime", ["tune_malloc"]),
]


def _doc(obj) -> str:
    return inspect.cleandoc(obj.__doc__ or "(undocumented)")


def render() -> str:
    lines = ["# API reference", "", "Generated from the docstrings by `tools/gen_api_docs.py`; conventions in "
             "[concepts.md](concepts.md). Shapes are `(N, 3)` float metres, transforms 4x4 `T_target_source`.", ""]
    for title, module_name, names in SECTIONS:
        module = importlib.import_module(module_name)
        lines += [f"## {title}", ""]
        for name in names:
            obj = getattr(module, name)
            try:
                sig = str(inspect.signature(obj))
            except (TypeError, ValueError):
                sig = ""
            kind = "class" if inspect.isclass(obj) else "def"
            lines += [f"### `{module_name}.{name}`", "", "```python", f"{kind} {name}{sig}", "```", "", _doc(obj), ""]
            if inspect.isclass(obj):
                for meth_name, meth in inspect.getmembers(obj, inspect.isfunction):
                    if meth_name.startswith("_") or meth.__qualname__.split(".")[0] != obj.__name__:
                        continue
                    if not meth.__doc__:
                        continue
                    first = inspect.cleandoc(meth.__doc__).split("\n\n")[0].replace("\n", " ")
                    lines.append(f"* `{meth_name}{inspect.signature(meth)}` — {first}")
                lines.append("")
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    OUT.write_text(render())
    print(f"wrote {OUT}", file=sys.stderr)
