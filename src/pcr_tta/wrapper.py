"""TTAWrapper: per-pair test-time adaptation of any :class:`~pcr_tta.RegistrationModel`."""

from __future__ import annotations

import contextlib
import fnmatch
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Literal, Mapping, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _NormBase

from ._checks import as_points_tensor, check_same_device_dtype
from .auxiliary import AuxContext, AuxiliaryTask, LossBalancer, build_task
from .functional import InnerLoopConfig, InnerLoopResult, call_method, inner_loop
from .geometry import InsufficientPointsError
from .protocol import RegistrationModel
from .types import RegistrationPair, RegistrationResult

__all__ = ["TTAWrapper", "TTADiagnostics", "Adaptation", "DEFAULT_AUX_TASKS", "NormPolicy", "AcceptRule"]

DEFAULT_AUX_TASKS = ("reconstruction", "byol", "correspondence")
NormPolicy = Literal["frozen", "batch"]
AcceptFn = Callable[[RegistrationResult, RegistrationResult, "TTADiagnostics"], bool]
AcceptRule = Union[None, Literal["loss_decreased", "inlier_ratio"], AcceptFn]
PointsLike = Union[Tensor, np.ndarray]


@dataclass
class TTADiagnostics:
    """What happened while adapting one pair.

    Attributes:
        steps: gradient steps requested.
        losses: total auxiliary loss before each step; with an acceptance rule also the loss after the last step.
        task_losses: per-task losses before each step.
        finite: ``False`` if a loss or gradient became NaN/inf (the unadapted prediction is then returned).
        accepted: whether the adapted prediction was used (``False``: fell back to the unadapted one).
        fallback_reason: why it fell back, or ``None``.
        adapt_seconds: time spent in the inner loop.
        total_seconds: time of the whole call (adaptation + registration).
    """

    steps: int
    losses: list[float] = field(default_factory=list)
    task_losses: list[dict[str, float]] = field(default_factory=list)
    finite: bool = True
    accepted: bool = True
    fallback_reason: str | None = None
    adapt_seconds: float = 0.0
    total_seconds: float = 0.0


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

    Args:
        model: any :class:`~pcr_tta.RegistrationModel` (must expose ``feature_dim`` for tasks built by name).
        aux_tasks: task names (``"reconstruction"``, ``"byol"``, ``"correspondence"``) and/or
            :class:`~pcr_tta.auxiliary.AuxiliaryTask` instances.
        steps: adaptation steps per pair (paper: 5). ``0`` reproduces the base model exactly.
        lr: step size α (paper: 2.5e-5).
        optimizer: ``"sgd"`` or ``"adam"`` (functional; state is fresh for every pair).
        adapt: which parameters adapt — group names (``"shared"`` = encoder, ``"primary"`` = rejection/solver,
            ``"auxiliary"`` = task heads, ``"all"``), glob patterns over parameter names (``"model.encoder.*"``),
            or a predicate ``name -> bool``. The balancer's ``c`` are always frozen at test time.
        norm: normalisation-layer policy during adaptation and registration. ``"frozen"`` (default): the whole
            model runs in eval mode, BatchNorm uses its running statistics (one pair is the batch, so batch
            statistics would be those of a single cloud). ``"batch"``: BatchNorm/InstanceNorm layers normalise with
            the current cloud's statistics; running statistics are written only into per-call buffer copies.
            GroupNorm/LayerNorm behave the same under both.
        accept: optional acceptance rule deciding whether the adapted prediction replaces the unadapted one:
            ``"loss_decreased"`` (auxiliary loss after adaptation below the initial one), ``"inlier_ratio"`` (the
            adapted rejector does not call fewer correspondences inliers), or a callable
            ``(base_result, adapted_result, diagnostics) -> bool``. Non-finite losses always fall back.
        task_weights: fixed weights per task name instead of the learnable ``softmax(1/(2c²))`` balancing.
        task_options: keyword arguments per task name for tasks built by name,
            e.g. ``{"correspondence": {"max_translation": 0.3}}``.
        seed: seed of the per-call ``torch.Generator`` used when no generator is passed (calls are repeatable).
        grad_clip: optional max gradient norm per adaptation step.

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
        adapt: str | Sequence[str] | Callable[[str], bool] = ("shared", "primary", "auxiliary"),
        norm: NormPolicy = "frozen",
        accept: AcceptRule = None,
        task_weights: Mapping[str, float] | None = None,
        task_options: Mapping[str, Mapping[str, Any]] | None = None,
        seed: int = 0,
        grad_clip: float | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(model, RegistrationModel):
            raise TypeError(
                f"model must be a pcr_tta.RegistrationModel (encode/match/reject/procrustes), got {type(model).__name__}"
            )
        if norm not in ("frozen", "batch"):
            raise ValueError(f"norm must be 'frozen' or 'batch', got {norm!r}")
        if not (accept is None or callable(accept) or accept in ("loss_decreased", "inlier_ratio")):
            raise ValueError(f"accept must be None, 'loss_decreased', 'inlier_ratio' or a callable, got {accept!r}")
        self.model = model
        self.aux_tasks = nn.ModuleDict()
        options = dict(task_options or {})
        for task in aux_tasks:
            if isinstance(task, str):
                if not hasattr(model, "feature_dim"):
                    raise ValueError(f"building task {task!r} by name needs model.feature_dim (encoder channels)")
                task = build_task(task, feature_dim=int(model.feature_dim), **options.pop(task, {}))
            elif not isinstance(task, AuxiliaryTask):
                raise TypeError(f"aux_tasks entries must be names or AuxiliaryTask instances, got {type(task).__name__}")
            if task.name in self.aux_tasks:
                raise ValueError(f"auxiliary task {task.name!r} given twice")
            self.aux_tasks[task.name] = task
        if options:
            raise ValueError(f"task_options given for tasks not built by name: {sorted(options)}")
        self.balancer = LossBalancer(list(self.aux_tasks), task_weights)
        self.config = InnerLoopConfig(steps=steps, lr=lr, optimizer=optimizer, grad_clip=grad_clip)
        self.norm = norm
        self.accept = accept
        self.seed = seed
        self.adapt_names = self._resolve(adapt)

    # ------------------------------------------------------------------------------------ parameter groups
    def parameter_groups(self) -> dict[str, list[str]]:
        """Parameter names (as in :meth:`named_parameters`) of the groups ``shared``, ``primary``, ``auxiliary``,
        ``balancer``."""
        model_groups = self.model.parameter_groups()
        return {
            "shared": ["model." + n for n in model_groups["shared"]],
            "primary": ["model." + n for n in model_groups["primary"]],
            "auxiliary": ["aux_tasks." + n for n, _ in self.aux_tasks.named_parameters()],
            "balancer": ["balancer." + n for n, _ in self.balancer.named_parameters()],
        }

    def _resolve(self, adapt: str | Sequence[str] | Callable[[str], bool]) -> list[str]:
        groups = self.parameter_groups()
        groups["all"] = groups["shared"] + groups["primary"] + groups["auxiliary"]
        names = [n for n, p in self.named_parameters() if p.requires_grad and not n.startswith("balancer.")]
        if callable(adapt):
            chosen = {n for n in names if adapt(n)}
        else:
            selectors = [adapt] if isinstance(adapt, str) else list(adapt)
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
        chosen &= set(names)
        if not chosen and self.config.steps > 0:
            raise ValueError("no trainable parameter selected for adaptation")
        return [n for n in names if n in chosen]

    # ------------------------------------------------------------------------------------------ internals
    def aux_objective(self, source: Tensor, target: Tensor, ctx: AuxContext) -> tuple[Tensor, dict[str, Tensor]]:
        """Balanced auxiliary loss on preprocessed clouds: ``(L_aux, {task: ℓ_task})``. Never sees ground truth."""
        per_task = {name: task.loss(self.model, source, target, ctx) for name, task in self.aux_tasks.items()}
        return self.balancer(per_task), per_task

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

    def _inputs(self, source: PointsLike | RegistrationPair, target: PointsLike | None) -> tuple[Tensor, Tensor]:
        if isinstance(source, RegistrationPair):
            if target is not None:
                raise ValueError("pass either a RegistrationPair or (source, target), not both")
            source, target = source.source, source.target  # never reads the ground truth
        if target is None:
            raise ValueError("target cloud is missing: call wrapper(source, target) or wrapper(pair)")
        ref = next(self.model.parameters(), None)
        dtype = ref.dtype if ref is not None and isinstance(source, np.ndarray) else None
        src = as_points_tensor(source, "source", dtype=dtype)
        tgt = as_points_tensor(target, "target", dtype=dtype)
        check_same_device_dtype(src, tgt, "source", "target")
        if ref is not None:
            if src.device != ref.device:
                raise ValueError(f"source/target are on {src.device} but the model is on {ref.device}")
            if src.dtype != ref.dtype:
                raise ValueError(f"source/target are {src.dtype} but the model's parameters are {ref.dtype}")
        return src, tgt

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
        src, tgt = self._inputs(source, target)
        diagnostics = TTADiagnostics(steps=self.config.steps)
        result = self._adapt(src, tgt, generator, evaluate_final=self.accept == "loss_decreased")
        params = {n: t.detach() for n, t in result.params.items()}
        diagnostics.losses, diagnostics.task_losses = result.losses, result.task_losses
        diagnostics.finite, diagnostics.adapt_seconds = result.finite, result.seconds
        return Adaptation(params=params, diagnostics=diagnostics)

    def _adapt(
        self, src: Tensor, tgt: Tensor, generator: torch.Generator | None, *, evaluate_final: bool
    ) -> InnerLoopResult:
        generator = generator if generator is not None else torch.Generator().manual_seed(self.seed)
        live = dict(self.named_parameters())
        start = {n: live[n].detach().clone().requires_grad_(True) for n in self.adapt_names}
        state = self.functional_state()
        ctx = AuxContext(
            generator=generator,
            reference={n: p.detach() for n, p in live.items()},  # the pre-adaptation copy is BYOL's target
            prefixes=self.module_prefixes(),
        )
        with torch.no_grad():
            src_p, tgt_p = self.model.preprocess(src), self.model.preprocess(tgt)

        def loss_fn(params: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
            return call_method(self, {**state, **params}, "aux_objective", src_p, tgt_p, ctx)

        with torch.enable_grad(), self.norm_mode():
            return inner_loop(loss_fn, start, self.config, evaluate_final=evaluate_final)

    def register(
        self,
        source: PointsLike | RegistrationPair,
        target: PointsLike | None = None,
        params: Mapping[str, Tensor] | None = None,
    ) -> RegistrationResult:
        """Register without adapting, using the model's own parameters or the given (adapted) ones.

        Returns ``T_target_source`` (4x4, ``y = R x + t``, source → target) in a
        :class:`~pcr_tta.RegistrationResult`. Runs under the wrapper's norm policy and without gradients.
        """
        src, tgt = self._inputs(source, target)
        return self._register(src, tgt, params)

    def _register(self, src: Tensor, tgt: Tensor, params: Mapping[str, Tensor] | None) -> RegistrationResult:
        with torch.no_grad(), self.norm_mode():
            return call_method(self, self.functional_state(params), "_run_model", src, tgt)

    def forward(
        self,
        source: PointsLike | RegistrationPair,
        target: PointsLike | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> RegistrationResult:
        """Adapt to the pair, then register it with the adapted parameters.

        Returns a :class:`~pcr_tta.RegistrationResult` whose ``transform`` is ``T_target_source`` and whose
        ``extras["tta"]`` holds the :class:`TTADiagnostics`. If the loss became non-finite, or the acceptance rule
        rejects the adapted prediction, the unadapted prediction is returned and the diagnostics say why.
        """
        t0 = time.perf_counter()
        src, tgt = self._inputs(source, target)
        adaptation = self.adapt(src, tgt, generator=generator)
        diag = adaptation.diagnostics
        base: RegistrationResult | None = None
        if not diag.finite:
            diag.accepted, diag.fallback_reason = False, "non-finite auxiliary loss or gradient"
            out = self._register(src, tgt, None)
        else:
            try:
                out = self._register(src, tgt, adaptation.params)
            except InsufficientPointsError as exc:
                diag.accepted, diag.fallback_reason = False, f"adapted model could not register the pair: {exc}"
                out = self._register(src, tgt, None)
            if diag.accepted and self.accept is not None:
                base = self._register(src, tgt, None)
                ok, reason = self._accepts(base, out, diag)
                if not ok:
                    diag.accepted, diag.fallback_reason = False, reason
                    out = base
        diag.total_seconds = time.perf_counter() - t0
        out.extras["tta"] = diag
        return out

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
