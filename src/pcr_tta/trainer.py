"""MetaAuxTrainer: primary training (L_pri), joint training (L_pri + L_aux), then meta-auxiliary training (MAML).

Primary training (the paper's first stage) descends the batch mean of the model's own supervised loss only (for
the voxel backbones: the head's loss plus ``descriptor_weight`` x FCGF's hardest-contrastive loss); the task heads
and the balancer receive no gradient. It uses ``joint_lr``.

Meta-auxiliary training (Point-TTA, Algorithm 1), per batch ``B`` of pairs:

1. inner step(s) on the auxiliary loss, exactly as at test time (same :func:`~pcr_tta.functional.inner_loop`, same
   parameter selection, same norm policy): ``φ_b = θ − α ∇_θ L_aux(θ; b)``;
2. outer step on the primary loss of the adapted parameters, averaged over the pairs ``B'`` of the batch that
   contributed (pairs skipped for too few correspondences do not count):
   ``θ ← θ − β · (1/|B'|) Σ_{b ∈ B'} ∇_θ L_pri(φ_b; b)`` (second order by default; ``first_order=True`` drops the
   Hessian terms). The paper writes the sum; the mean keeps ``outer_lr`` independent of the batch size (a sum
   with step ``β`` equals this mean with ``β · |B'|`` under SGD; Adam is invariant to the scale anyway);
3. auxiliary-branch update: the task heads and the balancer also receive
   ``aux_weight · (1/|B'|) Σ_{b ∈ B'} ∇ L_aux(θ; b)`` in the same outer step, so the heads keep solving their
   tasks while the shared encoder is meta-learned.

Joint training averages ``∇ (L_pri + aux_weight · L_aux)`` over ``B'`` the same way. Gradient clipping
(``grad_clip``) applies to the averaged gradient. A batch in which every pair was skipped takes no optimizer
step (no momentum update either).

A step is all-or-nothing: the batch is validated before any computation, and a step that raises (bad pair,
non-finite loss or gradient) leaves no gradients behind, does not touch the parameters, the optimizer, the EMA
target or the step counter, and restores BatchNorm running statistics.

Distributed: under ``torchrun`` (any backend, e.g. gloo on CPU) every rank iterates the *same* global batches and
processes the items ``rank, rank + world, …``; gradients and the count of contributing pairs are summed across
ranks with ``all_reduce`` and the gradients divided by that global count — the same averaging
DistributedDataParallel performs — so N processes give the result of one process on the same total batch.
BatchNorm running statistics updated in train mode (joint phase) are not averaged: rank 0's are broadcast after
each step, as DDP does. (DDP's module wrapper is not used because its reducer hooks assume one ``.backward()``
per forward, which functional inner loops with ``autograd.grad`` do not follow.)
"""

from __future__ import annotations

import math
import numbers
import os
import time
from dataclasses import asdict, dataclass, fields, is_dataclass
from typing import Any, Iterable, Literal, Sequence

import torch
import torch.distributed as dist
from torch import Tensor
from tqdm.auto import tqdm

from ._atomic import atomic_write
from ._checks import check_points, check_preprocessed_points, check_rigid_transform
from .auxiliary import AuxContext
from .functional import InnerLoopConfig, NonFiniteLossError, call_method, inner_loop
from .geometry import InsufficientPointsError
from .types import RegistrationPair
from .wrapper import TTAWrapper

__all__ = ["MetaAuxTrainer", "TrainerConfig", "CheckpointConfigMismatch"]

Batch = Sequence[RegistrationPair]


def _as_int(value: Any, name: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {value!r} ({type(value).__name__})")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def _as_float(value: Any, name: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise ValueError(f"{name} must be a finite {'positive' if positive else 'non-negative'} number, got {value}")
    return value


@dataclass(frozen=True)
class TrainerConfig:
    """Hyper-parameters of :class:`MetaAuxTrainer` (paper defaults for the meta phase).

    Attributes:
        inner_steps: inner-loop steps on the auxiliary loss (paper: 5), an int ``>= 0``.
        inner_lr: inner step size α (paper: 2.5e-5), finite, ``>= 0``.
        outer_lr: outer step size β for meta-training (paper: 2.5e-5), finite, ``>= 0``. It scales the *mean*
            gradient over the batch (see the module docstring), so it does not depend on the batch size.
        joint_lr: learning rate of joint and primary training (finite, ``>= 0``; also applied to the batch mean).
        first_order: drop second-order terms of the meta-gradient.
        outer_optimizer: ``"adam"`` or ``"sgd"`` (SGD with momentum 0.9; for both phases).
        aux_weight: weight (finite, ``>= 0``) of the auxiliary loss in joint training and of the
            auxiliary-branch update. At 0 ``L_aux`` is not computed (its logged mean is ``nan``): joint steps are
            ``L_pri`` steps and meta steps have no auxiliary-branch update, a control without auxiliary training.
        grad_clip: max global norm (finite, ``> 0``) of the averaged gradient of outer/joint steps (``None``: off).
        seed: base seed (an int ``>= 0``); item ``i`` of step ``s`` uses a generator seeded from ``(seed, s, i)``.

    Raises:
        TypeError / ValueError: at construction, for a setting of the wrong type or out of range (the message
            names the setting).
    """

    inner_steps: int = 5
    inner_lr: float = 2.5e-5
    outer_lr: float = 2.5e-5
    joint_lr: float = 1e-3
    first_order: bool = False
    outer_optimizer: Literal["adam", "sgd"] = "adam"
    aux_weight: float = 1.0
    grad_clip: float | None = 10.0
    seed: int = 0

    def __post_init__(self) -> None:
        # Values are normalised to plain Python types: numpy scalars would make the checkpoint unreadable with
        # torch.load(weights_only=True).
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 - frozen dataclass
        put("inner_steps", _as_int(self.inner_steps, "inner_steps", 0))
        for name in ("inner_lr", "outer_lr", "joint_lr", "aux_weight"):
            put(name, _as_float(getattr(self, name), name))
        if not isinstance(self.first_order, bool):
            raise TypeError(f"first_order must be True or False, got {self.first_order!r}")
        if self.outer_optimizer not in ("adam", "sgd"):
            raise ValueError(f"outer_optimizer must be 'adam' or 'sgd', got {self.outer_optimizer!r}")
        if self.grad_clip is not None:
            put("grad_clip", _as_float(self.grad_clip, "grad_clip", positive=True))
        put("seed", _as_int(self.seed, "seed", 0))


class CheckpointConfigMismatch(ValueError):
    """A trainer checkpoint was saved with settings that differ from the trainer loading it.

    Attributes:
        differences: ``{setting: (saved, current)}``.
    """

    def __init__(self, message: str, differences: dict[str, tuple[Any, Any]]) -> None:
        super().__init__(message)
        self.differences = differences


_CHECKPOINT_FORMAT = "pcr_tta.MetaAuxTrainer/1"
ConfigMismatch = Literal["raise", "use_checkpoint", "keep_current"]


class MetaAuxTrainer:
    """Trains a :class:`~pcr_tta.TTAWrapper`'s model, task heads and loss balancer.

    Args:
        wrapper: the wrapper whose model/heads are trained (its ``adapt`` selection and norm policy define the inner
            loop, so training and test-time adaptation match).
        inner_steps, inner_lr, outer_lr, first_order, …: see :class:`TrainerConfig` (keyword overrides).
        config: a full :class:`TrainerConfig` instead of keywords.

    Attributes:
        history: one dict per optimisation step (phase, step, losses, number of contributing pairs, seconds).
        skipped: pairs skipped so far (fewer than 3 points left after preprocessing, or too few correspondences).

    Raises:
        TypeError / ValueError: a bad wrapper, an unknown keyword or a setting out of range (named in the message).
    """

    def __init__(self, wrapper: TTAWrapper, *, config: TrainerConfig | None = None, **overrides: Any) -> None:
        if not isinstance(wrapper, TTAWrapper):
            raise TypeError(f"wrapper must be a TTAWrapper, got {type(wrapper).__name__}")
        if config is not None and not isinstance(config, TrainerConfig):
            raise TypeError(f"config must be a TrainerConfig or None, got {type(config).__name__}")
        known = {f.name for f in fields(TrainerConfig)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise TypeError(f"unknown trainer setting(s) {unknown}; valid settings are {sorted(known)}")
        if not any(p.requires_grad for p in wrapper.parameters()):
            raise ValueError("wrapper has no trainable parameter (all have requires_grad=False): nothing to train")
        base = config or TrainerConfig()
        self.wrapper = wrapper
        self.history: list[dict[str, Any]] = []
        self.step = 0
        self.skipped = 0
        self.phase: str | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.ema: dict[str, Tensor] = {n: p.detach().clone() for n, p in wrapper.named_parameters()}
        self._set_config(TrainerConfig(**{**asdict(base), **overrides}))

    def _set_config(self, config: TrainerConfig) -> None:
        self.config = config
        self.inner_config = InnerLoopConfig(
            steps=config.inner_steps,
            lr=config.inner_lr,
            optimizer=self.wrapper.config.optimizer,
            create_graph=not config.first_order,
            grad_clip=self.wrapper.config.grad_clip,
        )

    # ------------------------------------------------------------------------------------------ helpers
    @property
    def rank(self) -> int:
        return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0

    @property
    def world_size(self) -> int:
        return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1

    def _generator(self, item: int) -> torch.Generator:
        # A per-item seed independent of the rank that processes the item keeps distributed runs identical to
        # single-process ones. Reduced mod 2**63: manual_seed refuses larger seeds.
        return torch.Generator().manual_seed((self.config.seed * 1_000_003 + self.step * 10_007 + item) % 2**63)

    def _trainable(self) -> list[Tensor]:
        return [p for p in self.wrapper.parameters() if p.requires_grad]

    def _make_optimizer(self, phase: str, config: TrainerConfig | None = None) -> torch.optim.Optimizer:
        config = config or self.config
        lr = config.outer_lr if phase == "meta" else config.joint_lr
        if config.outer_optimizer == "adam":
            return torch.optim.Adam(self._trainable(), lr=lr)
        return torch.optim.SGD(self._trainable(), lr=lr, momentum=0.9)

    def _ensure_phase(self, phase: str) -> torch.optim.Optimizer:
        if self.phase != phase or self.optimizer is None:
            self.phase = phase
            self.optimizer = self._make_optimizer(phase)
        return self.optimizer

    def _clear_grads(self) -> None:
        for p in self.wrapper.parameters():
            p.grad = None

    def _reduce_and_step(self, optimizer: torch.optim.Optimizer, contributed: int) -> float:
        """Average the accumulated gradients over the pairs that contributed (all ranks) and step.

        Returns the gradient norm before clipping (``nan`` when no pair contributed and no step was taken).

        Raises:
            NonFiniteLossError: the averaged gradient is NaN/inf (parameters and optimizer are left untouched).
        """
        params = self._trainable()
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        count = torch.tensor([float(contributed)], dtype=params[0].grad.dtype if params else torch.float64)
        if self.world_size > 1:
            flat = torch.cat([p.grad.reshape(-1) for p in params] + [count.to(params[0].grad.device)])
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            offset = 0
            for p in params:
                n = p.numel()
                p.grad.copy_(flat[offset : offset + n].view_as(p))
                offset += n
            count = flat[offset:].cpu()
        total = int(round(float(count)))
        if total == 0:
            # Every pair was skipped: a zero-gradient step would still move Adam/momentum parameters.
            self._clear_grads()
            return math.nan
        for p in params:
            p.grad.div_(total)
        norm = float(torch.nn.utils.clip_grad_norm_(params, self.config.grad_clip or math.inf))
        if not math.isfinite(norm):
            raise NonFiniteLossError(
                f"non-finite gradient (norm {norm}) at step {self.step + 1}; no update was made"
            )
        optimizer.step()
        self._clear_grads()
        self._sync_buffers()
        return norm

    def _sync_buffers(self) -> None:
        # As DDP does: rank 0's running statistics win, so every rank holds the same model.
        if self.world_size > 1:
            for b in self.wrapper.buffers():
                if b.is_floating_point():
                    dist.broadcast(b, src=0)

    def _update_ema(self) -> None:
        byol = self.wrapper.aux_tasks["byol"] if "byol" in self.wrapper.aux_tasks else None
        tau = getattr(byol, "ema_decay", 0.99)
        with torch.no_grad():
            for n, p in self.wrapper.named_parameters():
                self.ema[n].mul_(tau).add_(p.detach(), alpha=1.0 - tau)

    @staticmethod
    def _check_batch(batch: Batch) -> None:
        """Validate a whole batch before any computation, so a bad pair cannot leave a step half done."""
        if isinstance(batch, RegistrationPair) or not isinstance(batch, Sequence) or isinstance(batch, (str, bytes)):
            raise TypeError(
                f"a batch must be a list of RegistrationPair, got {type(batch).__name__} "
                "(a loader yields batches: e.g. [[pair0, pair1], [pair2, pair3]])"
            )
        if len(batch) == 0:
            raise ValueError("empty batch")
        for i, pair in enumerate(batch):
            if not isinstance(pair, RegistrationPair):
                raise TypeError(f"batch[{i}] must be a RegistrationPair, got {type(pair).__name__}")
            where = f"batch[{i}] ({pair.name!r})"
            T = pair.T_target_source
            if T is None:
                raise ValueError(f"{where} has no ground truth; training needs T_target_source")
            check_points(pair.source, f"{where}.source")
            check_points(pair.target, f"{where}.target")
            check_rigid_transform(T, f"{where}.T_target_source")

    def _local_items(self, batch: Batch) -> list[tuple[int, RegistrationPair]]:
        self._check_batch(batch)
        ref = next(self.wrapper.model.parameters(), None)
        if ref is not None:
            for i, pair in enumerate(batch):
                for name in ("source", "target"):
                    cloud = getattr(pair, name)
                    if cloud.dtype != ref.dtype or cloud.device != ref.device:
                        raise TypeError(
                            f"batch[{i}] ({pair.name!r}).{name} is {cloud.dtype} on {cloud.device} but the model's "
                            f"parameters are {ref.dtype} on {ref.device}; convert the pair (or the model)"
                        )
        return [(i, pair) for i, pair in enumerate(batch) if i % self.world_size == self.rank]

    def _preprocess(self, pair: RegistrationPair) -> tuple[Tensor, Tensor]:
        """The model's preprocessing of both clouds, refusing clouds left with fewer than 3 points."""
        with torch.no_grad():
            src_p, tgt_p = self.wrapper.model.preprocess(pair.source), self.wrapper.model.preprocess(pair.target)
        check_preprocessed_points(src_p, f"source of pair {pair.name!r}")
        check_preprocessed_points(tgt_p, f"target of pair {pair.name!r}")
        return src_p, tgt_p

    def _transactional(self, step_fn, batch: Batch) -> dict[str, Any]:
        """Run one step; on failure leave no gradients and restore the buffers (BatchNorm running statistics)."""
        self._clear_grads()  # a step computes its gradient from scratch, whatever was left on the parameters
        buffers = {n: b.detach().clone() for n, b in self.wrapper.named_buffers()}
        try:
            return step_fn(batch)
        except BaseException:
            self._clear_grads()
            with torch.no_grad():
                for n, b in self.wrapper.named_buffers():
                    if n in buffers:
                        b.copy_(buffers[n])
            raise

    # --------------------------------------------------------------------------------------------- steps
    def primary_step(self, batch: Batch) -> dict[str, Any]:
        """One primary step on the batch mean of ``L_pri`` alone (training mode, learning rate ``joint_lr``).

        All-or-nothing like :meth:`joint_step`. The record's ``aux_loss`` is ``nan`` (not computed).

        Raises:
            TypeError / ValueError: a malformed batch, before any computation.
            NonFiniteLossError: the averaged gradient is NaN/inf.
        """
        return self._transactional(self._primary_step, batch)

    def _primary_step(self, batch: Batch) -> dict[str, Any]:
        w = self.wrapper
        items = self._local_items(batch)
        optimizer = self._ensure_phase("primary")
        t0 = time.perf_counter()
        w.train()
        pri_sum = 0.0
        contributed = 0
        for _, pair in items:
            try:
                self._preprocess(pair)
                pri, _ = w.primary_objective(pair.source, pair.target, pair.T_target_source)
            except InsufficientPointsError:
                self.skipped += 1
                continue
            pri.backward()
            pri_sum += float(pri.detach())
            contributed += 1
        norm = self._reduce_and_step(optimizer, contributed)
        record = self._log("primary", contributed, pri_sum, 0.0, norm, t0)
        record["aux_loss"] = math.nan
        return record

    def joint_step(self, batch: Batch) -> dict[str, Any]:
        """One joint step on the batch mean of ``L_pri + aux_weight · L_aux`` (training mode; BYOL's target is the
        EMA copy). All-or-nothing: if it raises, parameters, optimizer, EMA, buffers and step are unchanged.

        Raises:
            TypeError / ValueError: a malformed batch (not a list of pairs, missing or non-rigid ground truth, bad
                clouds), before any computation.
            NonFiniteLossError: the averaged gradient is NaN/inf.
        """
        return self._transactional(self._joint_step, batch)

    def _joint_step(self, batch: Batch) -> dict[str, Any]:
        w = self.wrapper
        items = self._local_items(batch)
        optimizer = self._ensure_phase("joint")
        t0 = time.perf_counter()
        w.train()
        prefixes = w.module_prefixes()
        pri_sum = aux_sum = 0.0
        contributed = 0
        for i, pair in items:
            ctx = AuxContext(generator=self._generator(i), reference=self.ema, prefixes=prefixes)
            try:
                src_p, tgt_p = self._preprocess(pair)
                pri, _ = w.primary_objective(pair.source, pair.target, pair.T_target_source)
            except InsufficientPointsError:
                self.skipped += 1  # too few points or matches to fit a transform: no primary signal from this pair
                continue
            if self.config.aux_weight:
                aux, _ = w.aux_objective(*w.aux_inputs(src_p, tgt_p, ctx.generator), ctx)
                (pri + self.config.aux_weight * aux).backward()
                aux_sum += float(aux.detach())
            else:  # L_pri alone (a control without auxiliary tasks): L_aux at weight 0 is not computed
                pri.backward()
                aux_sum = math.nan
            pri_sum += float(pri.detach())
            contributed += 1
        norm = self._reduce_and_step(optimizer, contributed)
        stepped = not math.isnan(norm)
        if stepped:
            self._update_ema()
        return self._log("joint", contributed, pri_sum, aux_sum, norm, t0)

    def meta_step(self, batch: Batch) -> dict[str, Any]:
        """One meta-auxiliary step (Algorithm 1): inner adaptation on ``L_aux``, outer update on the batch mean of
        ``L_pri(φ)``, plus the auxiliary-branch update of the task heads and balancer. All-or-nothing like
        :meth:`joint_step`.

        Raises:
            TypeError / ValueError: a malformed batch, before any computation.
            NonFiniteLossError: a non-finite auxiliary loss in the inner loop, or a non-finite averaged gradient.
        """
        return self._transactional(self._meta_step, batch)

    def _meta_step(self, batch: Batch) -> dict[str, Any]:
        w = self.wrapper
        items = self._local_items(batch)
        optimizer = self._ensure_phase("meta")
        t0 = time.perf_counter()
        prefixes = w.module_prefixes()
        groups = w.parameter_groups()
        branch = [n for n in groups["auxiliary"] + groups["balancer"]]
        live = dict(w.named_parameters())
        buffers = dict(w.named_buffers())  # real buffers: the norm policy decides whether they are written
        pri_sum = aux_sum = 0.0
        contributed = 0
        with w.norm_mode():
            for i, pair in items:
                src, tgt, T = pair.source, pair.target, pair.T_target_source
                try:
                    src_p, tgt_p = self._preprocess(pair)
                except InsufficientPointsError:
                    self.skipped += 1
                    continue
                # The test-time machinery: draws made per the wrapper's resample policy, encoder work that the
                # inner steps cannot change computed once (with its graph for second order, whose inner gradient
                # depends on the frozen part's parameters too).
                ctx = AuxContext(
                    generator=self._generator(i),
                    reference={n: p.detach() for n, p in live.items()},
                    prefixes=prefixes,
                    encodings=w.encoding_cache(keep_graph=self.inner_config.create_graph),
                )
                src_p, tgt_p = w.aux_inputs(src_p, tgt_p, ctx.generator)  # what test-time adaptation sees
                loss_fn = w.aux_loss_fn(src_p, tgt_p, ctx, {**live, **buffers})
                start = {n: live[n] for n in w.adapt_names}
                inner = inner_loop(loss_fn, start, self.inner_config)
                if not inner.finite:
                    raise NonFiniteLossError(f"non-finite auxiliary loss in the inner loop on pair {pair.name!r}")
                try:
                    pri, _ = call_method(w, {**live, **buffers, **inner.params}, "primary_objective", src, tgt, T)
                except InsufficientPointsError:
                    self.skipped += 1
                    continue
                pri_sum += float(pri.detach())
                contributed += 1
                if not self.config.aux_weight:  # no auxiliary-branch update: L_aux at weight 0 is not computed
                    pri.backward()
                    aux_sum = math.nan
                    continue
                # Auxiliary-branch update: heads and balancer follow ∇L_aux(θ) (a fresh draw of the same tasks).
                aux, _ = w.aux_objective(src_p, tgt_p, ctx)
                branch_loss = self.config.aux_weight * aux
                pri.backward(retain_graph=False)
                branch_params = [live[n] for n in branch]
                if branch_params:
                    grads = torch.autograd.grad(branch_loss, branch_params, allow_unused=True)
                    for p, g in zip(branch_params, grads):
                        if g is not None:
                            p.grad = g if p.grad is None else p.grad + g
                aux_sum += float(aux.detach())
        norm = self._reduce_and_step(optimizer, contributed)
        return self._log("meta", contributed, pri_sum, aux_sum, norm, t0)

    def _log(self, phase: str, n: int, pri: float, aux: float, norm: float, t0: float) -> dict[str, Any]:
        sums = torch.tensor([pri, aux, float(n)], dtype=torch.float64)
        if self.world_size > 1:
            dist.all_reduce(sums, op=dist.ReduceOp.SUM)
        total = int(round(float(sums[2])))
        self.step += 1
        record = {
            "phase": phase,
            "step": self.step,
            # Means over the pairs that contributed (nan when every pair of the batch was skipped).
            "primary_loss": float(sums[0]) / total if total else math.nan,
            "aux_loss": float(sums[1]) / total if total else math.nan,
            "pairs": total,
            "grad_norm": norm,
            "seconds": time.perf_counter() - t0,
        }
        if self.wrapper.balancer.learnable:
            for name, lam in zip(self.wrapper.balancer.names, self.wrapper.balancer.weights().tolist()):
                record[f"lambda_{name}"] = lam
        self.history.append(record)
        return record

    # ----------------------------------------------------------------------------------------------- fit
    def fit_primary(self, loader: Iterable[Batch], epochs: int = 1, *, progress: bool = True) -> list[dict[str, Any]]:
        """Primary training (L_pri only) over ``epochs`` passes of ``loader`` (same rules as :meth:`fit_joint`)."""
        return self._fit(self.primary_step, loader, epochs, progress, "primary")

    def fit_joint(self, loader: Iterable[Batch], epochs: int = 1, *, progress: bool = True) -> list[dict[str, Any]]:
        """Joint training over ``epochs`` passes of ``loader`` (a re-iterable of lists of pairs).

        Raises:
            TypeError / ValueError: ``epochs`` not an int ``>= 0``, a loader that is not iterable, a one-shot
                iterator with ``epochs > 1``, or an epoch that yields no batch.
        """
        return self._fit(self.joint_step, loader, epochs, progress, "joint")

    def fit_meta(self, loader: Iterable[Batch], epochs: int = 1, *, progress: bool = True) -> list[dict[str, Any]]:
        """Meta-auxiliary training over ``epochs`` passes of ``loader`` (same rules as :meth:`fit_joint`)."""
        return self._fit(self.meta_step, loader, epochs, progress, "meta")

    def _fit(self, step_fn, loader, epochs: int, progress: bool, phase: str) -> list[dict[str, Any]]:
        epochs = _as_int(epochs, "epochs", 0)
        if not isinstance(progress, bool):
            raise TypeError(f"progress must be True or False, got {progress!r}")
        if isinstance(loader, RegistrationPair) or not isinstance(loader, Iterable):
            raise TypeError(f"loader must be an iterable of batches (lists of RegistrationPair), got {type(loader).__name__}")
        if epochs > 1 and iter(loader) is loader:
            raise ValueError(
                f"loader is a one-shot iterator ({type(loader).__name__}): epochs={epochs} would train on it once; "
                "pass a list or a DataLoader"
            )
        start = len(self.history)
        total = None
        try:
            total = epochs * len(loader)  # type: ignore[arg-type]
        except TypeError:
            pass
        bar = tqdm(total=total, desc=phase, disable=not progress or self.rank != 0, dynamic_ncols=True)
        try:
            for epoch in range(epochs):
                batches = 0
                for batch in loader:
                    rec = step_fn(batch)
                    batches += 1
                    bar.update(1)
                    bar.set_postfix(pri=f"{rec['primary_loss']:.3f}", aux=f"{rec['aux_loss']:.3f}")
                if batches == 0:
                    raise ValueError(f"loader yielded no batch in epoch {epoch + 1} of {epochs}")
        finally:
            bar.close()
        return self.history[start:]

    # ------------------------------------------------------------------------------------------ checkpoints
    def _settings(self) -> dict[str, Any]:
        """Everything that shapes training besides the tensors, flattened as ``{"section.field": value}``."""
        model_config = getattr(self.wrapper.model, "config", None)
        out = {f"config.{k}": v for k, v in asdict(self.config).items()}
        out.update({f"tta.{k}": v for k, v in self._tta().items()})
        if is_dataclass(model_config):
            out.update({f"model_config.{k}": v for k, v in asdict(model_config).items()})
        out["aux_tasks"] = list(self.wrapper.aux_tasks)
        return out

    def _tta(self) -> dict[str, Any]:
        w = self.wrapper
        return {
            "steps": w.config.steps, "lr": w.config.lr, "optimizer": w.config.optimizer, "norm": w.norm,
            "grad_clip": w.config.grad_clip, "adapt": list(w.adapt_names), "resample": w.resample,
            "aux_points": w.aux_points, "divergence_ratio": w.divergence_ratio,
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: model + aux heads + balancer, optimizer, EMA target, step, history.

        Also records how to rebuild the wrapper for inference: ``model_config`` (the model's ``config`` dataclass,
        when it has one), ``aux_tasks`` and the ``tta`` settings (steps, lr, optimizer, norm policy, inner-loop
        gradient clip, adapted parameter names, resampling policy, ``aux_points``, divergence guard).
        """
        model_config = getattr(self.wrapper.model, "config", None)
        return {
            "model_config": asdict(model_config) if is_dataclass(model_config) else None,
            "aux_tasks": list(self.wrapper.aux_tasks),
            "tta": self._tta(),
            "format": _CHECKPOINT_FORMAT,
            "wrapper": self.wrapper.state_dict(),
            "optimizer": None if self.optimizer is None else self.optimizer.state_dict(),
            "phase": self.phase,
            "ema": self.ema,
            "step": self.step,
            "skipped": self.skipped,
            "history": self.history,
            "config": asdict(self.config),
        }

    def save_checkpoint(self, path: str | os.PathLike) -> None:
        """Write :meth:`state_dict` with ``torch.save`` (only on rank 0 when distributed).

        The file is written crash-safely (:func:`pcr_tta._atomic.atomic_write`): a kill or an error during the
        save leaves the previous checkpoint at ``path`` intact.
        """
        if self.rank == 0:
            state = self.state_dict()
            with atomic_write(path, "wb") as fh:
                torch.save(state, fh)

    def load_checkpoint(self, path: str | os.PathLike, *, on_config_mismatch: ConfigMismatch = "raise") -> None:
        """Resume from :meth:`save_checkpoint` (tensors and plain containers only: ``weights_only=True``).

        The saved settings (the :class:`TrainerConfig`, the wrapper's inner-loop settings and adapted parameters,
        the model's config, the task names) are compared with this trainer's first: a resume with other settings
        would silently train a different run.

        Loading is all-or-nothing: everything is read and validated (keys, shapes, finiteness, optimizer state)
        before anything is written, so a failed load leaves the trainer and the wrapper exactly as they were.

        Args:
            path: a file written by :meth:`save_checkpoint`.
            on_config_mismatch: what to do when the saved settings differ from the current ones:
                ``"raise"`` (default) raises :class:`CheckpointConfigMismatch` listing every differing setting;
                ``"use_checkpoint"`` adopts the saved :class:`TrainerConfig` (wrapper/model settings cannot be
                adopted by a live wrapper and still raise: rebuild the wrapper); ``"keep_current"`` keeps the
                current settings (e.g. a new learning rate for fine-tuning; the optimizer state is kept when the
                optimizer kind matches, its learning rate set to the current one, and dropped otherwise).

        Raises:
            ValueError: unreadable file, not a trainer checkpoint, or inconsistent/corrupt contents (the message
                names the file and the entry).
            CheckpointConfigMismatch: settings differ and ``on_config_mismatch="raise"``.
        """
        if on_config_mismatch not in ("raise", "use_checkpoint", "keep_current"):
            raise ValueError(
                f"on_config_mismatch must be 'raise', 'use_checkpoint' or 'keep_current', got {on_config_mismatch!r}"
            )
        where = repr(os.fspath(path))
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - re-raised with the file name
            raise ValueError(f"cannot read trainer checkpoint {where}: {exc}") from exc
        if not isinstance(state, dict) or state.get("format") != _CHECKPOINT_FORMAT:
            raise ValueError(f"{where} is not a pcr_tta MetaAuxTrainer checkpoint")
        missing = [k for k in ("wrapper", "ema", "step", "history", "phase", "optimizer", "config") if k not in state]
        if missing:
            raise ValueError(f"trainer checkpoint {where} is incomplete: missing {missing}")

        config = self._checked_config(state, where, on_config_mismatch)
        wrapper_state = self._checked_wrapper_state(state["wrapper"], where)
        ema = self._checked_ema(state["ema"], where)
        step = state["step"]
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise ValueError(f"trainer checkpoint {where}: 'step' must be an int >= 0, got {step!r}")
        skipped = state.get("skipped", 0)
        if isinstance(skipped, bool) or not isinstance(skipped, int) or skipped < 0:
            raise ValueError(f"trainer checkpoint {where}: 'skipped' must be an int >= 0, got {skipped!r}")
        history = state["history"]
        if not isinstance(history, list) or not all(isinstance(r, dict) for r in history):
            raise ValueError(f"trainer checkpoint {where}: 'history' must be a list of dicts")
        phase = state["phase"]
        if phase not in (None, "primary", "joint", "meta"):
            raise ValueError(
                f"trainer checkpoint {where}: 'phase' must be None, 'primary', 'joint' or 'meta', got {phase!r}"
            )
        optimizer = self._checked_optimizer(state, phase, config, where, on_config_mismatch)

        # Commit: nothing above wrote to the trainer or the wrapper.
        self.wrapper.load_state_dict(wrapper_state)
        self._set_config(config)
        self.ema = ema
        self.step = step
        self.skipped = skipped
        self.history = list(history)
        self.phase = phase if optimizer is not None else None
        self.optimizer = optimizer
        self._clear_grads()

    def _checked_config(self, state: dict, where: str, policy: ConfigMismatch) -> TrainerConfig:
        saved_cfg = state["config"]
        if not isinstance(saved_cfg, dict):
            raise ValueError(f"trainer checkpoint {where}: 'config' must be a dict, got {type(saved_cfg).__name__}")
        known = {f.name for f in fields(TrainerConfig)}
        foreign = sorted(set(saved_cfg) - known)
        if foreign and policy != "keep_current":
            # Settings this version does not know (a newer release, or a foreign file) cannot be resumed as saved.
            raise ValueError(
                f"trainer checkpoint {where}: unknown trainer setting(s) {foreign}; it was written by another version "
                f"(load with on_config_mismatch='keep_current' to ignore them)"
            )
        try:
            saved_config = TrainerConfig(**{k: v for k, v in saved_cfg.items() if k in known})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"trainer checkpoint {where}: invalid saved config ({exc})") from exc
        saved = {f"config.{k}": v for k, v in asdict(saved_config).items()}
        tta = state.get("tta")
        if isinstance(tta, dict):
            saved.update({f"tta.{k}": v for k, v in tta.items()})
        if isinstance(state.get("model_config"), dict):
            saved.update({f"model_config.{k}": v for k, v in state["model_config"].items()})
        if isinstance(state.get("aux_tasks"), list):
            saved["aux_tasks"] = state["aux_tasks"]
        current = self._settings()
        # Settings absent from one side (older checkpoints, models without a config) cannot be compared.
        diff = {k: (saved[k], current[k]) for k in saved.keys() & current.keys() if not _same(saved[k], current[k])}
        if not diff or policy == "keep_current":
            return self.config
        wrapper_side = sorted(k for k in diff if not k.startswith("config."))
        if policy == "use_checkpoint" and not wrapper_side:
            return saved_config
        lines = "; ".join(f"{k}: saved {a!r}, current {b!r}" for k, (a, b) in sorted(diff.items()))
        hint = (
            "rebuild the wrapper/model with the saved settings (they cannot be adopted by a live wrapper)"
            if policy == "use_checkpoint"
            else "pass on_config_mismatch='use_checkpoint' to resume with the saved trainer config, or "
            "'keep_current' to continue deliberately with the current settings"
        )
        raise CheckpointConfigMismatch(
            f"trainer checkpoint {where} was saved with other settings ({lines}); {hint}", diff
        )

    def _checked_wrapper_state(self, saved: Any, where: str) -> dict[str, Tensor]:
        if not isinstance(saved, dict):
            raise ValueError(f"trainer checkpoint {where}: 'wrapper' must be a state dict")
        own = self.wrapper.state_dict()
        missing, unexpected = sorted(own.keys() - saved.keys()), sorted(saved.keys() - own.keys())
        if missing or unexpected:
            raise ValueError(
                f"trainer checkpoint {where} does not fit this wrapper: missing {missing[:5]}"
                f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}"
            )
        for k, ref in own.items():
            _check_tensor_entry(saved[k], ref, f"trainer checkpoint {where}: wrapper entry {k!r}")
        return saved

    def _checked_ema(self, saved: Any, where: str) -> dict[str, Tensor]:
        params = dict(self.wrapper.named_parameters())
        if not isinstance(saved, dict) or saved.keys() != params.keys():
            got = sorted(saved)[:5] if isinstance(saved, dict) else type(saved).__name__
            raise ValueError(f"trainer checkpoint {where}: 'ema' must hold one tensor per wrapper parameter, got {got}")
        out = {}
        for n, p in params.items():
            _check_tensor_entry(saved[n], p, f"trainer checkpoint {where}: ema entry {n!r}")
            out[n] = saved[n].detach().to(dtype=p.dtype, device=p.device).clone()
        return out

    def _checked_optimizer(
        self, state: dict, phase: str | None, config: TrainerConfig, where: str, policy: ConfigMismatch
    ) -> torch.optim.Optimizer | None:
        saved = state["optimizer"]
        if phase is None or saved is None:
            return None
        saved_kind = state["config"].get("outer_optimizer") if isinstance(state["config"], dict) else None
        if saved_kind != config.outer_optimizer:
            if policy == "keep_current":
                return None  # another optimizer kind: its state does not apply; a fresh one is made on the next step
            raise ValueError(f"trainer checkpoint {where}: optimizer state of {saved_kind!r} cannot resume {config.outer_optimizer!r}")
        optimizer = self._make_optimizer(phase, config)
        try:
            optimizer.load_state_dict(saved)
        except Exception as exc:  # noqa: BLE001 - torch raises ValueError/KeyError/TypeError for mismatches
            raise ValueError(f"trainer checkpoint {where}: optimizer state does not fit this wrapper ({exc})") from exc
        params = [p for group in optimizer.param_groups for p in group["params"]]
        for p in params:
            for key, value in optimizer.state.get(p, {}).items():
                if isinstance(value, Tensor) and value.dim() > 0 and value.shape != p.shape:
                    raise ValueError(
                        f"trainer checkpoint {where}: optimizer state {key!r} has shape {tuple(value.shape)} for a "
                        f"parameter of shape {tuple(p.shape)}"
                    )
                if isinstance(value, Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
                    raise ValueError(f"trainer checkpoint {where}: optimizer state {key!r} contains NaN or inf")
        lr = config.outer_lr if phase == "meta" else config.joint_lr
        for group in optimizer.param_groups:
            group["lr"] = lr  # load_state_dict restores the saved lr; the (checked) config decides
        return optimizer


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _check_tensor_entry(value: Any, ref: Tensor, what: str) -> None:
    if not isinstance(value, Tensor):
        raise ValueError(f"{what} must be a tensor, got {type(value).__name__}")
    if value.shape != ref.shape:
        raise ValueError(f"{what} has shape {tuple(value.shape)}, expected {tuple(ref.shape)}")
    if value.is_floating_point() != ref.is_floating_point():
        # load_state_dict would cast silently: integer "weights" mean a corrupt or foreign file.
        raise ValueError(f"{what} has dtype {value.dtype}, expected {ref.dtype}")
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        raise ValueError(f"{what} contains NaN or infinite values")
