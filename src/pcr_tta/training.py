"""Run a :class:`~pcr_tta.recipes.TrainingRecipe`: three resumable stages, metrics, curves and validation.

:func:`run_recipe` trains ``primary`` -> ``joint`` -> ``meta`` (:data:`~pcr_tta.recipes.STAGES`) with
:class:`~pcr_tta.MetaAuxTrainer` and writes into ``out_dir``:

* ``checkpoint.pt``: the trainer state (weights, optimizer, EMA, step) of the current stage plus the recipe, a
  ``cursor`` ``{"stage", "step"}``, every metrics row and every validation record. Saved atomically every
  ``checkpoint_every`` steps, after each stage and when a sitting stops (``max_seconds`` / ``max_steps``), so a
  killed run loses at most ``checkpoint_every`` steps and a resumed run continues from the cursor;
* ``recipe.json``: the recipe;
* ``metrics.csv``: one row per optimisation step (stage, step, losses, gradient norm, pairs, seconds, lambdas);
* ``validation.csv``: registration recall on the fixed validation split (``domain.val_pairs`` pairs of seed
  ``domain.val_seed``), every ``val_every`` steps and after each stage;
* ``loss_curve.png``: losses per step and validation recall;
* ``primary-end.pt`` / ``joint-end.pt`` / ``meta-end.pt``: the weights at the end of each stage, with that stage's
  validation (a later stage that goes wrong cannot destroy an earlier stage's result; :func:`load_trained` reads
  them);
* ``checkpoint-primary-end.pt`` / ...: the full trainer state at the end of each trained stage (optimizer
  included), so a stage can later be given more steps as if it had never ended (``tools/extend_run.py``);
* ``final.pt``: after the last stage, the trained :class:`~pcr_tta.TTAWrapper` state dict with the recipe and the
  final validation (load it with :func:`load_trained`).

Determinism: batch ``s`` of a stage is the training pool items ``(s * batch_size + j) mod train_pairs``, its
augmentation is drawn from a generator seeded by ``(seed, stage, s, j)``, and the trainer seeds its per-item draws
from its step; so a run stopped and resumed from its checkpoint ends with the weights an uninterrupted run has.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import shutil
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ._atomic import atomic_write
from .geometry import InsufficientPointsError
from .metrics import PRESETS, rotation_error, translation_error
from .recipes import STAGES, ModelSpec, StageSpec, TrainingRecipe, TTASpec, get_recipe
from .trainer import MetaAuxTrainer, TrainerConfig
from .types import RegistrationPair
from .wrapper import TTAWrapper

__all__ = ["run_recipe", "RunResult", "build_wrapper", "training_batch", "augment_pair", "validate",
           "load_trained", "recalibrate_norm", "recalibration_pairs"]

_RUN_FORMAT = "pcr_tta.training/1"
CHECKPOINT = "checkpoint.pt"
FINAL = "final.pt"
#: Weights at the end of each stage (``primary-end.pt``, ...), loadable with :func:`load_trained`.
STAGE_END = "{stage}-end.pt"
#: The full trainer state (optimizer included) at the end of a stage: what tools/extend_run.py continues from.
STAGE_CHECKPOINT = "checkpoint-{stage}-end.pt"
_BASE_COLUMNS = ["stage", "step", "global_step", "primary_loss", "aux_loss", "grad_norm", "pairs", "seconds"]
_VAL_COLUMNS = ["stage", "step", "global_step", "recall", "median_re_deg", "median_te_m", "failed", "pairs",
                "seconds"]


@dataclass
class RunResult:
    """What one :func:`run_recipe` sitting did.

    Attributes:
        finished: all three stages are complete (``final.pt`` written).
        stage: the cursor's stage (the stage that runs next, or the last one when finished).
        step: steps done in that stage.
        steps_this_sitting: optimisation steps taken by this call.
        stopped_by: ``None`` (finished), ``"max_seconds"`` or ``"max_steps"``.
        validation: every validation record so far (dicts with the :data:`_VAL_COLUMNS` keys).
        out_dir: the run folder.
        wrapper: the wrapper holding the weights at the end of the sitting.
    """

    finished: bool
    stage: str
    step: int
    steps_this_sitting: int
    stopped_by: str | None
    validation: list[dict[str, Any]]
    out_dir: Path
    wrapper: TTAWrapper = field(repr=False)


# ------------------------------------------------------------------------------------------------ building
def build_wrapper(recipe: TrainingRecipe, device: str | torch.device = "cpu") -> TTAWrapper:
    """The recipe's untrained :class:`~pcr_tta.TTAWrapper` (FCGF encoder + head + auxiliary tasks).

    Weights are initialised from ``recipe.seed`` without touching the caller's global RNG, so two builds are equal.
    """
    from .backbones.fcgf import FCGFConfig, FCGFEncoder

    spec: ModelSpec = recipe.model
    tta: TTASpec = recipe.tta
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(recipe.seed)
        encoder = FCGFEncoder(FCGFConfig(
            voxel_size=spec.voxel_size, out_channels=spec.feature_dim, conv1_kernel_size=spec.conv1_kernel_size,
            channels=spec.fcgf_channels, tr_channels=spec.fcgf_tr_channels,
        ))
        model = _head(spec, encoder)
        model.descriptor_weight = spec.descriptor_weight
        adapt: Any = tta.adapt[0] if len(tta.adapt) == 1 else list(tta.adapt)
        wrapper = TTAWrapper(model, aux_tasks=list(spec.aux_tasks), steps=tta.steps, lr=tta.lr,
                             optimizer=tta.optimizer, adapt=adapt, norm=tta.norm, grad_clip=tta.grad_clip,
                             aux_points=tta.aux_points, seed=recipe.seed)
    return wrapper.to(device)


def _head(spec: ModelSpec, encoder: torch.nn.Module):
    head = dict(spec.head)
    try:
        if spec.backbone == "pointdsc":
            from .backbones.pointdsc import PointDSC, PointDSCModel

            return PointDSCModel(encoder, PointDSC(**head), voxel_size=spec.voxel_size,
                                 max_correspondences=spec.max_correspondences)
        if spec.backbone == "dgr":
            from .backbones.dgr import DGRConfig, DGRModel

            inlier_net = _dgr_inlier_net(head.pop("inlier_net", None))
            return DGRModel(encoder, inlier_net, voxel_size=spec.voxel_size, config=DGRConfig(**head))
        from .backbones.dhvr import DHVRConfig, DHVRModel

        return DHVRModel(encoder, voxel_size=spec.voxel_size, config=DHVRConfig(**head))
    except TypeError as exc:
        raise ValueError(f"model.head settings {sorted(head)} do not fit the {spec.backbone} head: {exc}") from exc


def _dgr_inlier_net(spec: Any) -> torch.nn.Module | None:
    """DGR's inlier network from ``model.head["inlier_net"]``: ``{"type": "knn" | "sparse", **arguments}`` builds a
    :class:`~pcr_tta.backbones.dgr.KNNGraphInlierNet` / :class:`~pcr_tta.backbones.dgr.DGRSparseInlierNet`
    (DGR's 6-D ResUNet) with those arguments; ``None``: the model's default (a fresh k-NN network)."""
    if spec is None:
        return None
    from .backbones.dgr import DGRSparseInlierNet, KNNGraphInlierNet

    kinds = {"knn": KNNGraphInlierNet, "sparse": DGRSparseInlierNet}
    if not isinstance(spec, Mapping) or spec.get("type") not in kinds:
        raise ValueError(f"model.head['inlier_net'] must be a dict with type 'knn' or 'sparse', got {spec!r}")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.items() if k != "type"}
    try:
        return kinds[spec["type"]](**kwargs)
    except TypeError as exc:
        raise ValueError(f"model.head['inlier_net'] settings {sorted(kwargs)} do not fit the {spec['type']} "
                         f"inlier network: {exc}") from exc


# ---------------------------------------------------------------------------------------------------- data
def _rotation(axis: Tensor, angle: float) -> Tensor:
    K = torch.zeros(3, 3, dtype=torch.float64)
    K[0, 1], K[0, 2], K[1, 2] = -axis[2], axis[1], -axis[0]
    K = K - K.T
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _random_rigid_about_centroid(points: Tensor, generator: torch.Generator, rotation_deg: float) -> Tensor:
    """4x4 float64: a rotation by an angle uniform in ``[0, rotation_deg]`` degrees about a uniform random axis
    through the centroid of ``points`` (so the cloud stays where it was)."""
    axis = torch.randn(3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm().clamp_min(1e-12)
    angle = math.radians(float(torch.rand((), generator=generator, dtype=torch.float64)) * rotation_deg)
    A = torch.eye(4, dtype=torch.float64)
    A[:3, :3] = _rotation(axis, angle)
    c = points.mean(0)
    A[:3, 3] = c - A[:3, :3] @ c
    return A


def augment_pair(pair: RegistrationPair, generator: torch.Generator, *, rotation_deg: float,
                 jitter_m: float) -> RegistrationPair:
    """FCGF-style augmentation: rotate each cloud independently about its centroid, jitter both; ground truth follows.

    As FCGF's training sets do, source and target each get their own random rotation, so the descriptor meets
    arbitrary orientations on both sides (a real target is not gravity-aligned either).

    Args:
        pair: a pair with ``T_target_source`` (4x4, ``y = R x + t``).
        generator: the randomness (CPU ``torch.Generator``).
        rotation_deg: per cloud, a rotation angle uniform in ``[0, rotation_deg]`` degrees about a uniform random
            axis.
        jitter_m: Gaussian jitter std, metres, added to every point of both clouds.

    Returns:
        A new pair whose ``T_target_source`` maps the new source onto the new target (up to the jitter).
    """
    src = pair.source.double()
    tgt = pair.target.double()
    T = pair.T_target_source.double().clone()
    if rotation_deg > 0:
        A = _random_rigid_about_centroid(src, generator, rotation_deg)  # new source = A @ source
        B = _random_rigid_about_centroid(tgt, generator, rotation_deg)  # new target = B @ target
        src = src @ A[:3, :3].T + A[:3, 3]
        tgt = tgt @ B[:3, :3].T + B[:3, 3]
        T = B @ T @ torch.linalg.inv(A)
        T[3] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    if jitter_m > 0:
        src = src + jitter_m * torch.randn(src.shape, generator=generator, dtype=torch.float64)
        tgt = tgt + jitter_m * torch.randn(tgt.shape, generator=generator, dtype=torch.float64)
    return RegistrationPair(src.to(pair.source.dtype), tgt.to(pair.target.dtype), T, dict(pair.meta))


class _Data:
    """The training pool and validation split of a recipe (lazily generated, optionally NPZ-cached)."""

    def __init__(self, recipe: TrainingRecipe, out_dir: Path) -> None:
        from .data.synthetic import SyntheticPairs

        d = recipe.domain
        cfg = d.config()
        cache = out_dir / "cache" if d.cache else None
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)
        self.train = SyntheticPairs(cfg, d.train_pairs, seed=d.train_seed, cache_dir=cache)
        self.val = SyntheticPairs(cfg, d.val_pairs, seed=d.val_seed, cache_dir=cache)
        self.recipe = recipe


def _pool_item(pool, index: int, tries: int = 16) -> RegistrationPair:
    """Pool item ``index mod len(pool)``; a seed the generator cannot turn into a pair (deterministic) is replaced
    by the next pool item, so every batch is full and still a pure function of ``index``."""
    from .data.synthetic import PairGenerationError

    for k in range(min(tries, len(pool))):
        try:
            return pool[(index + k) % len(pool)]
        except PairGenerationError as exc:
            last = exc
    raise ValueError(f"{min(tries, len(pool))} consecutive training pool items could not be generated: {last}")


def training_batch(recipe: TrainingRecipe, pool, stage: str, step: int, device: str | torch.device = "cpu"
                   ) -> list[RegistrationPair]:
    """Batch ``step`` (0-based) of ``stage``: pool items ``(step * batch_size + j) mod len(pool)``, augmented.

    A pure function of ``(recipe, stage, step)`` (the pool is deterministic), which is what makes resuming exact.
    """
    spec = recipe.stage(stage)
    k = STAGES.index(stage)
    out = []
    for j in range(spec.batch_size):
        pair = _pool_item(pool, step * spec.batch_size + j)
        g = torch.Generator().manual_seed((((recipe.seed * 7 + k) * 1_000_003 + step) * 1009 + j) % 2**63)
        pair = augment_pair(pair, g, rotation_deg=recipe.domain.rotation_augmentation_deg,
                            jitter_m=recipe.domain.jitter_m)
        if torch.device(device).type != "cpu":
            pair = RegistrationPair(pair.source.to(device), pair.target.to(device),
                                    pair.T_target_source.to(device), pair.meta)
        out.append(pair)
    return out


def validate(wrapper: TTAWrapper, pairs, thresholds: str = "indoor", device: str | torch.device = "cpu"
             ) -> dict[str, Any]:
    """Plain (unadapted) registration recall of ``wrapper`` on ``pairs``.

    A pair the model cannot register (too few points or correspondences) counts as a failure; a split item the
    generator cannot produce (:class:`~pcr_tta.data.synthetic.PairGenerationError`) is left out.

    Returns:
        ``{"recall", "median_re_deg", "median_te_m", "failed", "pairs", "seconds"}`` (``recall`` is ``nan`` for
        zero pairs).
    """
    from .data.synthetic import PairGenerationError

    th = PRESETS[thresholds]
    t0 = time.perf_counter()
    res, tes, ok, failed = [], [], 0, 0
    for i in range(len(pairs)):
        try:
            pair = pairs[i]
        except PairGenerationError:
            continue  # a seed with no valid pair is not a pair the model failed; "pairs" counts the others
        try:
            result = wrapper.register(pair.source.to(device), pair.target.to(device))
        except InsufficientPointsError:
            failed += 1
            res.append(math.inf)
            tes.append(math.inf)
            continue
        T = result.transform.detach().double().cpu()
        T_gt = pair.T_target_source.double().cpu()
        re, te = float(rotation_error(T, T_gt)), float(translation_error(T, T_gt))
        res.append(re)
        tes.append(te)
        ok += int(re < th.rotation_deg and te < th.translation_m)
    n = len(res)

    def median(xs: list[float]) -> float:
        return float(torch.tensor(xs, dtype=torch.float64).median()) if xs else math.nan

    return {"recall": ok / n if n else math.nan, "median_re_deg": median(res), "median_te_m": median(tes),
            "failed": failed, "pairs": n, "seconds": time.perf_counter() - t0}


#: Stages whose auxiliary forward passes move the encoder's normalisation statistics (see :func:`recalibrate_norm`).
RECALIBRATED_STAGES = ("joint", "meta")
#: Primary-stage batches whose clouds re-estimate the statistics (2 pairs each: 64 pairs, 128 clouds).
RECALIBRATION_BATCHES = 32


def recalibration_pairs(recipe: TrainingRecipe, pool, device: str | torch.device = "cpu") -> list[RegistrationPair]:
    """The fixed pairs :func:`run_recipe` re-estimates normalisation statistics on: the first
    :data:`RECALIBRATION_BATCHES` primary-stage batches (full clouds, primary-stage augmentation)."""
    return [p for s in range(RECALIBRATION_BATCHES) for p in training_batch(recipe, pool, "primary", s, device)]


def recalibrate_norm(wrapper: TTAWrapper, pairs) -> int:
    """Re-estimate the running statistics of every BatchNorm layer of ``wrapper.model``'s encoder on ``pairs``.

    Why: joint and meta-auxiliary training run the encoder in train mode on the auxiliary tasks' inputs (seeded
    ``aux_points`` subsets, augmented views), whose statistics differ from full preprocessed clouds; their running
    averages then no longer fit registration. Measured on the indoor run: validation RR 78.1 % after the primary
    stage, 59.4 % after the joint stage, 75.0 % once the statistics are re-estimated (PreciseBN-style: cumulative
    average, weights untouched). Each cloud of ``pairs`` is preprocessed and encoded once, without gradient.

    Returns:
        The number of BatchNorm layers re-estimated (0: the encoder has none, nothing changed).
    """
    encoder = wrapper.model.encoder
    layers = [m for m in encoder.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
              and m.track_running_stats]
    if not layers:
        return 0
    was_training = encoder.training
    momenta = [m.momentum for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over every cloud
    encoder.train()
    try:
        with torch.no_grad():
            for pair in pairs:
                for cloud in (pair.source, pair.target):
                    encoder(wrapper.model.preprocess(cloud))
    finally:
        for m, momentum in zip(layers, momenta):
            m.momentum = momentum
        encoder.train(was_training)
    return len(layers)


# --------------------------------------------------------------------------------------------- writing
def _columns(recipe: TrainingRecipe) -> list[str]:
    return _BASE_COLUMNS + [f"lambda_{t}" for t in recipe.model.aux_tasks]


def _write_csv(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_write(path, "w", newline="") as fh:
        fh.write(buf.getvalue())


def _write_curve(path: Path, rows: list[dict[str, Any]], val: list[dict[str, Any]], title: str) -> None:
    # The object API renders with Agg by itself: no pyplot, no global backend switch in the user's process.
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.5), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    for stage in STAGES:
        sel = [r for r in rows if r["stage"] == stage]
        if not sel:
            continue
        x = [r["global_step"] for r in sel]
        ax.plot(x, [r["primary_loss"] for r in sel], label=f"{stage} L_pri", lw=1)
        if stage != "primary":
            ax.plot(x, [r["aux_loss"] for r in sel], label=f"{stage} L_aux", lw=1, ls="--")
    ax.set_xlabel("step (all stages)")
    ax.set_ylabel("loss")
    ax.set_title(title)
    if val:
        ax2 = ax.twinx()
        ax2.plot([v["global_step"] for v in val], [v["recall"] for v in val], "ko-", ms=3, lw=1, label="val RR")
        ax2.set_ylim(-0.02, 1.02)
        ax2.set_ylabel("validation registration recall")
        ax2.legend(loc="upper right", fontsize=8)
    if rows:
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png")


# ---------------------------------------------------------------------------------------------- running
def _trainer_config(recipe: TrainingRecipe, stage: str) -> TrainerConfig:
    s: StageSpec = recipe.stage(stage)
    return TrainerConfig(inner_steps=s.inner_steps, inner_lr=s.inner_lr, outer_lr=s.lr, joint_lr=s.lr,
                         first_order=s.first_order, outer_optimizer="adam", aux_weight=s.aux_weight,
                         grad_clip=s.grad_clip, seed=recipe.seed * len(STAGES) + STAGES.index(stage))


def stage_descriptor_weight(recipe: TrainingRecipe, stage: str) -> float:
    """The descriptor loss weight of ``stage``: its own :attr:`StageSpec.descriptor_weight`, else the model's."""
    own = recipe.stage(stage).descriptor_weight
    return recipe.model.descriptor_weight if own is None else own


def _offset(recipe: TrainingRecipe, stage: str) -> int:
    return sum(recipe.stage(s).steps for s in STAGES[: STAGES.index(stage)])


def _check_device(device: str | torch.device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available on this machine; use 'cpu'")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    return dev


def _read_checkpoint(path: Path, recipe: TrainingRecipe) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise ValueError(f"cannot read training checkpoint {os.fspath(path)!r}: {exc}") from exc
    if not isinstance(state, dict) or state.get("run_format") != _RUN_FORMAT:
        raise ValueError(f"{os.fspath(path)!r} is not a pcr_tta training checkpoint (run_recipe)")
    saved = TrainingRecipe.from_dict(state["recipe"])
    if saved.fingerprint() != recipe.fingerprint():
        a, b = saved.to_dict(), recipe.to_dict()
        diff = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k) and k != "description")
        raise ValueError(
            f"checkpoint {os.fspath(path)!r} was written by another recipe (sections differing: {diff}); "
            "resume with the recipe stored in it (OUT/recipe.json) or use another output folder"
        )
    cursor = state.get("cursor")
    if not (isinstance(cursor, dict) and cursor.get("stage") in STAGES and isinstance(cursor.get("step"), int)):
        raise ValueError(f"training checkpoint {os.fspath(path)!r} has no valid cursor: {cursor!r}")
    return state


def _load_init(wrapper: TTAWrapper, recipe: TrainingRecipe) -> None:
    """Load the weights ``recipe.init`` names (a shipped model or a run's weight file) into ``wrapper``: all of
    them, or only the parts ``recipe.init_modules`` names."""
    from .recipes import ENCODER_SETTINGS
    from .zoo import available, pretrained

    if recipe.init in available():
        source = pretrained(recipe.init)
        source_recipe = source.recipe
    elif Path(recipe.init).is_file():
        source, source_recipe = load_trained(recipe.init)
    else:
        raise ValueError(f"recipe {recipe.name!r}: init {recipe.init!r} is neither a shipped model "
                         f"({available()}) nor a weight file")
    a, b = dataclasses.asdict(source_recipe.model), dataclasses.asdict(recipe.model)
    compared = ENCODER_SETTINGS if recipe.init_modules else tuple(a)
    diff = sorted(k for k in compared if a[k] != b[k])
    if diff:
        raise ValueError(f"recipe {recipe.name!r}: init {recipe.init!r} was trained with another model section "
                         f"(settings differing: {diff})")
    if not recipe.init_modules:
        wrapper.load_state_dict(source.state_dict())  # copies into the wrapper's tensors, on its device
        return
    theirs, ours = source.state_dict(), wrapper.state_dict()

    def part(state: dict, prefix: str) -> list[str]:
        return [k for k in state if k == prefix or k.startswith(prefix + ".")]

    chosen: dict[str, torch.Tensor] = {}
    for prefix in recipe.init_modules:
        keys, here = part(theirs, prefix), part(ours, prefix)
        if not keys and not here and _is_module(wrapper, prefix):
            continue  # a part without weights (e.g. the correspondence task, which scores with the head)
        if not keys or sorted(keys) != sorted(here):
            raise ValueError(f"recipe {recipe.name!r}: init_modules part {prefix!r} is not the same set of weights "
                             f"in init {recipe.init!r} ({len(keys)} tensors) and in this model ({len(here)})")
        for k in keys:
            if theirs[k].shape != ours[k].shape:
                raise ValueError(f"recipe {recipe.name!r}: {k} is {tuple(theirs[k].shape)} in init "
                                 f"{recipe.init!r} but {tuple(ours[k].shape)} here")
            chosen[k] = theirs[k]
    _, unexpected = wrapper.load_state_dict(chosen, strict=False)
    assert not unexpected, unexpected  # every key was checked against this wrapper's above


def _is_module(module: torch.nn.Module, path: str) -> bool:
    try:
        module.get_submodule(path)
    except AttributeError:
        return False
    return True


def run_recipe(
    recipe: TrainingRecipe | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    resume: bool = True,
    device: str | torch.device = "cpu",
    max_seconds: float | None = None,
    max_steps: int | None = None,
    progress: bool = True,
    on_step: Callable[[dict[str, Any]], None] | None = None,
) -> RunResult:
    """Train (or continue training) ``recipe`` into ``out_dir`` (see the module docstring for the files).

    Args:
        recipe: a :class:`~pcr_tta.recipes.TrainingRecipe`, a built-in name or a recipe JSON path.
        out_dir: run folder (created). It holds one run: a checkpoint of another recipe is refused.
        resume: continue from ``out_dir/checkpoint.pt`` when it exists. ``False`` with an existing checkpoint
            raises ``FileExistsError`` (training is never silently overwritten).
        device: ``"cpu"`` or ``"cuda"`` (``ValueError`` when CUDA is unavailable).
        max_seconds: wall-clock budget of this sitting, seconds: after the step that crosses it the checkpoint is
            saved and the call returns (``stopped_by="max_seconds"``); run again to continue.
        max_steps: stop after this many optimisation steps in this sitting (same semantics; for tests and for
            splitting a run into fixed slices).
        progress: show a tqdm bar per stage with the losses.
        on_step: called with each metrics row (e.g. for logging).

    Returns:
        A :class:`RunResult`.

    Raises:
        ValueError: bad arguments, an unreadable checkpoint or one written by another recipe.
        FileExistsError: ``resume=False`` and a checkpoint exists.
    """
    recipe = get_recipe(recipe)
    dev = _check_device(device)
    if max_seconds is not None and not (isinstance(max_seconds, (int, float)) and max_seconds > 0
                                        and math.isfinite(max_seconds)):
        raise ValueError(f"max_seconds must be a positive number of seconds or None, got {max_seconds!r}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
        raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT
    state: dict[str, Any] | None = None
    if ckpt_path.exists():
        if not resume:
            raise FileExistsError(f"{ckpt_path} exists; resume it (resume=True / --resume) or choose another out_dir")
        state = _read_checkpoint(ckpt_path, recipe)
    recipe.save(out / "recipe.json")

    wrapper = build_wrapper(recipe, dev)
    if state is None and recipe.init:
        _load_init(wrapper, recipe)  # a resumed run's checkpoint holds its weights already
    data = _Data(recipe, out)
    rows: list[dict[str, Any]] = list(state["rows"]) if state else []
    val: list[dict[str, Any]] = list(state["validation"]) if state else []
    # Stages given more steps after they ended (tools/extend_run.py); kept with the run and its weights.
    extensions: list[dict[str, Any]] = list(state.get("extensions", [])) if state else []
    cursor_stage = state["cursor"]["stage"] if state else STAGES[0]
    columns = _columns(recipe)
    t_start = time.perf_counter()
    taken = 0
    stopped_by: str | None = None

    def save(trainer: MetaAuxTrainer, stage: str) -> None:
        full = trainer.state_dict()
        full.update(run_format=_RUN_FORMAT, recipe=recipe.to_dict(), cursor={"stage": stage, "step": trainer.step},
                    rows=rows, validation=val, norm_recalibrated=True,
                    extensions=extensions)
        with atomic_write(ckpt_path, "wb") as fh:
            torch.save(full, fh)
        _write_csv(out / "metrics.csv", columns, rows)
        _write_csv(out / "validation.csv", _VAL_COLUMNS, val)
        _write_curve(out / "loss_curve.png", rows, val, recipe.name)

    def run_validation(stage: str, step: int) -> None:
        if recipe.domain.val_pairs == 0 or any(v["stage"] == stage and v["step"] == step for v in val):
            return
        record = validate(wrapper, data.val, recipe.domain.thresholds, dev)
        val.append({"stage": stage, "step": step, "global_step": _offset(recipe, stage) + step, **record})

    stage = cursor_stage
    trainer: MetaAuxTrainer | None = None
    for stage in STAGES[STAGES.index(cursor_stage):]:
        spec = recipe.stage(stage)
        wrapper.model.descriptor_weight = stage_descriptor_weight(recipe, stage)
        trainer = MetaAuxTrainer(wrapper, config=_trainer_config(recipe, stage))
        if state is not None and stage == cursor_stage:
            trainer.load_checkpoint(ckpt_path)  # settings checked against this stage's; weights restored
        step_fn = {"primary": trainer.primary_step, "joint": trainer.joint_step, "meta": trainer.meta_step}[stage]
        bar = tqdm(total=spec.steps, initial=trainer.step, desc=f"{recipe.name}:{stage}", disable=not progress,
                   dynamic_ncols=True)
        try:
            while trainer.step < spec.steps:
                batch = training_batch(recipe, data.train, stage, trainer.step, dev)
                rec = step_fn(batch)
                taken += 1
                row = {"stage": stage, "step": rec["step"], "global_step": _offset(recipe, stage) + rec["step"],
                       **{k: v for k, v in rec.items() if k not in ("phase", "step")}}
                rows.append(row)
                if on_step is not None:
                    on_step(row)
                bar.update(1)
                bar.set_postfix(pri=f"{rec['primary_loss']:.3f}", aux=f"{rec['aux_loss']:.3f}")
                done = trainer.step >= spec.steps
                if spec.val_every and trainer.step % spec.val_every == 0 and not done:
                    run_validation(stage, trainer.step)
                    bar.set_postfix(pri=f"{rec['primary_loss']:.3f}", rr=f"{val[-1]['recall']:.2f}")
                if max_steps is not None and taken >= max_steps:
                    stopped_by = "max_steps"
                elif max_seconds is not None and time.perf_counter() - t_start >= max_seconds:
                    stopped_by = "max_seconds"
                if done or stopped_by or trainer.step % spec.checkpoint_every == 0:
                    if done:
                        if stage in RECALIBRATED_STAGES:
                            recalibrate_norm(wrapper, recalibration_pairs(recipe, data.train, dev))
                        run_validation(stage, trainer.step)
                    save(trainer, stage)
                    if done:
                        shutil.copyfile(ckpt_path, out / STAGE_CHECKPOINT.format(stage=stage))
                        # The stage's result survives whatever a later stage does to the weights.
                        _save_weights(out / STAGE_END.format(stage=stage), recipe, wrapper, val[-1] if val else None,
                                      extensions)
                if stopped_by:
                    break
        finally:
            bar.close()
        if stopped_by:
            break
        if trainer.step >= spec.steps and spec.steps == 0:
            save(trainer, stage)  # an empty stage still moves the cursor past itself
    finished = stopped_by is None
    if finished:
        last = val[-1] if val else None
        _save_weights(out / FINAL, recipe, wrapper, last, extensions)
    return RunResult(finished=finished, stage=stage, step=trainer.step if trainer else 0,
                     steps_this_sitting=taken, stopped_by=stopped_by, validation=val, out_dir=out, wrapper=wrapper)


def _save_weights(path: Path, recipe: TrainingRecipe, wrapper: TTAWrapper, validation: dict | None,
                  extensions: list[dict[str, Any]] | None = None) -> None:
    state = {"run_format": _RUN_FORMAT, "recipe": recipe.to_dict(), "wrapper": wrapper.state_dict(),
             "validation": validation, "extensions": list(extensions or [])}
    with atomic_write(path, "wb") as fh:
        torch.save(state, fh)


def load_trained(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[TTAWrapper, TrainingRecipe]:
    """Rebuild the trained wrapper from ``final.pt`` (or a ``checkpoint.pt``): ``(wrapper, recipe)``.

    Raises:
        ValueError: not a file written by :func:`run_recipe`, or weights that do not fit its recipe.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise ValueError(f"cannot read {os.fspath(path)!r}: {exc}") from exc
    if not isinstance(state, dict) or state.get("run_format") != _RUN_FORMAT:
        raise ValueError(f"{os.fspath(path)!r} was not written by pcr_tta.training.run_recipe")
    recipe = TrainingRecipe.from_dict(state["recipe"])
    wrapper = build_wrapper(recipe, "cpu")
    try:
        wrapper.load_state_dict(state["wrapper"])
    except RuntimeError as exc:
        raise ValueError(f"{os.fspath(path)!r}: weights do not fit recipe {recipe.name!r}: {exc}") from exc
    return wrapper.to(_check_device(device)).eval(), recipe
