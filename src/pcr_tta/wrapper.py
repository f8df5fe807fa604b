"""TTAWrapper: per-pair test-time adaptation of any :class:`~pcr_tta.RegistrationModel`."""

from __future__ import annotations

import contextlib
import difflib
import fnmatch
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Literal, Mapping, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _NormBase

from ._checks import check_preprocessed_points
from ._inputs import InputFrame, model_inputs, warn_if_sparse
from .auxiliary import AuxContext, AuxiliaryTask, LossBalancer, build_task
from .auxiliary.base import subsample_indices
from .auxiliary.encodings import EncodingCache, cache_level
from .functional import InnerLoopConfig, call_method, inner_loop
from .protocol import RegistrationModel
from .rotation_search import RotationSearch, search_rotations
from .types import RegistrationPair, RegistrationResult

__all__ = [
    "TTAWrapper", "TTADiagnostics", "Adaptation", "DEFAULT_AUX_TASKS", "DEFAULT_ADAPT", "NormPolicy", "AcceptRule",
    "Resample",
]

DEFAULT_AUX_TASKS = ("reconstruction", "byol", "correspondence")
#: Parameters adapted by default: ``"auto"`` is the encoder's tail (when the model splits its encoder, see
#: :meth:`~pcr_tta.RegistrationModel.encoder_tail`; else the whole encoder) plus the primary and auxiliary heads.
DEFAULT_ADAPT = "auto"
NormPolicy = Literal["frozen", "batch"]
Resample = Literal["call", "step"]
_NORM_LAYERS = (_NormBase, nn.LayerNorm, nn.GroupNorm)
AcceptFn = Callable[[RegistrationResult, RegistrationResult, "TTADiagnostics"], bool]
AcceptRule = Union[None, Literal["loss_decreased", "inlier_ratio"], AcceptFn]
PointsLike = Union[Tensor, np.ndarray]


def _check_norm_policy(norm: Any) -> None:
    """``ValueError`` unless ``norm`` is a :data:`NormPolicy`."""
    if norm not in ("frozen", "batch"):
        raise ValueError(f"norm must be 'frozen' or 'batch', got {norm!r}")


def _check_accept_rule(accept: Any) -> None:
    """``ValueError`` unless ``accept`` is an :data:`AcceptRule`."""
    if not (accept is None or callable(accept) or accept in ("loss_decreased", "inlier_ratio")):
        raise ValueError(f"accept must be None, 'loss_decreased', 'inlier_ratio' or a callable, got {accept!r}")


def _check_early_exit(threshold: Any) -> None:
    """``ValueError`` unless ``threshold`` is ``None`` or a number in ``[0, 1]``."""
    if threshold is not None and not (
        isinstance(threshold, (int, float)) and not isinstance(threshold, bool) and 0.0 <= threshold <= 1.0
    ):
        raise ValueError(f"early_exit must be None or an inlier ratio in [0, 1], got {threshold!r}")


def _check_rotation_search(search: Any) -> None:
    _as_rotation_search(search)


def _as_rotation_search(search: Any) -> RotationSearch | None:
    if search is None or isinstance(search, RotationSearch):
        return search
    if isinstance(search, str):
        return RotationSearch.parse(search)
    raise TypeError(f"rotation_search must be None, a RotationSearch or a spec such as 'yaw:8', got {search!r}")


def _check_divergence_ratio(ratio: Any) -> None:
    """``ValueError`` unless ``ratio`` is ``None`` or a finite number > 1."""
    if ratio is not None and not (isinstance(ratio, (int, float)) and math.isfinite(ratio) and ratio > 1):
        raise ValueError(f"divergence_ratio must be None or a finite number > 1, got {ratio!r}")


@dataclass
class TTADiagnostics:
    """What happened while adapting one pair.

    Attributes:
        steps: gradient steps requested.
        losses: total auxiliary loss before each step; with ``accept="loss_decreased"`` also the loss after the
            last step, evaluated on the same random draws as the first entry.
        task_losses: per-task losses before each step.
        finite: ``False`` if a loss, gradient or parameter became NaN/inf (the unadapted prediction is then used).
        accepted: whether the adapted prediction was used (``False``: fell back to the unadapted one).
        fallback_reason: why it fell back, or ``None``.
        early_exit: ``True`` when adaptation was skipped because the unadapted model was already confident
            (``early_exit`` threshold; then ``accepted`` is ``False`` and no step was taken).
        adapt_seconds: time spent adapting (preprocessing, plans and the inner loop).
        total_seconds: time of the whole call (adaptation + registration).
        cache_level: how much encoder work was reused across steps (see :mod:`pcr_tta.auxiliary.encodings`).
        skipped_tasks: auxiliary tasks left out of the objective because their loss carries no gradient to
            this model (:meth:`~pcr_tta.auxiliary.AuxiliaryTask.differentiable_for`; e.g. the correspondence task
            on DHVR, whose logits are pseudo logits). ``losses`` and ``task_losses`` are over the other tasks.
        phases: seconds per phase of the call: ``preprocess``, ``plans`` (random draws and everything that does
            not depend on the adapted parameters), ``loss`` / ``grad`` / ``update`` (summed over the steps),
            ``final_loss``, ``register`` (with the adapted parameters), ``register_base`` (without).
    """

    steps: int
    losses: list[float] = field(default_factory=list)
    task_losses: list[dict[str, float]] = field(default_factory=list)
    finite: bool = True
    accepted: bool = True
    fallback_reason: str | None = None
    early_exit: bool = False
    adapt_seconds: float = 0.0
    total_seconds: float = 0.0
    cache_level: str = "none"
    skipped_tasks: list[str] = field(default_factory=list)
    phases: dict[str, float] = field(default_factory=dict)


@dataclass
class Adaptation:
    """Adapted parameters for one pair (names as in ``TTAWrapper.named_parameters()``) and diagnostics.

    The tensors are fresh storage: they never alias the wrapped model's parameters.
    """

    params: dict[str, Tensor]
    diagnostics: TTADiagnostics


class TTAWrapper(nn.Module):
    """Test-time adaptation of a registration model with self-supervised auxiliary tasks (Point-TTA).

    ``wrapper(source, target)`` copies the selected parameters into a functional dict, takes ``steps`` gradient steps
    on the balanced auxiliary loss for *this pair only*, and registers the pair with the adapted copy. The wrapped
    model's parameters and buffers are never modified (bit-identical after any number of calls); nothing is
    deep-copied per call.

    Cost (see ``docs/tta-cost.md``): the random draws of the tasks are made once per call (``resample="call"``)
    and whatever the adapted parameters cannot change is computed once per cloud and reused by every step
    (voxelisation and kernel maps; with the encoder frozen its whole output; with only the encoder's tail
    adapting, the trunk before it). ``diagnostics.phases`` says where the time went.

    Args:
        model: any :class:`~pcr_tta.RegistrationModel` (must expose ``feature_dim`` for tasks built by name).
        aux_tasks: a sequence of task names (``"reconstruction"``, ``"byol"``, ``"correspondence"``) and/or
            :class:`~pcr_tta.auxiliary.AuxiliaryTask` instances. Tasks built by name follow the model's dtype and
            device.
        steps: adaptation steps per pair (paper: 5). ``0`` reproduces the base model exactly.
        lr: step size α (paper: 2.5e-5).
        optimizer: ``"sgd"`` or ``"adam"`` (functional; state is fresh for every pair).
        adapt: which parameters adapt — group names, glob patterns over parameter names (``"model.encoder.*"``),
            or a predicate ``name -> bool``. Groups: ``"shared"`` (the encoder), ``"encoder_tail"`` (the encoder's
            last layers after its split point, e.g. FCGF's 1x1 output convolutions), ``"norm"`` (affine
            parameters of the model's normalisation layers, TENT-style), ``"primary"`` (rejection/solver),
            ``"auxiliary"`` (task heads), ``"all"`` (shared + primary + auxiliary, the paper's choice) and
            ``"auto"`` (default: ``encoder_tail`` + primary + auxiliary, or ``all`` when the model does not split
            its encoder). The balancer's ``c`` are always frozen at test time.
        norm: normalisation-layer policy during adaptation and registration. ``"frozen"`` (default): the whole
            model runs in eval mode, BatchNorm uses its running statistics (one pair is the batch, so batch
            statistics would be those of a single cloud). ``"batch"``: BatchNorm/InstanceNorm layers normalise with
            the current cloud's statistics; running statistics are written only into per-call buffer copies.
            GroupNorm/LayerNorm behave the same under both.
        accept: optional acceptance rule deciding whether the adapted prediction replaces the unadapted one:
            ``"loss_decreased"`` (auxiliary loss after adaptation below the initial one, both on the same random
            draws), ``"inlier_ratio"`` (the adapted rejector does not call fewer correspondences inliers), or a
            callable ``(base_result, adapted_result, diagnostics) -> bool``. Non-finite losses, a diverging loss
            and a failing adapted registration always fall back.
        task_weights: fixed weights per task name instead of the learnable ``softmax(1/(2c²))`` balancing.
        task_options: keyword arguments per task name for tasks built by name,
            e.g. ``{"correspondence": {"max_translation": 0.3}}`` (unknown names are errors).
        seed: seed of the per-call ``torch.Generator`` used when no generator is passed (calls are repeatable).
        grad_clip: optional max gradient norm per adaptation step.
        resample: when the tasks make their random draws (views, subsets, motions): ``"call"`` (default) once per
            call, so every step descends the same objective and its view-dependent work is reused; ``"step"``
            anew before every step (stochastic steps, the behaviour before 0.2).
        aux_points: if set, the auxiliary tasks see a seeded random subset of at most this many points of each
            preprocessed cloud (registration still uses all of them). Cheaper, but it changes the maths: the
            tasks' losses are those of sparser clouds (for voxel encoders, a sparser occupancy).
        reuse_encodings: reuse parameter-independent encoder work across steps (exact; ``False`` recomputes
            everything, for debugging and for the benchmarks' equivalence checks).
        divergence_ratio: fall back to the unadapted prediction when a step's auxiliary loss exceeds this multiple
            of the initial one (``None``: no guard).
        early_exit: skip adaptation when the unadapted registration's inlier ratio (the fraction of
            correspondences its rejector calls inliers) is at least this, in ``[0, 1]``: the model is already
            confident, so the pair costs one plain registration (``None``: always adapt). Confident pairs cannot be
            made worse; the others are adapted as before and pay for the check (one plain registration, reused as
            the fallback and by ``accept``), so it saves time only when many pairs exit.
        rotation_search: register the source under several candidate rotations and keep the best-supported
            estimate, for pairs whose relative rotation exceeds what the encoder is robust to: a
            :class:`~pcr_tta.RotationSearch` or a spec (``"yaw:8"``, ``"group:I"``); ``None`` (default): one
            registration. Every registration of a call searches (the unadapted and the adapted one), each candidate
            costing one registration; adaptation itself is unchanged. Its support threshold defaults to the model's
            ``inlier_threshold``. See :mod:`pcr_tta.rotation_search`.

    Note:
        A call temporarily switches module train/eval flags and restores them afterwards, so one wrapper must not
        be called from several threads at once.
    """

    def __init__(
        self,
        model: RegistrationModel,
        aux_tasks: Sequence[str | AuxiliaryTask] = DEFAULT_AUX_TASKS,
        *,
        steps: int = 5,
        lr: float = 2.5e-5,
        optimizer: Literal["sgd", "adam"] = "sgd",
        adapt: str | Sequence[str] | Callable[[str], bool] = DEFAULT_ADAPT,
        norm: NormPolicy = "frozen",
        accept: AcceptRule = None,
        task_weights: Mapping[str, float] | None = None,
        task_options: Mapping[str, Mapping[str, Any]] | None = None,
        seed: int = 0,
        grad_clip: float | None = None,
        resample: Resample = "call",
        aux_points: int | None = None,
        reuse_encodings: bool = True,
        divergence_ratio: float | None = 1e3,
        early_exit: float | None = None,
        rotation_search: RotationSearch | str | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(model, RegistrationModel):
            raise TypeError(
                f"model must be a pcr_tta.RegistrationModel (encode/match/reject/procrustes), got {type(model).__name__}"
            )
        _check_norm_policy(norm)
        _check_accept_rule(accept)
        if resample not in ("call", "step"):
            raise ValueError(f"resample must be 'call' or 'step', got {resample!r}")
        if aux_points is not None and (isinstance(aux_points, bool) or not isinstance(aux_points, int) or aux_points < 3):
            raise ValueError(f"aux_points must be None or an integer >= 3, got {aux_points!r}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        if not 0 <= seed < 2**63:
            raise ValueError(f"seed must be in [0, 2**63) (a torch.Generator seed), got {seed}")
        if task_options is not None and (
            not isinstance(task_options, Mapping) or not all(isinstance(v, Mapping) for v in task_options.values())
        ):
            raise TypeError(
                "task_options must map task names to keyword dicts, e.g. {'correspondence': {'max_translation': 0.3}}"
                f", got {task_options!r}"
            )
        _check_divergence_ratio(divergence_ratio)
        _check_early_exit(early_exit)
        if not isinstance(reuse_encodings, bool):
            raise TypeError(f"reuse_encodings must be a bool, got {type(reuse_encodings).__name__}")
        if isinstance(aux_tasks, (str, AuxiliaryTask)) or not isinstance(aux_tasks, Iterable):
            raise TypeError(
                f"aux_tasks must be a sequence of task names or AuxiliaryTask instances, got {aux_tasks!r} "
                f"(for one task write aux_tasks=[{aux_tasks!r}])"
            )
        self.model = model
        self.aux_tasks = nn.ModuleDict()
        options = dict(task_options or {})
        ref = next(model.parameters(), None)
        for task in aux_tasks:
            if isinstance(task, str):
                feature_dim = getattr(model, "feature_dim", None)
                task = build_task(task, feature_dim=None if feature_dim is None else int(feature_dim),
                                  **dict(options.pop(task, {})))
                if ref is not None and ref.is_floating_point():  # built here, so it follows the model
                    task.to(device=ref.device, dtype=ref.dtype)
            elif not isinstance(task, AuxiliaryTask):
                raise TypeError(f"aux_tasks entries must be names or AuxiliaryTask instances, got {type(task).__name__}")
            if task.name in self.aux_tasks:
                raise ValueError(f"auxiliary task {task.name!r} given twice")
            self.aux_tasks[task.name] = task
        if options:
            raise ValueError(
                f"task_options given for tasks not built by name: {sorted(options)}; tasks are {list(self.aux_tasks)}"
            )
        self.balancer = LossBalancer(list(self.aux_tasks), task_weights)
        if ref is not None and ref.is_floating_point():
            self.balancer.to(device=ref.device, dtype=ref.dtype)
        self.config = InnerLoopConfig(steps=steps, lr=lr, optimizer=optimizer, grad_clip=grad_clip)
        self.norm = norm
        self.accept = accept
        self.seed = seed
        self.resample = resample
        self.aux_points = aux_points
        self.reuse_encodings = reuse_encodings
        self.divergence_ratio = divergence_ratio
        self.constant_tasks()  # refuse, at construction, a task list that cannot adapt this model
        self.early_exit = early_exit
        self.rotation_search = rotation_search
        self.adapt_names = self._resolve(adapt)

    @property
    def rotation_search(self) -> RotationSearch | None:
        """The :class:`~pcr_tta.RotationSearch` every registration uses, or ``None``; assign a spec string or an
        instance to change it (validated)."""
        return self._rotation_search

    @rotation_search.setter
    def rotation_search(self, search: RotationSearch | str | None) -> None:
        self._rotation_search = _as_rotation_search(search)

    # ------------------------------------------------------------------------------------ parameter groups
    def parameter_groups(self) -> dict[str, list[str]]:
        """Parameter names (as in :meth:`named_parameters`) of the groups ``shared``, ``encoder_tail``, ``norm``,
        ``primary``, ``auxiliary``, ``balancer``."""
        model_groups = self.model.parameter_groups()
        norm_params = [
            f"model.{mod_name}.{p_name}" if mod_name else f"model.{p_name}"
            for mod_name, mod in self.model.named_modules()
            if isinstance(mod, _NORM_LAYERS)
            for p_name, _ in mod.named_parameters(recurse=False)
        ]
        return {
            "shared": ["model." + n for n in model_groups["shared"]],
            "encoder_tail": ["model." + n for n in self.model.encoder_tail()],
            "norm": norm_params,
            "primary": ["model." + n for n in model_groups["primary"]],
            "auxiliary": ["aux_tasks." + n for n, _ in self.aux_tasks.named_parameters()],
            "balancer": ["balancer." + n for n, _ in self.balancer.named_parameters()],
        }

    def _resolve(self, adapt: str | Sequence[str] | Callable[[str], bool]) -> list[str]:
        groups = self.parameter_groups()
        groups["all"] = groups["shared"] + groups["primary"] + groups["auxiliary"]
        groups["auto"] = (groups["encoder_tail"] or groups["shared"]) + groups["primary"] + groups["auxiliary"]
        names = [n for n, p in self.named_parameters() if p.requires_grad and not n.startswith("balancer.")]
        selectors = [adapt] if isinstance(adapt, str) else list(adapt) if isinstance(adapt, Iterable) else None
        if callable(adapt):
            chosen = {n for n in names if adapt(n)}
        elif selectors is not None and all(isinstance(a, str) for a in selectors):
            chosen = set()
            for sel in selectors:
                if sel in groups:
                    chosen.update(groups[sel])
                else:
                    hits = {n for n in names if fnmatch.fnmatchcase(n, sel)}
                    if not hits:
                        raise ValueError(
                            f"adapt selector {sel!r} matches no parameter; groups are {sorted(groups)}, "
                            f"names look like {names[:3]}"
                        )
                    chosen.update(hits)
        else:
            raise TypeError(
                f"adapt must be a group name, a glob pattern, a sequence of them or a predicate, got {adapt!r}"
            )
        chosen &= set(names)
        if not chosen and self.config.steps > 0:
            raise ValueError(f"no trainable parameter selected for adaptation by adapt={adapt!r}")
        return [n for n in names if n in chosen]

    def constant_tasks(self) -> list[str]:
        """Auxiliary tasks whose loss carries no gradient to this model, which adaptation leaves out.

        See :meth:`~pcr_tta.auxiliary.AuxiliaryTask.differentiable_for` (e.g. ``"correspondence"`` and
        ``"entropy"`` on DHVR, whose ``reject`` gives pseudo logits).

        Raises:
            ValueError: every task is such a task while ``steps > 0`` (adaptation could not move any parameter).
        """
        constant = [name for name, task in self.aux_tasks.items() if not task.differentiable_for(self.model)]
        if constant and len(constant) == len(self.aux_tasks) and self.config.steps > 0:
            raise ValueError(
                f"no auxiliary task can adapt this model: {constant} carry no gradient to "
                f"{type(self.model).__name__} (its reject() logits are not differentiable); add a task that does, "
                "e.g. 'reconstruction' or 'byol', or set steps=0"
            )
        return constant

    # ------------------------------------------------------------------------------------------ internals
    def aux_objective(self, source: Tensor, target: Tensor, ctx: AuxContext) -> tuple[Tensor, dict[str, Tensor]]:
        """Balanced auxiliary loss on preprocessed clouds: ``(L_aux, {task: ℓ_task})``. Never sees ground truth."""
        return self.aux_objective_from_plans(self.aux_plans(source, target, ctx), ctx)

    def aux_inputs(self, source: Tensor, target: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """The clouds the auxiliary tasks see: the preprocessed ones, or a seeded subset of ``aux_points`` of each.

        Test-time adaptation and :class:`~pcr_tta.MetaAuxTrainer` both go through here, so training sees what
        adaptation sees.
        """
        if self.aux_points is None:
            return source, target
        with torch.no_grad():
            src = source[subsample_indices(source.shape[0], self.aux_points, generator, source.device)]
            tgt = target[subsample_indices(target.shape[0], self.aux_points, generator, target.device)]
        return src, tgt

    def aux_plans(self, source: Tensor, target: Tensor, ctx: AuxContext) -> dict[str, Any]:
        """Every task's :meth:`~pcr_tta.auxiliary.AuxiliaryTask.prepare` (its random draws), in task order."""
        with torch.no_grad():
            return {name: task.prepare(self.model, source, target, ctx) for name, task in self.aux_tasks.items()}

    def aux_objective_from_plans(
        self, plans: Mapping[str, Any], ctx: AuxContext
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``(L_aux, {task: ℓ_task})`` for the plans of :meth:`aux_plans`, with the current parameters."""
        skip = ctx.constant_tasks
        per_task = {name: task.loss_from_plan(self.model, plans[name], ctx)
                    for name, task in self.aux_tasks.items() if name not in skip}
        if skip:  # a left-out task adds a constant to L_aux: zero in its place changes no gradient, no other weight
            zero = next(iter(per_task.values())).new_zeros(())  # some task is left (constant_tasks refuses none)
            return self.balancer({**per_task, **dict.fromkeys(skip, zero)}), per_task
        return self.balancer(per_task), per_task

    def aux_loss_fn(
        self,
        source: Tensor,
        target: Tensor,
        ctx: AuxContext,
        state: Mapping[str, Tensor],
        *,
        resample: Resample | None = None,
    ) -> Callable[[Mapping[str, Tensor]], tuple[Tensor, dict[str, Tensor]]]:
        """The inner-loop objective ``params -> (L_aux, per_task)`` on preprocessed clouds, used by test-time
        adaptation and by :class:`~pcr_tta.MetaAuxTrainer`'s inner loop alike.

        With ``resample="call"`` the plans are drawn here, once; with ``"step"`` at every evaluation. ``state`` is
        the functional state the adapted ``params`` override (``functional_state()`` at test time, the live
        parameters during meta-training).
        """
        resample = resample or self.resample
        plans = call_method(self, state, "aux_plans", source, target, ctx) if resample == "call" else None

        def loss_fn(params: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
            full = {**state, **params}
            current = plans if plans is not None else call_method(self, full, "aux_plans", source, target, ctx)
            return call_method(self, full, "aux_objective_from_plans", current, ctx)

        return loss_fn

    def primary_objective(
        self, source: Tensor, target: Tensor, T_target_source: Tensor
    ) -> tuple[Tensor, RegistrationResult]:
        """Supervised loss of the model on raw clouds: ``(L_pri, result)``."""
        result = self.model(source, target)
        return self.model.primary_loss(source, target, result, T_target_source), result

    def _run_model(self, source: Tensor, target: Tensor) -> RegistrationResult:
        return self.model(source, target)

    def functional_state(self, adapted: Mapping[str, Tensor] | None = None) -> dict[str, Tensor]:
        """Detached parameters (overridden by ``adapted``) plus *cloned* buffers, for :func:`call_method`.

        Buffers are cloned because ``functional_call`` writes in-place buffer updates into the dict it is given;
        cloning keeps the wrapped model's running statistics untouched whatever the norm policy.
        """
        state = {n: p.detach() for n, p in self.named_parameters()}
        state.update({n: b.clone() for n, b in self.named_buffers()})
        if adapted:
            state.update(adapted)
        return state

    def module_prefixes(self) -> dict[int, str]:
        """``id(module) -> "prefix."`` for every submodule (lets tasks find reference tensors of their modules)."""
        return {id(m): (n + "." if n else "") for n, m in self.named_modules()}

    def encoding_cache(self, adapted: Sequence[str] | None = None, *, keep_graph: bool = False) -> EncodingCache:
        """A fresh per-call :class:`~pcr_tta.auxiliary.encodings.EncodingCache` whose reuse is exact when the
        parameters ``adapted`` (default: :attr:`adapt_names`) change between steps."""
        names = set(self.adapt_names if adapted is None else adapted)
        level = cache_level(self.model, names, "model.") if self.reuse_encodings else "none"
        return EncodingCache(level, keep_graph=keep_graph)

    @contextlib.contextmanager
    def norm_mode(self) -> Iterator[None]:
        """Apply the norm policy for the duration of a block and restore every module's train/eval flag."""
        flags = [(m, m.training) for m in self.modules()]
        try:
            self.eval()
            if self.norm == "batch":
                for m in self.modules():
                    if isinstance(m, _NormBase):
                        m.train()
            yield
        finally:
            for m, flag in flags:
                m.training = flag

    def _inputs(
        self, source: PointsLike | RegistrationPair, target: PointsLike | None
    ) -> tuple[Tensor, Tensor, InputFrame]:
        """The clouds as the model's tensors, and the frame the result goes back to (:mod:`pcr_tta._inputs`)."""
        if isinstance(source, RegistrationPair):
            if target is not None:
                raise ValueError("pass either a RegistrationPair or (source, target), not both")
            source, target = source.source, source.target  # never reads the ground truth
        if target is None:
            raise ValueError("target cloud is missing: call wrapper(source, target) or wrapper(pair)")
        ref = next(self.model.parameters(), None)
        src, tgt, frame = model_inputs(source, target, None if ref is None else ref.dtype,
                                       None if ref is None else ref.device, self._voxel_size())
        if src.is_inference() or tgt.is_inference():
            # Tensors made under inference_mode cannot be saved for backward; adapting on normal copies makes TTA
            # work there too instead of silently skipping it (callers run inside torch.inference_mode(False)).
            src, tgt = src.clone(), tgt.clone()
        return src, tgt, frame

    def _voxel_size(self) -> float | None:
        v = getattr(self.model, "voxel_size", None)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 else None

    def _returned(self, result: RegistrationResult, frame: InputFrame) -> RegistrationResult:
        warn_if_sparse(result, self._voxel_size())
        return frame.restore(result)

    @staticmethod
    def _check_generator(generator: torch.Generator | None) -> None:
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")

    def _check_params(self, params: Mapping[str, Tensor]) -> None:
        own = dict(self.named_parameters())
        unknown = [n for n in params if n not in own]
        if unknown:
            hints = {n: difflib.get_close_matches(n, own, n=1) for n in unknown}
            said = ", ".join(f"{n!r}" + (f" (did you mean {h[0]!r}?)" if h else "") for n, h in hints.items())
            raise ValueError(f"params has names that are not parameters of this wrapper: {said}")
        for n, t in params.items():
            if not isinstance(t, Tensor):
                raise TypeError(f"params[{n!r}] must be a tensor, got {type(t).__name__}")
            if t.shape != own[n].shape or t.dtype != own[n].dtype or t.device != own[n].device:
                raise ValueError(
                    f"params[{n!r}] is {tuple(t.shape)} {t.dtype} on {t.device}, the parameter is "
                    f"{tuple(own[n].shape)} {own[n].dtype} on {own[n].device}"
                )

    # ---------------------------------------------------------------------------------------------- public
    def adapt(
        self,
        source: PointsLike | RegistrationPair,
        target: PointsLike | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> Adaptation:
        """Adapt a copy of the selected parameters to one pair and return it (the model is not touched).

        Args:
            source: ``(N, 3)`` source cloud (metres) or a :class:`~pcr_tta.RegistrationPair`.
            target: ``(M, 3)`` target cloud (omit when passing a pair).
            generator: randomness of the auxiliary tasks (default: a fresh generator seeded with ``seed``).
        """
        self._check_generator(generator)
        with torch.inference_mode(False):  # adaptation needs autograd even when the caller is in inference mode
            src, tgt, _ = self._inputs(source, target)
            return self._adapt(src, tgt, generator)

    def _adapt(self, src: Tensor, tgt: Tensor, generator: torch.Generator | None) -> Adaptation:
        t0 = time.perf_counter()
        diag = TTADiagnostics(steps=self.config.steps)
        phases = diag.phases
        generator = generator if generator is not None else torch.Generator().manual_seed(self.seed)
        live = dict(self.named_parameters())
        start = {n: live[n].detach().clone().requires_grad_(True) for n in self.adapt_names}
        if self.config.steps == 0:
            diag.adapt_seconds = time.perf_counter() - t0
            return Adaptation(params={n: t.detach() for n, t in start.items()}, diagnostics=diag)
        state = self.functional_state()
        cache = self.encoding_cache()
        diag.cache_level = cache.level
        # Their plans are still drawn (the generator's stream, and so every other draw, stays the same).
        constant = self.constant_tasks()
        diag.skipped_tasks = constant
        ctx = AuxContext(
            generator=generator,
            reference={n: p.detach() for n, p in live.items()},  # the pre-adaptation copy is BYOL's target
            prefixes=self.module_prefixes(),
            encodings=cache,
            constant_tasks=frozenset(constant),
        )
        with torch.no_grad(), _timed(phases, "preprocess"):
            src_p, tgt_p = self.model.preprocess(src), self.model.preprocess(tgt)
            check_preprocessed_points(src_p, "source")
            check_preprocessed_points(tgt_p, "target")
            src_p, tgt_p = self.aux_inputs(src_p, tgt_p, generator)
        evaluate_final = self.accept == "loss_decreased"
        with torch.enable_grad(), self.norm_mode():
            with _timed(phases, "plans"):
                loss_fn = self.aux_loss_fn(src_p, tgt_p, ctx, state)
            draws = generator.get_state()
            result = inner_loop(loss_fn, start, self.config)
            phases.update(result.phases)
            if evaluate_final and result.finite:
                # The same draws as the first loss (plans and any draw a task makes inside its loss), so the
                # comparison measures the adaptation, not the luck of a new draw.
                generator.set_state(draws)
                with torch.no_grad(), _timed(phases, "final_loss"):
                    final, _ = loss_fn(result.params)
                result.losses.append(float(final))
                result.finite = math.isfinite(result.losses[-1])
        diag.losses, diag.task_losses, diag.finite = result.losses, result.task_losses, result.finite
        diag.adapt_seconds = time.perf_counter() - t0
        return Adaptation(params={n: t.detach() for n, t in result.params.items()}, diagnostics=diag)

    def register(
        self,
        source: PointsLike | RegistrationPair,
        target: PointsLike | None = None,
        params: Mapping[str, Tensor] | None = None,
    ) -> RegistrationResult:
        """Register without adapting, using the model's own parameters or the given (adapted) ones.

        Args:
            source: ``(N, 3)`` source cloud, metres: a tensor or numpy array of any floating dtype (cast to the
                model's), or a :class:`~pcr_tta.RegistrationPair`.
            target: ``(M, 3)`` target cloud (omit when passing a pair).
            params: adapted parameters from :meth:`adapt` (default: the model's own).

        Returns ``T_target_source`` (4x4, ``y = R x + t``, source → target) in a
        :class:`~pcr_tta.RegistrationResult`, in the clouds' (promoted) dtype. Runs under the wrapper's norm policy
        and without gradients. Float64 clouds beyond 10 km from the origin are registered about a common offset and
        returned in their own frame; a cloud far sparser than the model's voxel (millimetres given as metres)
        warns with :class:`~pcr_tta.SparseCloudWarning` (docs/concepts.md, "Inputs").

        Raises:
            TypeError: integer, bool or non-array clouds.
            ValueError: a cloud of the wrong shape, with NaN/inf or too few points, or on another device than the
                model; ``params`` names something that is not a parameter of this wrapper (a misspelt name would
                otherwise silently register with the model's own tensor), or an entry's shape/dtype/device differs.
        """
        if params:
            self._check_params(params)
        src, tgt, frame = self._inputs(source, target)
        return self._returned(self._register(src, tgt, params), frame)

    def _register(self, src: Tensor, tgt: Tensor, params: Mapping[str, Tensor] | None) -> RegistrationResult:
        def run(source: Tensor, target: Tensor) -> RegistrationResult:
            return call_method(self, self.functional_state(params), "_run_model", source, target)

        with torch.no_grad(), self.norm_mode():
            if self.rotation_search is None:
                return run(src, tgt)
            return search_rotations(run, src, tgt, self.rotation_search,
                                    threshold=float(getattr(self.model, "inlier_threshold", 0.0)) or None)

    def forward(
        self,
        source: PointsLike | RegistrationPair,
        target: PointsLike | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> RegistrationResult:
        """Adapt to the pair, then register it with the adapted parameters.

        Returns a :class:`~pcr_tta.RegistrationResult` whose ``transform`` is ``T_target_source`` and whose
        ``extras["tta"]`` holds the :class:`TTADiagnostics`. The unadapted prediction is returned instead, and the
        diagnostics say why, when: the unadapted model was already confident (``early_exit``, no step taken); the
        loss, a gradient or a parameter became non-finite; the loss diverged
        (``divergence_ratio``); the adapted model failed to register the pair (any error) or gave a non-finite
        transform; or the acceptance rule rejects the adapted prediction.
        """
        with torch.inference_mode(False):  # adaptation needs autograd even when the caller is in inference mode
            return self._forward(source, target, generator)

    def _forward(
        self, source: PointsLike | RegistrationPair, target: PointsLike | None, generator: torch.Generator | None
    ) -> RegistrationResult:
        t0 = time.perf_counter()
        self._check_generator(generator)
        src, tgt, frame = self._inputs(source, target)
        base: RegistrationResult | None = None
        early: dict[str, float] = {}  # phases timed before the adaptation's diagnostics exist
        if self.early_exit is not None and self.config.steps > 0:
            with _timed(early, "register_base"):
                base = self._register(src, tgt, None)
            if base.inlier_ratio >= self.early_exit:
                diag = TTADiagnostics(steps=self.config.steps, accepted=False, early_exit=True, phases=early,
                                      fallback_reason=f"early exit: unadapted inlier ratio {base.inlier_ratio:.3f} "
                                                      f">= {self.early_exit:g}")
                diag.total_seconds = time.perf_counter() - t0
                base.extras["tta"] = diag
                return self._returned(base, frame)
        adaptation = self._adapt(src, tgt, generator)
        diag = adaptation.diagnostics
        phases = diag.phases
        phases.update(early)

        def base_result() -> RegistrationResult:
            nonlocal base
            if base is None:
                with _timed(phases, "register_base"):
                    base = self._register(src, tgt, None)
            return base

        out: RegistrationResult | None = None
        reason = self._pre_registration_veto(diag)
        if reason is None and self.config.steps > 0:
            try:
                with _timed(phases, "register"):
                    out = self._register(src, tgt, adaptation.params)
            except Exception as exc:  # any failure of the *adapted* model: the unadapted one answers instead
                reason = f"adapted model could not register the pair: {type(exc).__name__}: {exc}"
            else:
                if not bool(torch.isfinite(out.transform).all()):
                    reason, out = "adapted registration gave a non-finite transform", None
        elif reason is None:  # steps == 0: the base model is the answer
            out = base_result()
        if reason is None and self.accept is not None and self.config.steps > 0:
            ok, why = self._accepts(base_result(), out, diag)
            if not ok:
                reason = why
        if reason is not None:
            diag.accepted, diag.fallback_reason = False, reason
            out = base_result()
        assert out is not None
        diag.total_seconds = time.perf_counter() - t0
        out.extras["tta"] = diag
        return self._returned(out, frame)

    def _pre_registration_veto(self, diag: TTADiagnostics) -> str | None:
        if not diag.finite:
            return "non-finite auxiliary loss, gradient or parameter"
        if self.divergence_ratio is not None and len(diag.losses) >= 2:
            first = abs(diag.losses[0])
            worst = max(diag.losses[1:])
            if worst > self.divergence_ratio * max(first, 1e-12):
                return f"auxiliary loss diverged ({diag.losses[0]:.4g} -> {worst:.4g})"
        return None

    def _accepts(self, base: RegistrationResult, adapted: RegistrationResult, diag: TTADiagnostics) -> tuple[bool, str]:
        if self.accept == "loss_decreased":
            if len(diag.losses) >= 2 and diag.losses[-1] < diag.losses[0]:
                return True, ""
            return False, "auxiliary loss did not decrease"
        if self.accept == "inlier_ratio":
            if adapted.inlier_ratio >= base.inlier_ratio:
                return True, ""
            return False, f"inlier ratio dropped ({base.inlier_ratio:.3f} -> {adapted.inlier_ratio:.3f})"
        assert callable(self.accept)
        ok = bool(self.accept(base, adapted, diag))
        return ok, "" if ok else "rejected by the acceptance rule"


@contextlib.contextmanager
def _timed(phases: dict[str, float], name: str) -> Iterator[None]:
    tick = time.perf_counter()
    try:
        yield
    finally:
        phases[name] = phases.get(name, 0.0) + time.perf_counter() - tick
