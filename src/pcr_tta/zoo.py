"""The model zoo: ``pcr_tta.pretrained("pointdsc-indoor")`` returns a shipped model as a ready :class:`~pcr_tta.TTAWrapper`.

Each shipped model is two files inside the package, under ``pcr_tta/weights/``:

* ``<name>.pt``: the trained wrapper's state dict (floating-point tensors stored as float16 to keep the wheel
  small, restored to float32 on load) and the :class:`~pcr_tta.recipes.TrainingRecipe` that built and trained it;
* ``<name>.json``: the model card: what it was trained on and how (recipe, its fingerprint, the commit, the CPU
  cost of each stage, the last validation), the file's sha256 and size, and the evaluation that
  ``experiments/pretrained_eval.py`` measured on held-out synthetic pairs and the real samples.

:func:`pretrained` checks the sha256 before it reads the weights, rebuilds the recipe's wrapper (encoder, head,
auxiliary heads, loss balancer and the test-time settings it was meta-trained with) and loads the weights strictly.
:func:`export_pretrained` writes the two files from a :func:`~pcr_tta.training.run_recipe` output folder.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import subprocess
import time
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from ._atomic import atomic_write

__all__ = ["pretrained", "available", "model_card", "export_pretrained", "weights_dir", "PretrainedIntegrityError"]

_FORMAT = "pcr_tta.pretrained/1"

#: The models the wheel ships (``<name>.pt`` + ``<name>.json`` in :func:`weights_dir`). The method registry
#: (:mod:`pcr_tta.methods`, the CLI's ``--method``) lists them from here, so a checkout without the weights still
#: names them; a test checks this list against the weights folder.
SHIPPED_MODELS = ("pointdsc-indoor", "pointdsc-indoor-mid", "pointdsc-outdoor", "pointdsc-outdoor-aux",
                  "pointdsc-outdoor-yaw", "dhvr-indoor", "dhvr-outdoor", "dgr-outdoor", "dgr-outdoor-aux")


class PretrainedIntegrityError(ValueError):
    """A shipped weight file is missing, truncated or does not match the sha256 of its model card."""


def weights_dir() -> Path:
    """The folder holding the shipped ``<name>.pt`` / ``<name>.json`` pairs (inside the installed package)."""
    return Path(str(resources.files("pcr_tta") / "weights"))


def available(directory: str | os.PathLike | None = None) -> list[str]:
    """Names of the shipped models (those with a model card), sorted."""
    folder = Path(directory) if directory is not None else weights_dir()
    return sorted(p.stem for p in folder.glob("*.json")) if folder.is_dir() else []


def _paths(name: str, directory: str | os.PathLike | None) -> tuple[Path, Path]:
    if not isinstance(name, str) or not name:
        raise TypeError(f"model name must be a non-empty string, got {name!r}")
    folder = Path(directory) if directory is not None else weights_dir()
    names = available(folder)
    if name not in names:
        raise ValueError(f"no pretrained model {name!r}; available: {names or 'none (no weights in ' + str(folder) + ')'}")
    return folder / f"{name}.pt", folder / f"{name}.json"


def model_card(name: str, directory: str | os.PathLike | None = None) -> dict[str, Any]:
    """The model card of ``name`` (a dict: ``name``, ``recipe``, ``training``, ``sha256``, ``evaluation``, ...)."""
    _, card_path = _paths(name, directory)
    try:
        return json.loads(card_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PretrainedIntegrityError(f"model card {card_path} is unreadable: {exc}") from exc


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def pretrained(name: str, device: str | torch.device = "cpu", *, directory: str | os.PathLike | None = None,
               **overrides: Any):
    """A shipped model as a ready :class:`~pcr_tta.TTAWrapper` (eval mode), e.g. ``pretrained("pointdsc-indoor")``.

    Args:
        name: one of :func:`available` (``"pointdsc-indoor"``: 3DMatch-like RGB-D scans, 5 cm voxels;
            ``"pointdsc-indoor-mid"``: the same recipe with a wider FCGF (3.5 M encoder parameters against 1.3 M),
            more accurate indoors at a little more time per pair, TTA on;
            ``"pointdsc-outdoor"``: KITTI-like LiDAR sweeps, 30 cm voxels, primary training only, TTA off;
            ``"pointdsc-outdoor-aux"``: the same model after joint and meta-auxiliary training, TTA on;
            ``"dhvr-indoor"``: ``pointdsc-indoor``'s encoder with a trained DHVR Hough-voting head, TTA on;
            ``"dgr-outdoor"``: ``pointdsc-outdoor-aux``'s encoder with a trained DGR inlier network, TTA on, and
            upstream's GlobalRegistration and ICP refinements after weighted Procrustes; ``"dgr-outdoor-aux"``:
            ``dgr-outdoor`` after joint and meta-auxiliary training, FCGF's descriptor loss kept, same refinements);
            ``"dhvr-outdoor"``: ``pointdsc-outdoor-aux``'s encoder with a trained DHVR head, TTA on;
            ``"pointdsc-outdoor-yaw"``: ``pointdsc-outdoor`` fine-tuned on sweeps turned by a uniform random
            heading, for LiDAR pairs in any relative heading at one registration per pair, TTA off).
        device: where the wrapper lives.
        directory: read the files from here instead of the package (for exported, not yet shipped models).
        **overrides: test-time settings to change on the returned wrapper: :class:`~pcr_tta.InnerLoopConfig`
            fields (e.g. ``steps=0`` for plain inference, ``lr=1e-4``), ``norm`` / ``accept`` /
            ``divergence_ratio`` / ``early_exit`` / ``rotation_search`` (e.g. ``"yaw:8"`` for scans whose relative
            rotation about the up axis is unknown; see :class:`~pcr_tta.TTAWrapper`) and the model's
            :data:`MODEL_SETTINGS` (``max_correspondences``: the cap on matches kept, best feature distance first;
            DHVR's ``max_bins``; DGR's ``global_refine`` and ``icp_refine``). The defaults are the
            card's ``test_time`` settings where it has them (chosen on the validation split after training), else
            the recipe's.

    Returns:
        The :class:`~pcr_tta.TTAWrapper`; its recipe is ``wrapper.recipe`` and its card ``wrapper.model_card``.

    Raises:
        ValueError: unknown name (the message lists the available ones), unknown override, or a ``device``
            that is not ``cpu`` / ``cuda[:N]`` or is CUDA where torch has none.
        PretrainedIntegrityError: the weight file is missing or its sha256 differs from the card's.
    """
    from .recipes import TrainingRecipe
    from .training import _check_device, build_wrapper

    device = _check_device(device)  # before any file is read: "cuda" on a CPU-only torch says so plainly
    weights_path, _ = _paths(name, directory)
    card = model_card(name, directory)
    if not weights_path.is_file():
        raise PretrainedIntegrityError(f"weights of {name!r} are missing: {weights_path}")
    digest = file_sha256(weights_path)
    if digest != card.get("sha256"):
        raise PretrainedIntegrityError(f"{weights_path} has sha256 {digest}, its model card says {card.get('sha256')}: "
                                       "the file is corrupt or was replaced; reinstall pcr-tta")
    state = torch.load(weights_path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        raise PretrainedIntegrityError(f"{weights_path} is not a pcr-tta pretrained file")
    recipe = TrainingRecipe.from_dict(state["recipe"])
    wrapper = build_wrapper(recipe, "cpu")
    reference = wrapper.state_dict()
    weights = {k: (v.to(reference[k].dtype) if k in reference and v.is_floating_point() else v)
               for k, v in state["state_dict"].items()}
    wrapper.load_state_dict(weights, strict=True)
    # The card's test-time settings (chosen on the validation split after training, see its "test_time" entry)
    # replace the recipe's; the caller's overrides come last.
    shipped = dict((card.get("test_time") or {}).get("settings") or {})
    with_settings(wrapper, {**shipped, **overrides}, f"pretrained({name!r})")
    wrapper.recipe = recipe
    wrapper.model_card = card
    return wrapper.to(device).eval()


#: Wrapper attributes (not :class:`~pcr_tta.InnerLoopConfig` fields) that :func:`with_settings` may change.
WRAPPER_SETTINGS = ("norm", "accept", "divergence_ratio", "early_exit", "rotation_search")
#: Settings of the wrapped registration model that :func:`with_settings` may change, inference-time trade-offs of
#: time against recall: ``max_correspondences``, the cap on correspondences kept by matching (best feature distance
#: first), and ``max_bins``, how many of the most-voted Hough bins DHVR's refiner runs its network on (the others
#: keep their vote-count score; its k-NN graph costs O(max_bins²)), and DGR's two refinements of its
#: weighted-Procrustes pose, ``global_refine`` (DGR's robust GlobalRegistration) and ``icp_refine`` (point-to-point
#: ICP), both on in upstream's ``register`` and off in training.
MODEL_SETTINGS = ("max_correspondences", "max_bins", "global_refine", "icp_refine")
#: The switches among them: settings of a DGR model's :class:`~pcr_tta.backbones.dgr.DGRConfig`.
_DGR_SWITCHES = ("global_refine", "icp_refine")


def _check_max_correspondences(wrapper, value: Any) -> None:
    if not hasattr(wrapper.model, "max_correspondences"):
        raise ValueError(f"{type(wrapper.model).__name__} has no max_correspondences setting")
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 3):
        raise ValueError(f"max_correspondences must be an integer >= 3 or None, got {value!r}")


def _check_max_bins(wrapper, value: Any) -> None:
    if not hasattr(getattr(wrapper.model, "refiner", None), "max_bins"):
        raise ValueError(f"{type(wrapper.model).__name__} has no Hough refiner with a max_bins setting")
    if isinstance(value, bool) or not isinstance(value, int) or value < 2:
        raise ValueError(f"max_bins must be an integer >= 2, got {value!r}")


def _check_dgr_switch(wrapper, name: str, value: Any) -> None:
    if not hasattr(getattr(wrapper.model, "config", None), name):
        raise ValueError(f"{type(wrapper.model).__name__} has no {name} setting (DGR models have)")
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False, got {value!r}")


def with_settings(wrapper, overrides: dict[str, Any], what: str):
    """Replace test-time settings of ``wrapper`` (validated): :class:`~pcr_tta.InnerLoopConfig` fields (``steps``,
    ``lr``, ``optimizer``, ``grad_clip``, ...), the wrapper's ``norm`` / ``accept`` / ``divergence_ratio`` /
    ``early_exit`` / ``rotation_search`` and the model's :data:`MODEL_SETTINGS` (``max_correspondences``, ``max_bins``, ``global_refine``,
    ``icp_refine``).
    ``ValueError`` naming ``what`` for a setting that does not exist or an invalid value."""
    if overrides:
        config_keys = {f.name for f in dataclasses.fields(wrapper.config)}
        known = config_keys | set(WRAPPER_SETTINGS) | set(MODEL_SETTINGS)
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown test-time setting(s) {unknown} for {what}; valid: {sorted(known)}")
        from .wrapper import (_check_accept_rule, _check_divergence_ratio, _check_early_exit, _check_norm_policy,
                              _check_rotation_search)

        checks = {"norm": _check_norm_policy, "accept": _check_accept_rule,
                  "divergence_ratio": _check_divergence_ratio, "early_exit": _check_early_exit,
                  "rotation_search": _check_rotation_search,
                  "max_correspondences": lambda value: _check_max_correspondences(wrapper, value),
                  "max_bins": lambda value: _check_max_bins(wrapper, value),
                  **{name: functools.partial(_check_dgr_switch, wrapper, name) for name in _DGR_SWITCHES}}
        for key in (*WRAPPER_SETTINGS, *MODEL_SETTINGS):
            if key in overrides:
                try:
                    checks[key](overrides[key])
                except ValueError as exc:
                    raise ValueError(f"{what}: {exc}") from None
        config = {k: v for k, v in overrides.items() if k in config_keys}
        if config:
            wrapper.config = dataclasses.replace(wrapper.config, **config)
        for key in WRAPPER_SETTINGS:
            if key in overrides:
                setattr(wrapper, key, overrides[key])
        if "max_correspondences" in overrides:
            wrapper.model.max_correspondences = overrides["max_correspondences"]
        if "max_bins" in overrides:
            wrapper.model.refiner.max_bins = overrides["max_bins"]
        switches = {k: overrides[k] for k in _DGR_SWITCHES if k in overrides}
        if switches:
            wrapper.model.config = dataclasses.replace(wrapper.model.config, **switches)
    return wrapper


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _training_summary(run_dir: Path, stages_kept: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Per-stage steps, pairs and measured seconds from ``metrics.csv``; the validation records (only the stages
    ``stages_kept``, when given)."""
    import csv

    stages: dict[str, dict[str, float]] = {}
    with open(run_dir / "metrics.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            if stages_kept is not None and row["stage"] not in stages_kept:
                continue
            s = stages.setdefault(row["stage"], {"steps": 0, "pairs": 0, "seconds": 0.0})
            s["steps"] += 1
            s["pairs"] += int(float(row["pairs"]))
            s["seconds"] += float(row["seconds"])
    for s in stages.values():
        s["seconds"] = round(s["seconds"], 1)
    val = []
    if (run_dir / "validation.csv").exists():
        with open(run_dir / "validation.csv", newline="") as fh:
            val = [dict(r) for r in csv.DictReader(fh) if stages_kept is None or r["stage"] in stages_kept]
    return {"stages": stages, "validation": val}


def _init_summary(recipe) -> dict[str, Any] | None:
    """What a run that started from ``recipe.init`` started from: the weights' sha256 (read at export) and, for a
    shipped model, its own training cost, so a card counts every CPU second behind its weights. ``modules``: the
    parts taken from it (``recipe.init_modules``; ``["all"]`` when the whole wrapper was)."""
    if not recipe.init:
        return None
    modules = list(recipe.init_modules) or ["all"]
    if recipe.init in available():
        card = model_card(recipe.init)
        return {"model": recipe.init, "sha256": card["sha256"], "modules": modules, "training": card.get("training")}
    return {"path": str(recipe.init), "sha256": file_sha256(recipe.init) if Path(recipe.init).is_file() else None,
            "modules": modules}


def export_pretrained(run_dir: str | os.PathLike, name: str, out_dir: str | os.PathLike | None = None, *,
                      threads: int | None = None, stage: str | None = None) -> Path:
    """Write ``<name>.pt`` (float16) and ``<name>.json`` (model card) from a finished training run folder.

    Args:
        run_dir: a :func:`~pcr_tta.training.run_recipe` folder with ``final.pt`` and ``metrics.csv``.
        name: the model's name.
        out_dir: destination (default: the package's weights folder).
        threads: torch threads the run used (recorded on the card, so its CPU hours can be read).
        stage: export the weights at the end of this stage (``"primary"``, ``"joint"`` or ``"meta"``: the run's
            ``<stage>-end.pt``, e.g. for component ablations) instead of the finished run's ``final.pt``; the
            card then counts the training cost of the stages up to it only and records ``"stage"``.

    Returns:
        The path of the weight file.
    """
    from .recipes import STAGES
    from .training import FINAL, STAGE_END, load_trained

    run = Path(run_dir)
    kept: tuple[str, ...] | None = None
    source = run / FINAL
    if stage is not None:
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        kept = STAGES[: STAGES.index(stage) + 1]
        source = run / STAGE_END.format(stage=stage)
        if not source.is_file():
            raise ValueError(f"{run} has no {source.name}: stage {stage!r} has not finished in this run")
    wrapper, recipe = load_trained(source)
    extensions = torch.load(source, map_location="cpu", weights_only=True).get("extensions", [])
    if kept is not None:
        extensions = [e for e in extensions if e.get("stage") in kept]
    state = {k: (v.detach().to(torch.float16) if v.is_floating_point() else v.detach())
             for k, v in wrapper.state_dict().items()}
    out = Path(out_dir) if out_dir is not None else weights_dir()
    out.mkdir(parents=True, exist_ok=True)
    weights_path = out / f"{name}.pt"
    with atomic_write(weights_path, "wb") as fh:
        torch.save({"format": _FORMAT, "name": name, "recipe": recipe.to_dict(), "state_dict": state}, fh)
    card_path = out / f"{name}.json"
    old = json.loads(card_path.read_text()) if card_path.exists() else {}
    card = {
        "name": name,
        "format": _FORMAT,
        "description": recipe.description,
        "recipe_name": recipe.name,
        "recipe_fingerprint": recipe.fingerprint(),
        "recipe": recipe.to_dict(),
        "commit": _git_commit(),
        "exported": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "parameters": sum(v.numel() for v in state.values() if v.is_floating_point()),
        "storage": "float16 (restored to float32 on load)",
        "bytes": weights_path.stat().st_size,
        "sha256": file_sha256(weights_path),
        "stage": stage or "final",
        "training": {"threads": threads, **_training_summary(run, kept), "init": _init_summary(recipe),
                     # Stages given more steps after they ended, optimizer kept or fresh (tools/extend_run.py).
                     "extensions": extensions,
                     "data": f"synthetic domain {recipe.domain.name!r} only ({recipe.domain.train_pairs} pairs, seed "
                             f"{recipe.domain.train_seed}); no real scan was used for training"},
        # Filled by experiments/pretrained_eval.py; kept across re-exports until it runs again.
        "evaluation": old.get("evaluation"),
        # Test-time settings chosen after training (pretrained() applies them over the recipe's); kept likewise.
        "test_time": old.get("test_time"),
    }
    with atomic_write(card_path, "w") as fh:
        fh.write(json.dumps(card, indent=2, sort_keys=True) + "\n")
    return weights_path
