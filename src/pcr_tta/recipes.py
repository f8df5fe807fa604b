"""Training recipes: every setting of a three-stage Point-TTA training run, as JSON-serialisable dataclasses.

A :class:`TrainingRecipe` says what to train (:class:`ModelSpec`: backbone, FCGF widths, head settings), on what
(:class:`DomainSpec`: a synthetic generator domain, its training pool and a fixed seeded validation split), how
(:class:`StageSpec` per stage: steps, learning rate, batch size, validation interval, declared CPU budget) and
which test-time adaptation settings the meta stage trains for (:class:`TTASpec`). The three stages follow the
paper:

1. ``primary``: encoder + head on ``L_pri`` (the head's loss + ``descriptor_weight`` x FCGF's hardest-contrastive
   descriptor loss);
2. ``joint``: ``L_pri + aux_weight * L_aux`` (the auxiliary heads learn their tasks on the trained encoder);
3. ``meta``: meta-auxiliary training (Algorithm 1, :meth:`pcr_tta.MetaAuxTrainer.meta_step`).

A recipe round-trips through JSON (:meth:`TrainingRecipe.to_json` / :meth:`TrainingRecipe.from_json`) and is
stored in every checkpoint :func:`pcr_tta.training.run_recipe` writes. :data:`RECIPES` holds the built-in ones:
``pointdsc-indoor`` / ``pointdsc-outdoor`` / ``pointdsc-outdoor-aux`` (the shipped PointDSC models' recipes),
``dgr-indoor`` / ``dgr6d-indoor`` / ``dhvr-indoor`` (the other heads on ``pointdsc-indoor``'s encoder;
``dgr6d-indoor`` with DGR's 6-D inlier network), ``dgr-outdoor`` / ``dhvr-outdoor`` (the same heads on
``pointdsc-outdoor-aux``'s encoder) and ``smoke`` (tiny models, all three stages in seconds, for tests).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

from ._atomic import atomic_write

__all__ = [
    "DomainSpec",
    "ModelSpec",
    "StageSpec",
    "TTASpec",
    "TrainingRecipe",
    "RECIPES",
    "STAGES",
    "BACKBONES",
    "ENCODER_SETTINGS",
    "get_recipe",
    "with_aux_tasks",
    "with_fcgf_widths",
]

#: Stage names in training order.
STAGES = ("primary", "joint", "meta")
#: Backbones a :class:`ModelSpec` can build (all on the FCGF encoder).
BACKBONES = ("pointdsc", "dgr", "dhvr")
#: The :class:`ModelSpec` settings the FCGF encoder (and the auxiliary heads on its features) is built from: a
#: recipe that loads only parts of its ``init`` (``init_modules``) must agree with it on these.
ENCODER_SETTINGS = ("voxel_size", "fcgf_channels", "fcgf_tr_channels", "feature_dim", "conv1_kernel_size")
_RECIPE_FORMAT = "pcr_tta.TrainingRecipe/1"


def _int(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _float(value: Any, name: str, *, positive: bool = False, maximum: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (positive and value == 0) or value > maximum:
        kind = "positive" if positive else "non-negative"
        raise ValueError(f"{name} must be a finite {kind} number <= {maximum}, got {value}")
    return value


def _jsonable(value: Any, name: str) -> Any:
    """Tuples become lists, so that a recipe equals its JSON round trip; anything JSON cannot hold is refused."""
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, name) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, f"{name}[{k!r}]") for k, v in value.items()}
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real) and math.isfinite(float(value)):
        return float(value)
    raise TypeError(f"{name} must hold JSON values (numbers, strings, lists, dicts), got {value!r}")


def _put(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class DomainSpec:
    """Where the training and validation pairs come from (:mod:`pcr_tta.data.synthetic`).

    Attributes:
        name: a domain of :data:`pcr_tta.data.synthetic.DOMAINS` (``"indoor-rgbd"``, ``"outdoor-lidar"``, ...).
        overrides: :func:`~pcr_tta.data.synthetic.shift` knobs applied to it (e.g. ``{"num_points": 4096}``).
        train_pairs: size of the training pool; step ``s`` of a stage reads pool items
            ``(s * batch_size + j) mod train_pairs`` (a fixed order, so a resumed run sees the same batches).
        train_seed: :class:`~pcr_tta.data.synthetic.SyntheticPairs` seed of the pool.
        val_pairs: size of the validation split (0: no validation).
        val_seed: its seed; must differ from ``train_seed`` (disjoint pair seeds, hence different scenes).
        thresholds: registration-recall preset of :data:`pcr_tta.metrics.PRESETS` (``"indoor"``: 15 deg / 0.3 m,
            ``"outdoor"``: 5 deg / 0.6 m).
        rotation_augmentation_deg: FCGF's augmentation: each training source cloud is rotated about its centroid
            by a random angle uniform in ``[0, this]`` degrees (ground truth updated), so descriptors learn
            rotation robustness. 0 disables it.
        jitter_m: standard deviation of Gaussian jitter added to every training point, metres (0: off).
        cache: cache generated training/validation pairs as NPZ under ``OUT/cache``. Worth it only when
            generation rivals the step cost (tiny models); an indoor pair takes ~0.03 s to generate and ~0.1 MB
            to store, a real training step seconds, so the built-in recipes generate on the fly.
    """

    name: str = "indoor-rgbd"
    overrides: dict[str, Any] = field(default_factory=dict)
    train_pairs: int = 2000
    train_seed: int = 0
    val_pairs: int = 32
    val_seed: int = 1
    thresholds: str = "indoor"
    rotation_augmentation_deg: float = 180.0
    jitter_m: float = 0.0
    cache: bool = False

    def __post_init__(self) -> None:
        from .data.synthetic import DOMAINS  # lazy: open3d is heavy

        if self.name not in DOMAINS:
            raise ValueError(f"domain.name must be one of {sorted(DOMAINS)}, got {self.name!r}")
        if not isinstance(self.overrides, Mapping):
            raise TypeError(f"domain.overrides must be a dict of shift knobs, got {type(self.overrides).__name__}")
        _put(self, "overrides", _jsonable(dict(self.overrides), "domain.overrides"))
        _put(self, "train_pairs", _int(self.train_pairs, "domain.train_pairs", 1))
        _put(self, "train_seed", _int(self.train_seed, "domain.train_seed", 0))
        _put(self, "val_pairs", _int(self.val_pairs, "domain.val_pairs", 0))
        _put(self, "val_seed", _int(self.val_seed, "domain.val_seed", 0))
        if self.val_pairs and self.val_seed == self.train_seed:
            raise ValueError(f"domain.val_seed must differ from domain.train_seed ({self.train_seed}): "
                             "the validation split would repeat training pairs")
        if self.thresholds not in ("indoor", "outdoor"):
            raise ValueError(f"domain.thresholds must be 'indoor' or 'outdoor', got {self.thresholds!r}")
        _put(self, "rotation_augmentation_deg",
             _float(self.rotation_augmentation_deg, "domain.rotation_augmentation_deg", maximum=180.0))
        _put(self, "jitter_m", _float(self.jitter_m, "domain.jitter_m"))
        if not isinstance(self.cache, bool):
            raise TypeError(f"domain.cache must be True or False, got {self.cache!r}")

    def config(self):
        """The :class:`~pcr_tta.data.synthetic.DomainConfig` (validated; a bad override raises ``ValueError``)."""
        from .data.synthetic import shift

        return shift(self.name, **self.overrides) if self.overrides else shift(self.name)


@dataclass(frozen=True)
class ModelSpec:
    """The network: an FCGF encoder (:class:`~pcr_tta.backbones.FCGFEncoder`) and a registration head.

    Attributes:
        backbone: ``"pointdsc"``, ``"dgr"`` or ``"dhvr"``.
        voxel_size: preprocessing and FCGF voxel edge, metres (0.05 indoor, 0.30 outdoor).
        fcgf_channels: FCGF encoder widths at tensor strides 1, 2, 4, 8 (official: 32, 64, 128, 256).
        fcgf_tr_channels: FCGF decoder widths at strides 1, 2, 4, 8 (official: 64, 64, 64, 128).
        feature_dim: descriptor channels (official: 32).
        conv1_kernel_size: FCGF's first kernel (official: 7 indoor, 5 outdoor).
        head: keyword settings of the head: :class:`~pcr_tta.backbones.PointDSC` arguments (``num_layers``,
            ``num_channels``, ``inlier_threshold``, ``sigma_d``, ``nms_radius``, ...) for ``"pointdsc"``,
            :class:`~pcr_tta.backbones.DGRConfig` / :class:`~pcr_tta.backbones.DHVRConfig` fields otherwise; for
            ``"dgr"`` also ``inlier_net``: ``{"type": "knn" | "sparse", **arguments}``, the inlier network
            (:class:`~pcr_tta.backbones.dgr.KNNGraphInlierNet`, the default, or DGR's 6-D
            :class:`~pcr_tta.backbones.dgr.DGRSparseInlierNet`) and its constructor arguments.
        max_correspondences: cap on correspondences after matching (PointDSC only; ``None``: no cap).
        descriptor_weight: weight of the hardest-contrastive descriptor loss inside ``L_pri``
            (:attr:`~pcr_tta.backbones._common.VoxelEncoderModel.descriptor_weight`); ``> 0`` trains the encoder.
        aux_tasks: auxiliary task names of the :class:`~pcr_tta.TTAWrapper`.
    """

    backbone: str = "pointdsc"
    voxel_size: float = 0.05
    fcgf_channels: tuple[int, int, int, int] = (16, 32, 64, 64)
    fcgf_tr_channels: tuple[int, int, int, int] = (32, 32, 32, 64)
    feature_dim: int = 32
    conv1_kernel_size: int = 5
    head: dict[str, Any] = field(default_factory=dict)
    max_correspondences: int | None = 2000
    descriptor_weight: float = 1.0
    aux_tasks: tuple[str, ...] = ("reconstruction", "byol", "correspondence")

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"model.backbone must be one of {BACKBONES}, got {self.backbone!r}")
        _put(self, "voxel_size", _float(self.voxel_size, "model.voxel_size", positive=True))
        for name in ("fcgf_channels", "fcgf_tr_channels"):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 4:
                raise ValueError(f"model.{name} must be 4 widths (strides 1, 2, 4, 8), got {value!r}")
            _put(self, name, tuple(_int(v, f"model.{name}[{i}]", 1) for i, v in enumerate(value)))
        _put(self, "feature_dim", _int(self.feature_dim, "model.feature_dim", 1))
        _put(self, "conv1_kernel_size", _int(self.conv1_kernel_size, "model.conv1_kernel_size", 1))
        if not isinstance(self.head, Mapping):
            raise TypeError(f"model.head must be a dict of head settings, got {type(self.head).__name__}")
        _put(self, "head", _jsonable(dict(self.head), "model.head"))
        if self.max_correspondences is not None:
            _put(self, "max_correspondences", _int(self.max_correspondences, "model.max_correspondences", 3))
        _put(self, "descriptor_weight", _float(self.descriptor_weight, "model.descriptor_weight"))
        if isinstance(self.aux_tasks, str) or not all(isinstance(t, str) for t in self.aux_tasks):
            raise TypeError(f"model.aux_tasks must be a list of task names, got {self.aux_tasks!r}")
        _put(self, "aux_tasks", tuple(self.aux_tasks))
        if not self.aux_tasks:
            raise ValueError("model.aux_tasks must name at least one auxiliary task (stages 2 and 3 train them)")


@dataclass(frozen=True)
class StageSpec:
    """One training stage.

    Attributes:
        steps: optimisation steps (0 skips the stage).
        lr: learning rate (Adam; for ``meta`` the outer step size β).
        batch_size: pairs per step.
        val_every: validate every this many steps (and always after the last one); 0: only after the last.
        checkpoint_every: save the checkpoint every this many steps (and after the last one and on a time stop).
        cpu_budget_hours: declared CPU cost of the full stage (core-hours, an estimate from ``docs/training.md``;
            reported next to the measured cost, never enforced: ``max_seconds`` bounds one sitting).
        inner_steps: inner-loop steps on ``L_aux`` (``meta`` only; paper: 5).
        inner_lr: inner step size α (``meta`` only; paper: 2.5e-5).
        first_order: drop the second-order terms of the meta-gradient (``meta`` only).
        aux_weight: weight of ``L_aux`` (``joint``) or of the auxiliary-branch update (``meta``).
        grad_clip: max global gradient norm (``None``: off).
        descriptor_weight: this stage's weight of the descriptor loss inside ``L_pri``, in place of
            :attr:`ModelSpec.descriptor_weight` (``None``: the model section's). A head trained on a frozen encoder
            (``descriptor_weight = 0`` in its primary stage) needs it back in the stages where ``L_aux`` moves the
            encoder, or nothing but the auxiliary tasks shapes the descriptor the matching uses.
    """

    steps: int = 1000
    lr: float = 1e-3
    batch_size: int = 4
    val_every: int = 250
    checkpoint_every: int = 50
    cpu_budget_hours: float = 1.0
    inner_steps: int = 5
    inner_lr: float = 2.5e-5
    first_order: bool = False
    aux_weight: float = 1.0
    grad_clip: float | None = 10.0
    descriptor_weight: float | None = None

    def __post_init__(self) -> None:
        _put(self, "steps", _int(self.steps, "steps", 0))
        _put(self, "lr", _float(self.lr, "lr"))
        _put(self, "batch_size", _int(self.batch_size, "batch_size", 1))
        _put(self, "val_every", _int(self.val_every, "val_every", 0))
        _put(self, "checkpoint_every", _int(self.checkpoint_every, "checkpoint_every", 1))
        _put(self, "cpu_budget_hours", _float(self.cpu_budget_hours, "cpu_budget_hours"))
        _put(self, "inner_steps", _int(self.inner_steps, "inner_steps", 0))
        _put(self, "inner_lr", _float(self.inner_lr, "inner_lr"))
        if not isinstance(self.first_order, bool):
            raise TypeError(f"first_order must be True or False, got {self.first_order!r}")
        _put(self, "aux_weight", _float(self.aux_weight, "aux_weight"))
        if self.grad_clip is not None:
            _put(self, "grad_clip", _float(self.grad_clip, "grad_clip", positive=True))
        if self.descriptor_weight is not None:
            _put(self, "descriptor_weight", _float(self.descriptor_weight, "descriptor_weight"))


@dataclass(frozen=True)
class TTASpec:
    """Test-time adaptation settings of the trained :class:`~pcr_tta.TTAWrapper` (the meta stage trains for them).

    Attributes:
        steps: adaptation steps per pair (paper: 5).
        lr: adaptation step size α (paper: 2.5e-5; the meta stage's ``inner_lr`` should match it).
        optimizer: ``"sgd"`` or ``"adam"``.
        adapt: parameter selection (group names or globs, see :class:`~pcr_tta.TTAWrapper`).
        norm: ``"frozen"`` or ``"batch"``.
        grad_clip: max gradient norm per adaptation step (``None``: off).
        aux_points: the auxiliary tasks see a seeded subset of at most this many points per cloud, at test time
            and in the joint and meta stages (``None``: every point). Registration always uses every point.
    """

    steps: int = 5
    lr: float = 2.5e-5
    optimizer: str = "sgd"
    adapt: tuple[str, ...] = ("auto",)
    norm: str = "frozen"
    grad_clip: float | None = None
    aux_points: int | None = None

    def __post_init__(self) -> None:
        _put(self, "steps", _int(self.steps, "tta.steps", 0))
        if self.aux_points is not None:
            _put(self, "aux_points", _int(self.aux_points, "tta.aux_points", 3))
        _put(self, "lr", _float(self.lr, "tta.lr"))
        if self.optimizer not in ("sgd", "adam"):
            raise ValueError(f"tta.optimizer must be 'sgd' or 'adam', got {self.optimizer!r}")
        adapt = (self.adapt,) if isinstance(self.adapt, str) else tuple(self.adapt)
        if not adapt or not all(isinstance(a, str) for a in adapt):
            raise TypeError(f"tta.adapt must be a non-empty list of group names or globs, got {self.adapt!r}")
        _put(self, "adapt", adapt)
        if self.norm not in ("frozen", "batch"):
            raise ValueError(f"tta.norm must be 'frozen' or 'batch', got {self.norm!r}")
        if self.grad_clip is not None:
            _put(self, "grad_clip", _float(self.grad_clip, "tta.grad_clip", positive=True))


_SECTIONS = {"domain": DomainSpec, "model": ModelSpec, "primary": StageSpec, "joint": StageSpec,
             "meta": StageSpec, "tta": TTASpec}


def _section(cls: type, data: Any, where: str) -> Any:
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise TypeError(f"recipe section {where!r} must be a dict, got {type(data).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"recipe section {where!r} has unknown setting(s) {unknown}; valid: {sorted(known)}")
    try:
        return cls(**data)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"recipe section {where!r}: {exc}") from exc


@dataclass(frozen=True)
class TrainingRecipe:
    """A complete three-stage training run (see the module docstring).

    Attributes:
        name: recipe name (checkpoint and model-card label).
        domain: :class:`DomainSpec`.
        model: :class:`ModelSpec`.
        primary, joint, meta: :class:`StageSpec` of the three stages, run in that order.
        tta: :class:`TTASpec`.
        seed: seeds the weight initialisation, the per-step augmentation and the trainers' per-item draws.
        description: free text.
        init: start from trained weights instead of the seeded initialisation: a shipped model's name
            (:func:`pcr_tta.pretrained`) or the path of a :func:`~pcr_tta.training.run_recipe` weight file
            (``final.pt``, ``<stage>-end.pt``). Its ``model`` section must equal this recipe's. ``""``: none. E.g. a
            recipe with ``primary.steps = 0`` that adds joint and meta-auxiliary training to a shipped model.
        init_modules: load only these parts of ``init`` (prefixes of the wrapper's ``state_dict`` keys, e.g.
            ``("model.encoder", "aux_tasks")``); the rest keeps the seeded initialisation. Then the two model
            sections need only agree on the encoder settings (:data:`ENCODER_SETTINGS`), and every named part must
            exist, with the same shapes, in both models. ``()``: the whole wrapper. E.g. a new head trained on a
            shipped model's encoder.

    Sections may be given as dicts (as in JSON); they are validated on construction and a bad value raises
    ``TypeError`` / ``ValueError`` naming the section and setting.
    """

    name: str
    domain: DomainSpec = field(default_factory=DomainSpec)
    model: ModelSpec = field(default_factory=ModelSpec)
    primary: StageSpec = field(default_factory=StageSpec)
    joint: StageSpec = field(default_factory=StageSpec)
    meta: StageSpec = field(default_factory=StageSpec)
    tta: TTASpec = field(default_factory=TTASpec)
    seed: int = 0
    description: str = ""
    init: str = ""
    init_modules: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"recipe name must be a non-empty string, got {self.name!r}")
        for name, cls in _SECTIONS.items():
            _put(self, name, _section(cls, getattr(self, name), name))
        _put(self, "seed", _int(self.seed, "seed", 0))
        if self.meta.steps and (self.meta.inner_steps, self.meta.inner_lr) != (self.tta.steps, self.tta.lr):
            # Algorithm 1 meta-learns for the adaptation that runs at test time; another inner loop would
            # optimise the model for a procedure it never meets.
            raise ValueError(
                f"meta.inner_steps / meta.inner_lr ({self.meta.inner_steps}, {self.meta.inner_lr}) must equal "
                f"tta.steps / tta.lr ({self.tta.steps}, {self.tta.lr}): meta-training trains for the test-time loop"
            )
        if not isinstance(self.description, str):
            raise TypeError(f"description must be a string, got {type(self.description).__name__}")
        if not isinstance(self.init, str):
            raise TypeError(f"init must be a model name or a weight-file path (a string), "
                            f"got {type(self.init).__name__}")
        modules = self.init_modules
        if isinstance(modules, str) or not isinstance(modules, (list, tuple)) or not all(
                isinstance(m, str) and m and not m.startswith(".") and not m.endswith(".") for m in modules):
            raise TypeError(f"init_modules must be a tuple of state-dict prefixes such as ('model.encoder',), "
                            f"got {modules!r}")
        _put(self, "init_modules", tuple(modules))
        if self.init_modules and not self.init:
            raise ValueError(f"init_modules {self.init_modules} names parts of an init, but init is not set")

    def stage(self, name: str) -> StageSpec:
        """The :class:`StageSpec` of ``name`` (one of :data:`STAGES`)."""
        if name not in STAGES:
            raise ValueError(f"unknown stage {name!r}; stages are {STAGES}")
        return getattr(self, name)

    def replace(self, **changes: Any) -> TrainingRecipe:
        """A copy with some top-level fields changed (sections as dataclasses or dicts), validated."""
        return dataclasses.replace(self, **changes)

    # -------------------------------------------------------------------------------------- serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types only (tuples as lists), with a ``format`` tag. ``init``, ``init_modules`` and a stage's
        ``descriptor_weight`` only when set, so recipes without them keep their JSON and fingerprint."""
        data = _jsonable(asdict(self), "recipe")
        for optional in ("init", "init_modules"):
            if not data[optional]:
                del data[optional]
        for stage in STAGES:
            if data[stage]["descriptor_weight"] is None:
                del data[stage]["descriptor_weight"]
        return {"format": _RECIPE_FORMAT, **data}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainingRecipe:
        """Inverse of :meth:`to_dict`.

        Raises:
            ValueError / TypeError: not a recipe (wrong ``format``), unknown sections or settings, bad values.
        """
        if not isinstance(data, Mapping):
            raise TypeError(f"a recipe must be a dict, got {type(data).__name__}")
        data = dict(data)
        fmt = data.pop("format", _RECIPE_FORMAT)
        if fmt != _RECIPE_FORMAT:
            raise ValueError(f"not a training recipe: format {fmt!r}, expected {_RECIPE_FORMAT!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"recipe has unknown field(s) {unknown}; valid: {sorted(known)}")
        if "name" not in data:
            raise ValueError("recipe has no 'name'")
        return cls(**data)

    def to_json(self, *, indent: int | None = 2) -> str:
        """The recipe as a JSON document."""
        return json.dumps(self.to_dict(), indent=indent, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TrainingRecipe:
        """Parse :meth:`to_json` output (``ValueError`` naming the problem for malformed JSON)."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"recipe is not valid JSON: {exc}") from exc
        return cls.from_dict(data)

    def save(self, path: str | os.PathLike) -> None:
        """Write :meth:`to_json` to ``path`` atomically."""
        with atomic_write(path, "w") as fh:
            fh.write(self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrainingRecipe:
        """Read a recipe JSON file (``ValueError`` naming the file when it is missing or invalid)."""
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ValueError(f"cannot read recipe file {os.fspath(path)!r}: {exc}") from exc
        try:
            return cls.from_json(text)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"recipe file {os.fspath(path)!r}: {exc}") from exc

    def fingerprint(self) -> str:
        """Short hash of every setting except ``description`` (a resume checks it)."""
        data = self.to_dict()
        data.pop("description", None)
        return hashlib.sha1(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]


# ------------------------------------------------------------------------------------------------ built-ins
def with_aux_tasks(recipe: TrainingRecipe, tasks: Sequence[str], name: str | None = None) -> TrainingRecipe:
    """The same recipe trained with only some of its auxiliary tasks (the paper's task ablation, at training time).

    Args:
        recipe: the recipe to vary.
        tasks: a non-empty subset of ``recipe.model.aux_tasks``; they keep the recipe's order.
        name: the variant's name (default ``"<recipe>-<task>-<task>..."``).

    Returns:
        The recipe with ``model.aux_tasks`` cut to ``tasks``. If it starts from trained weights (``init``), only the
        parts both models hold are loaded: the model (encoder and head, or the parts ``init_modules`` named) and
        the kept tasks' modules. The loss balancer has one weight per task, so it starts afresh (``c = 1``,
        equal λ over the kept tasks).

    Raises:
        ValueError: ``tasks`` is empty, repeats a task or names one the recipe does not train.
    """
    tasks = (tasks,) if isinstance(tasks, str) else tuple(tasks)
    have = recipe.model.aux_tasks
    if not tasks or len(set(tasks)) != len(tasks) or not set(tasks) <= set(have):
        raise ValueError(f"recipe {recipe.name!r}: tasks must be a non-empty subset of its auxiliary tasks {have}, "
                         f"without repeats, got {tasks}")
    kept = tuple(t for t in have if t in tasks)
    changes: dict[str, Any] = {"name": name or "-".join((recipe.name, *kept)),
                               "model": dataclasses.replace(recipe.model, aux_tasks=kept)}
    if recipe.init:
        modules: list[str] = []
        for part in recipe.init_modules or ("model", "aux_tasks"):
            if part == "aux_tasks":
                modules += [f"aux_tasks.{t}" for t in kept]
            elif part.startswith("aux_tasks."):
                if part.split(".")[1] in kept:
                    modules.append(part)
            elif part != "balancer" and not part.startswith("balancer."):
                modules.append(part)
        changes["init_modules"] = tuple(modules)
    return recipe.replace(**changes)


def _pointdsc_head(indoor: bool, **kw: Any) -> dict[str, Any]:
    # Official 3DMatch / KITTI test settings (PointDSC config.json); fewer layers than the released 12 to fit CPU
    # training (see docs/training.md for the cost model).
    base = (dict(inlier_threshold=0.10, sigma_d=0.10, nms_radius=0.10) if indoor
            else dict(inlier_threshold=0.60, sigma_d=1.20, nms_radius=0.60, refine_threshold=1.20))
    return {**base, "num_layers": 6, "num_channels": 64, **kw}


def _real(name: str, backbone: str, indoor: bool, description: str) -> TrainingRecipe:
    if indoor:
        # 30 deg per cloud, not FCGF's 360: a CPU-sized run (2000 pair-steps) cannot learn full rotation
        # invariance (RR 12.5 % on validation after 250 steps at 180 deg), and indoor pairs (synthetic and
        # 3DMatch's) differ by moderate rotations (3DMatch samples here: 5-17 deg).
        domain = DomainSpec(name="indoor-varied", train_pairs=4000, train_seed=0, val_pairs=32, val_seed=1,
                            thresholds="indoor", rotation_augmentation_deg=30.0, jitter_m=0.005)
        model = dict(voxel_size=0.05, conv1_kernel_size=7)
    else:
        domain = DomainSpec(name="outdoor-varied", train_pairs=3000, train_seed=0, val_pairs=32, val_seed=1,
                            thresholds="outdoor", rotation_augmentation_deg=15.0, jitter_m=0.02)
        model = dict(voxel_size=0.30, conv1_kernel_size=5)
    head = _pointdsc_head(indoor) if backbone == "pointdsc" else {}
    # Sized for one sitting on two CPU cores (one thread per model, two models side by side). Declared budgets
    # are core-hours = steps x batch x the per-pair step time measured with one thread on an idle 2-core machine
    # (primary 1.6 s, joint 3.4 s, meta 13.4 s per pair, indoor, aux_points=1024; docs/training.md), rounded up.
    return TrainingRecipe(
        name=name,
        description=description,
        domain=domain,
        model=ModelSpec(backbone=backbone, head=head, max_correspondences=2000, descriptor_weight=1.0, **model),
        # Outdoor clouds are ~1.6x larger after voxelisation (6.3 s vs 4.2 s per step measured side by side).
        # The shipped outdoor run did 500 steps, still improving (validation RR 62.5 % at 400, 84.4 % at 500), and
        # was extended to 1000 (tools/extend_run.py: steps 501-1000 with a fresh Adam; its model card says so).
        primary=StageSpec(steps=1000, lr=1e-3, batch_size=2, val_every=250 if indoor else 200,
                          checkpoint_every=25, cpu_budget_hours=1.0 if indoor else 2.2, grad_clip=10.0),
        # The meta stage diverged in the first outdoor run (outer gradient norms 1e7-1e17) under tta.norm="frozen";
        # see the norm comment below. Outdoor skips the joint stage: there it cut
        # validation RR from 90.6 % to 59.4 % (the indoor run showed why: the auxiliary passes had moved the
        # BatchNorm statistics, which run_recipe now re-estimates after the stage; the outdoor joint stage has not
        # been rerun since). Without trained auxiliary heads the outdoor model runs with TTA off (tta.steps = 0).
        joint=StageSpec(steps=60 if indoor else 0, lr=1e-3, batch_size=4, val_every=0, checkpoint_every=10,
                        cpu_budget_hours=0.25 if indoor else 0.0, aux_weight=1.0),
        # Indoor: 40 second-order meta-auxiliary steps (Algorithm 1, the paper's α = 2.5e-5), 969 s measured under
        # tta.norm="batch" (outer gradient norms median 1.5). Outdoor has no trained auxiliary heads to meta-train.
        meta=StageSpec(steps=40 if indoor else 0, lr=1e-4, batch_size=2, val_every=0, checkpoint_every=4,
                       cpu_budget_hours=0.3 if indoor else 0.0, inner_steps=5, inner_lr=2.5e-5, first_order=False,
                       aux_weight=1.0),
        # norm="batch": trained one pair per batch, the BatchNorm layers expect the pair's own statistics; with
        # running averages PointDSC's logits come out offset by hundreds, and every loss on them (L_pri in the
        # meta stage's outer step, the correspondence task at test time) explodes. Only the meta stage and test
        # time read this (the shipped outdoor model predates the change and gets it from its card).
        tta=TTASpec(steps=5 if indoor else 0, lr=2.5e-5, optimizer="sgd", adapt=("auto",), norm="batch",
                    aux_points=1024),
        seed=0,
    )


def _outdoor_aux() -> TrainingRecipe:
    """Auxiliary heads for the shipped outdoor model: its weights, then joint and meta-auxiliary training only."""
    base = _real("pointdsc-outdoor-aux", "pointdsc", False,
                 "pointdsc-outdoor + joint and meta-auxiliary training (trained auxiliary heads, so TTA on)")
    return base.replace(
        init="pointdsc-outdoor",
        primary=dataclasses.replace(base.primary, steps=0, val_every=0, cpu_budget_hours=0.0),
        # lr 1e-4, a tenth of the indoor joint stage's: the encoder and head are trained already, and the indoor
        # joint stage at 1e-3 cost validation recall (78 -> 59 %) that only the meta stage won back.
        # Budgets: outdoor steps cost ~1.6x indoor's (see the primary comment in _real).
        joint=dataclasses.replace(base.joint, steps=60, lr=1e-4, cpu_budget_hours=0.4, val_every=30),
        meta=dataclasses.replace(base.meta, steps=24, cpu_budget_hours=0.35, val_every=12),
        tta=dataclasses.replace(base.tta, steps=5),
    )


def _any_heading(indoor: bool) -> TrainingRecipe:
    """A shipped PointDSC model fine-tuned for any heading: every training source turned about the world's vertical
    (in its sensor frame) by a uniform random angle, on top of the per-cloud augmentation, so the descriptor must
    match a scan in any heading. The validation split is turned the same way.

    The shipped encoders saw 30 / 15 deg and register few pairs turned beyond 45 deg (docs/rotation.md). Learning
    full rotation from scratch did not look affordable on a CPU (full-sphere augmentation indoors: 12.5 % validation
    RR after 250 steps), so this starts from the trained model and learns one more degree of freedom. Primary stage
    only: the indoor model's auxiliary heads would no longer fit the new encoder, so both run without TTA.
    """
    init = "pointdsc-indoor" if indoor else "pointdsc-outdoor"
    base = _real(f"{init}-yaw", "pointdsc", indoor,
                 f"{init} fine-tuned on sources turned by a uniform random heading (any yaw)")
    return base.replace(
        init=init,
        domain=dataclasses.replace(base.domain, overrides={"max_rotation_deg": 180.0, "rotation_axis": "vertical"}),
        primary=dataclasses.replace(base.primary, steps=600, val_every=100, cpu_budget_hours=0.8 if indoor else 0.7),
        joint=dataclasses.replace(base.joint, steps=0, cpu_budget_hours=0.0),
        meta=dataclasses.replace(base.meta, steps=0, cpu_budget_hours=0.0),
        tta=dataclasses.replace(base.tta, steps=0),
    )


#: FCGF's official widths (its release's encoder / decoder channels at strides 1, 2, 4, 8).
FCGF_OFFICIAL_WIDTHS = ((32, 64, 128, 256), (64, 64, 64, 128))


def with_fcgf_widths(recipe: TrainingRecipe, widths: tuple[tuple[int, ...], tuple[int, ...]], name: str,
                     description: str | None = None) -> TrainingRecipe:
    """The same recipe with other FCGF widths, ``(encoder, decoder)`` channels at strides 1, 2, 4, 8, and nothing
    else changed (the encoder-width experiment, docs/training.md)."""
    channels, tr_channels = widths
    return recipe.replace(
        name=name, description=description or f"{recipe.name} with FCGF widths {channels} / {tr_channels}",
        model=dataclasses.replace(recipe.model, fcgf_channels=channels, fcgf_tr_channels=tr_channels))


def _wider_indoor(name: str, widths: tuple[tuple[int, int, int, int], tuple[int, int, int, int]], what: str,
                  budgets: tuple[float, float, float]) -> TrainingRecipe:
    """``pointdsc-indoor`` with wider FCGF widths, the three stages, training seed 1.

    The encoder-width experiment (docs/training.md) trained its primary stage with training seed 1 first, as
    ``experiments/train_seeds.py --recipe <name> --seeds 1``; this recipe is that run with its joint and meta stages
    (``tools/extend_run.py`` continues the finished primary run), so its seed is 1. ``budgets`` are the declared CPU
    hours of the primary, joint and meta stages.
    """
    channels, tr_channels = widths
    base = with_fcgf_widths(_real("pointdsc-indoor", "pointdsc", True, ""), widths, name,
                            f"pointdsc-indoor with {what} widths {channels} / {tr_channels}")
    primary, joint, meta = budgets
    return base.replace(
        seed=1,
        primary=dataclasses.replace(base.primary, cpu_budget_hours=primary),
        joint=dataclasses.replace(base.joint, cpu_budget_hours=joint),
        meta=dataclasses.replace(base.meta, cpu_budget_hours=meta),
    )


#: The widest FCGF that fits the 30 MiB weights budget beside the other shipped models (3.5 M encoder parameters,
#: 7.5 MB in float16), after FCGF's official widths (8.8 M, 18 MB) beat the recipe's (docs/training.md).
MID_INDOOR_WIDTHS = ((24, 48, 96, 128), (48, 48, 48, 96))


#: DHVR's Hough bins at 30 cm voxels. Upstream has no KITTI setting (its 0.02 m / 0.02 rad are for 5 cm voxels).
#: Translation votes scatter with the voxel, so the translation bin scales with it (0.4 voxel in both domains);
#: rotation votes scatter with noise over triplet edge length, both in voxels, so that bin stays. Untrained refiner
#: (plain Hough voting) on the recipe's 32 validation pairs, 2026-12-23: 100 % RR with 0.02 m and with 0.12 m bins;
#: on the first 4 pairs 0.12 m gives 9.5k-22k occupied bins instead of 12k-30k and 1.3-2.9 s instead of 1.9-3.8 s.
_DHVR_OUTDOOR_BINS: dict[str, Any] = {"t_binsize": 0.12, "r_binsize": 0.02}


def _shared_encoder(name: str, backbone: str, description: str, indoor: bool = True,
                    inlier_net: dict[str, Any] | None = None) -> TrainingRecipe:
    """Another head on a shipped PointDSC model's encoder: its FCGF and auxiliary heads, a fresh head.

    Indoor heads start from ``pointdsc-indoor``, outdoor ones from ``pointdsc-outdoor-aux`` (the outdoor model with
    trained auxiliary heads).

    As upstream DGR and DHVR train their networks on a fixed, pretrained FCGF, the primary stage trains the head
    alone (``descriptor_weight = 0``: neither head's loss reaches the encoder, see their module docstrings). Without
    the encoder's backward pass a primary step costs ~1-2 s instead of the 13-22 s the full recipe measured (two
    jobs on two cores), which is what makes both heads trainable here.
    """
    base = _real(name, backbone, indoor, description)
    if backbone == "dhvr":
        # One positive bin among tens of thousands: plain BCE (upstream's) drove validation RR from 34 % (the
        # untrained refiner is plain Hough voting) to 16 % in 250 steps; the balanced positive keeps the ranking.
        head: dict[str, Any] = {"bin_pos_weight": "balanced"}
        if not indoor:
            head.update(_DHVR_OUTDOOR_BINS)
        base = base.replace(model=dataclasses.replace(base.model, head=head),
                            primary=dataclasses.replace(base.primary, val_every=200 if indoor else 100))
    else:
        # After 300 steps with upstream's defaults (unbalanced BCE, every one-way match: K ~ 5k at 5-20 %
        # inliers) the inlier network ranked inliers near chance (AUC 0.52-0.66 on 6 validation pairs at step 325,
        # RR 3 % at step 250; experiments/head_diagnostics.py). DGR's own "balanced" option and the cap the PointDSC
        # head uses (best 2000 by feature distance) give it a learnable signal in a CPU-sized run.
        head = {"balanced_bce": True, "max_correspondences": base.model.max_correspondences}
        if inlier_net is not None:
            head["inlier_net"] = inlier_net
        base = base.replace(model=dataclasses.replace(base.model, head=head))
    if indoor:
        return base.replace(
            init="pointdsc-indoor",
            init_modules=("model.encoder", "aux_tasks"),
            model=dataclasses.replace(base.model, descriptor_weight=0.0),
            primary=dataclasses.replace(base.primary, steps=1000, cpu_budget_hours=0.6),
            # lr 1e-4 as in pointdsc-outdoor-aux: the encoder and the auxiliary heads come trained; the joint stage
            # mainly fits the balancer and the correspondence task on the new head.
            # Probe (two jobs on two cores): joint ~6-11 s and meta ~10 s per step.
            joint=dataclasses.replace(base.joint, steps=60, lr=1e-4, cpu_budget_hours=0.25, val_every=30),
            meta=dataclasses.replace(base.meta, steps=40, cpu_budget_hours=0.3, val_every=20),
        )
    # Outdoor: the joint and meta stages of pointdsc-outdoor-aux, whose encoder and auxiliary heads it starts from.
    # DHVR's primary stage is short: untrained, its refiner already registers all 32 validation pairs (see
    # _DHVR_OUTDOOR_BINS), and dhvr-indoor's validation RR was 6 points short of its final value at step 200.
    steps = 300 if backbone == "dhvr" else 1000
    return base.replace(
        init="pointdsc-outdoor-aux",
        init_modules=("model.encoder", "aux_tasks"),
        model=dataclasses.replace(base.model, descriptor_weight=0.0),
        primary=dataclasses.replace(base.primary, steps=steps, cpu_budget_hours=0.6),
        joint=dataclasses.replace(base.joint, steps=60, lr=1e-4, cpu_budget_hours=0.4, val_every=30),
        meta=dataclasses.replace(base.meta, steps=24, cpu_budget_hours=0.35, val_every=12),
        tta=dataclasses.replace(base.tta, steps=5),
    )


def _dgr_outdoor_aux() -> TrainingRecipe:
    """``dgr-outdoor``'s joint and meta stages again, on the shipped ``dgr-outdoor`` (its primary stage), with FCGF's
    descriptor loss back in ``L_pri``.

    In ``dgr-outdoor``'s own run (``descriptor_weight = 0`` throughout) the joint stage cut validation RR with both
    refinements from 100 % to 71.9 % (32 pairs), and both parts moved: the joint head on the primary encoder gave
    71.9 %, the primary head on the joint encoder 65.6 %. With the descriptor loss at 0 only ``L_aux`` trains the
    encoder there, so the descriptor the matching needs drifts (``pointdsc-outdoor-aux``'s joint and meta stages keep
    the loss). Same stage settings as ``dgr-outdoor``'s. With the loss back, 200 validation pairs with both
    refinements: 91.5 % (dgr-outdoor) -> 92.5 % (end of joint) -> 93.0 % (end of meta; docs/training.md).
    """
    base = _shared_encoder("dgr-outdoor-aux", "dgr",
                           "dgr-outdoor + joint and meta-auxiliary training with FCGF's descriptor loss kept",
                           indoor=False)
    return base.replace(
        init="dgr-outdoor",
        init_modules=(),
        primary=dataclasses.replace(base.primary, steps=0, val_every=0, cpu_budget_hours=0.0),
        joint=dataclasses.replace(base.joint, descriptor_weight=1.0),
        meta=dataclasses.replace(base.meta, descriptor_weight=1.0),
    )


def _smoke() -> TrainingRecipe:
    return TrainingRecipe(
        name="smoke",
        description="tiny models on small object pairs: all three stages in seconds (tests, CI, plumbing checks)",
        domain=DomainSpec(name="object", overrides={"num_points": 256}, train_pairs=4, train_seed=0,
                          val_pairs=2, val_seed=1, thresholds="indoor", rotation_augmentation_deg=30.0,
                          jitter_m=0.0005, cache=False),
        model=ModelSpec(backbone="pointdsc", voxel_size=0.01, fcgf_channels=(4, 8, 8, 8),
                        fcgf_tr_channels=(8, 8, 8, 8), feature_dim=8, conv1_kernel_size=3,
                        head=dict(num_layers=1, num_channels=8, inlier_threshold=0.02, sigma_d=0.02,
                                  nms_radius=0.02, k=8),
                        max_correspondences=128, descriptor_weight=1.0,
                        aux_tasks=("reconstruction", "correspondence")),
        primary=StageSpec(steps=3, lr=1e-3, batch_size=2, val_every=2, checkpoint_every=1, cpu_budget_hours=0.001),
        joint=StageSpec(steps=2, lr=1e-3, batch_size=2, val_every=0, checkpoint_every=1, cpu_budget_hours=0.001),
        meta=StageSpec(steps=2, lr=1e-4, batch_size=2, val_every=0, checkpoint_every=1, cpu_budget_hours=0.001,
                       inner_steps=1, inner_lr=1e-3, first_order=True),
        tta=TTASpec(steps=1, lr=1e-3),
        seed=0,
    )


#: Built-in recipes by name.
RECIPES: dict[str, TrainingRecipe] = {
    r.name: r
    for r in [
        _real("pointdsc-indoor", "pointdsc", True, "FCGF + PointDSC on synthetic RGB-D rooms (3DMatch-like, 5 cm)"),
        # Declared before the runs; measured (one thread beside another job): official widths primary 3854 s, joint
        # 1197 s, meta 852 s; mid widths 2185 s, 638 s, 924 s.
        _wider_indoor("pointdsc-indoor-fcgf", FCGF_OFFICIAL_WIDTHS, "FCGF's official", (1.2, 0.5, 0.8)),
        _wider_indoor("pointdsc-indoor-mid", MID_INDOOR_WIDTHS, "mid-size FCGF", (1.2, 0.5, 0.8)),
        _real("pointdsc-outdoor", "pointdsc", False,
              "FCGF + PointDSC on synthetic LiDAR streets (KITTI-like, 30 cm)"),
        _outdoor_aux(),
        _any_heading(indoor=True),
        _any_heading(indoor=False),
        _shared_encoder("dgr-indoor", "dgr", "pointdsc-indoor's FCGF + a DGR head on synthetic RGB-D rooms"),
        # The fast k-NN head above sees 16 neighbours in 6-D, where the rigidity cue is weak (AUC 0.72 against 0.96
        # over all correspondences, experiments/dgr_receptive_field.py); DGR's own 6-D ResUNet reaches further
        # through its strided levels. Widths a quarter to an eighth of upstream's: 5.2 M parameters (10 MB in
        # float16; upstream's widths have 236 M) and ~1.2 s per pair forward + backward on one core. Its run was
        # stopped at step 500 with 21.9 % validation RR, by the rule set before it (docs/training.md).
        _shared_encoder("dgr6d-indoor", "dgr",
                        "pointdsc-indoor's FCGF + DGR's 6-D ResUNet inlier network (narrow) on synthetic RGB-D rooms",
                        inlier_net={"type": "sparse", "channels": [8, 16, 16, 32], "tr_channels": [16, 16, 16, 16]}),
        _shared_encoder("dhvr-indoor", "dhvr", "pointdsc-indoor's FCGF + a DHVR head on synthetic RGB-D rooms"),
        _shared_encoder("dgr-outdoor", "dgr", "pointdsc-outdoor-aux's FCGF + a DGR head on synthetic LiDAR streets",
                        indoor=False),
        _shared_encoder("dhvr-outdoor", "dhvr", "pointdsc-outdoor-aux's FCGF + a DHVR head on synthetic LiDAR streets",
                        indoor=False),
        _dgr_outdoor_aux(),
        _smoke(),
    ]
}


def get_recipe(recipe: str | os.PathLike | TrainingRecipe) -> TrainingRecipe:
    """A built-in recipe by name, a recipe JSON file by path, or a :class:`TrainingRecipe` passed through.

    Raises:
        ValueError: neither a built-in name nor a readable recipe file (the message lists the built-ins).
    """
    if isinstance(recipe, TrainingRecipe):
        return recipe
    if isinstance(recipe, str) and recipe in RECIPES:
        return RECIPES[recipe]
    if isinstance(recipe, (str, os.PathLike)):
        path = Path(recipe)
        if path.suffix == ".json" or path.exists():
            return TrainingRecipe.load(path)
        raise ValueError(f"unknown recipe {os.fspath(recipe)!r}: not a built-in ({sorted(RECIPES)}) "
                         "nor an existing JSON file")
    raise TypeError(f"recipe must be a name, a JSON path or a TrainingRecipe, got {type(recipe).__name__}")
