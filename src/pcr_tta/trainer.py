"""MetaAuxTrainer: joint training (L_pri + L_aux), then meta-auxiliary training (MAML over the auxiliary loss).

Meta-auxiliary training (Point-TTA, Algorithm 1), per batch of pairs ``b``:

1. inner step(s) on the auxiliary loss, exactly as at test time (same :func:`~pcr_tta.functional.inner_loop`, same
   parameter selection, same norm policy): ``φ_b = θ − α ∇_θ L_aux(θ; b)``;
2. outer step on the primary loss of the adapted parameters: ``θ ← θ − β ∇_θ Σ_b L_pri(φ_b; b)`` (second order by
   default; ``first_order=True`` drops the Hessian terms);
3. auxiliary-branch update: the task heads and the balancer also receive ``∇ Σ_b L_aux(θ; b)`` in the same outer
   step, so the heads keep solving their tasks while the shared encoder is meta-learned.

Distributed: under ``torchrun`` (any backend, e.g. gloo on CPU) every rank iterates the *same* global batches and
processes the items ``rank, rank + world, …``; gradients are summed across ranks with ``all_reduce`` and divided by
the global batch size — the same averaging DistributedDataParallel performs — so N processes give the result of
one process on the same total batch. BatchNorm running statistics updated in train mode (joint phase) are not
averaged: rank 0's are broadcast after each step, as DDP does. (DDP's module wrapper is not used because its reducer hooks assume one
``.backward()`` per forward, which functional inner loops with ``autograd.grad`` do not follow.)
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, is_dataclass
from typing import Any, Iterable, Literal, Sequence

import torch
import torch.distributed as dist
from torch import Tensor
from tqdm.auto import tqdm

from .auxiliary import AuxContext
from .functional import InnerLoopConfig, NonFiniteLossError, call_method, inner_loop
from .geometry import InsufficientPointsError
from .types import RegistrationPair
from .wrapper import TTAWrapper

__all__ = ["MetaAuxTrainer", "TrainerConfig"]

Batch = Sequence[RegistrationPair]


@dataclass(frozen=True)
class TrainerConfig:
    """Hyper-parameters of :class:`MetaAuxTrainer` (paper defaults for the meta phase).

    Attributes:
        inner_steps: inner-loop steps on the auxiliary loss (paper: 5).
        inner_lr: inner step size α (paper: 2.5e-5).
        outer_lr: outer step size β for meta-training (paper: 2.5e-5).
        joint_lr: learning rate of joint training.
        first_order: drop second-order terms of the meta-gradient.
        outer_optimizer: ``"adam"`` or ``"sgd"`` (for both phases).
        aux_weight: weight of the auxiliary loss in joint training and of the auxiliary-branch update.
        grad_clip: max global gradient norm of outer/joint steps (``None``: off).
        seed: base seed; item ``i`` of step ``s`` uses a generator seeded from ``(seed, s, i)``.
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


class MetaAuxTrainer:
    """Trains a :class:`~pcr_tta.TTAWrapper`'s model, task heads and loss balancer.

    Args:
        wrapper: the wrapper whose model/heads are trained (its ``adapt`` selection and norm policy define the inner
            loop, so training and test-time adaptation match).
        inner_steps, inner_lr, outer_lr, first_order, …: see :class:`TrainerConfig` (keyword overrides).
        config: a full :class:`TrainerConfig` instead of keywords.

    Attributes:
        history: one dict per optimisation step (phase, step, losses, seconds).
    """

    def __init__(self, wrapper: TTAWrapper, *, config: TrainerConfig | None = None, **overrides: Any) -> None:
        if not isinstance(wrapper, TTAWrapper):
            raise TypeError(f"wrapper must be a TTAWrapper, got {type(wrapper).__name__}")
        base = config or TrainerConfig()
        self.config = TrainerConfig(**{**asdict(base), **overrides})
        self.wrapper = wrapper
        self.history: list[dict[str, Any]] = []
        self.step = 0
        self.skipped = 0  # pairs skipped because matching left fewer than 3 correspondences
        self.phase: str | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.ema: dict[str, Tensor] = {n: p.detach().clone() for n, p in wrapper.named_parameters()}
        self.inner_config = InnerLoopConfig(
            steps=self.config.inner_steps,
            lr=self.config.inner_lr,
            optimizer=wrapper.config.optimizer,
            create_graph=not self.config.first_order,
            grad_clip=wrapper.config.grad_clip,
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
        # single-process ones.
        return torch.Generator().manual_seed(self.config.seed * 1_000_003 + self.step * 10_007 + item)

    def _make_optimizer(self, phase: str) -> torch.optim.Optimizer:
        lr = self.config.joint_lr if phase == "joint" else self.config.outer_lr
        params = [p for p in self.wrapper.parameters() if p.requires_grad]
        if self.config.outer_optimizer == "adam":
            return torch.optim.Adam(params, lr=lr)
        return torch.optim.SGD(params, lr=lr, momentum=0.9)

    def _ensure_phase(self, phase: str) -> torch.optim.Optimizer:
        if self.phase != phase or self.optimizer is None:
            self.phase = phase
            self.optimizer = self._make_optimizer(phase)
        return self.optimizer

    def _reduce_and_step(self, optimizer: torch.optim.Optimizer, global_batch: int) -> float:
        params = [p for p in self.wrapper.parameters() if p.requires_grad]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        if self.world_size > 1:
            flat = torch.cat([p.grad.reshape(-1) for p in params])
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            offset = 0
            for p in params:
                n = p.numel()
                p.grad.copy_(flat[offset : offset + n].view_as(p))
                offset += n
        for p in params:
            p.grad.div_(global_batch)
        norm = float(torch.nn.utils.clip_grad_norm_(params, self.config.grad_clip or math.inf))
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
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

    def _local_items(self, batch: Batch) -> list[tuple[int, RegistrationPair]]:
        if len(batch) == 0:
            raise ValueError("empty batch")
        return [(i, pair) for i, pair in enumerate(batch) if i % self.world_size == self.rank]

    @staticmethod
    def _ground_truth(pair: RegistrationPair) -> Tensor:
        T = pair.T_target_source
        if T is None:
            raise ValueError(f"pair {pair.name!r} has no ground truth; training needs T_target_source")
        return T

    # --------------------------------------------------------------------------------------------- steps
    def joint_step(self, batch: Batch) -> dict[str, float]:
        """One joint step on ``L_pri + aux_weight · L_aux`` (training mode; BYOL's target is the EMA copy)."""
        w = self.wrapper
        optimizer = self._ensure_phase("joint")
        t0 = time.perf_counter()
        w.train()
        prefixes = w.module_prefixes()
        pri_sum = aux_sum = 0.0
        for i, pair in self._local_items(batch):
            src, tgt, T = pair.source, pair.target, self._ground_truth(pair)
            ctx = AuxContext(generator=self._generator(i), reference=self.ema, prefixes=prefixes)
            try:
                pri, _ = w.primary_objective(src, tgt, T)
            except InsufficientPointsError:
                self.skipped += 1  # too few matches to fit a transform: no primary signal from this pair
                continue
            with torch.no_grad():
                src_p, tgt_p = w.model.preprocess(src), w.model.preprocess(tgt)
            aux, _ = w.aux_objective(src_p, tgt_p, ctx)
            (pri + self.config.aux_weight * aux).backward()
            pri_sum += float(pri.detach())
            aux_sum += float(aux.detach())
        norm = self._reduce_and_step(optimizer, len(batch))
        self._update_ema()
        return self._log("joint", len(batch), pri_sum, aux_sum, norm, t0)

    def meta_step(self, batch: Batch) -> dict[str, float]:
        """One meta-auxiliary step (Algorithm 1): inner adaptation on ``L_aux``, outer update on ``L_pri(φ)``,
        plus the auxiliary-branch update of the task heads and balancer."""
        w = self.wrapper
        optimizer = self._ensure_phase("meta")
        t0 = time.perf_counter()
        prefixes = w.module_prefixes()
        groups = w.parameter_groups()
        branch = [n for n in groups["auxiliary"] + groups["balancer"]]
        live = dict(w.named_parameters())
        buffers = dict(w.named_buffers())  # real buffers: the norm policy decides whether they are written
        pri_sum = aux_sum = 0.0
        with w.norm_mode():
            for i, pair in self._local_items(batch):
                src, tgt, T = pair.source, pair.target, self._ground_truth(pair)
                with torch.no_grad():
                    src_p, tgt_p = w.model.preprocess(src), w.model.preprocess(tgt)
                # The test-time machinery: draws made per the wrapper's resample policy, encoder work that the
                # inner steps cannot change computed once (with its graph for second order, whose inner gradient
                # depends on the frozen part's parameters too).
                ctx = AuxContext(
                    generator=self._generator(i),
                    reference={n: p.detach() for n, p in live.items()},
                    prefixes=prefixes,
                    encodings=w.encoding_cache(keep_graph=self.inner_config.create_graph),
                )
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
                pri_sum += float(pri.detach())
                aux_sum += float(aux.detach())
        norm = self._reduce_and_step(optimizer, len(batch))
        return self._log("meta", len(batch), pri_sum, aux_sum, norm, t0)

    def _log(self, phase: str, n: int, pri: float, aux: float, norm: float, t0: float) -> dict[str, float]:
        sums = torch.tensor([pri, aux], dtype=torch.float64)
        if self.world_size > 1:
            dist.all_reduce(sums, op=dist.ReduceOp.SUM)
        self.step += 1
        record = {
            "phase": phase,
            "step": self.step,
            "primary_loss": float(sums[0]) / n,
            "aux_loss": float(sums[1]) / n,
            "grad_norm": norm,
            "seconds": time.perf_counter() - t0,
        }
        if self.wrapper.balancer.learnable:
            for name, lam in zip(self.wrapper.balancer.names, self.wrapper.balancer.weights().tolist()):
                record[f"lambda_{name}"] = lam
        self.history.append(record)
        return record

    # ----------------------------------------------------------------------------------------------- fit
    def fit_joint(self, loader: Iterable[Batch], epochs: int = 1, *, progress: bool = True) -> list[dict[str, Any]]:
        """Joint training over ``epochs`` passes of ``loader`` (an iterable of lists of pairs)."""
        return self._fit(self.joint_step, loader, epochs, progress, "joint")

    def fit_meta(self, loader: Iterable[Batch], epochs: int = 1, *, progress: bool = True) -> list[dict[str, Any]]:
        """Meta-auxiliary training over ``epochs`` passes of ``loader``."""
        return self._fit(self.meta_step, loader, epochs, progress, "meta")

    def _fit(self, step_fn, loader, epochs: int, progress: bool, phase: str) -> list[dict[str, Any]]:
        start = len(self.history)
        total = None
        try:
            total = epochs * len(loader)  # type: ignore[arg-type]
        except TypeError:
            pass
        bar = tqdm(total=total, desc=phase, disable=not progress or self.rank != 0, dynamic_ncols=True)
        try:
            for _ in range(epochs):
                for batch in loader:
                    rec = step_fn(batch)
                    bar.update(1)
                    bar.set_postfix(pri=f"{rec['primary_loss']:.3f}", aux=f"{rec['aux_loss']:.3f}")
        finally:
            bar.close()
        return self.history[start:]

    # ------------------------------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: model + aux heads + balancer, optimizer, EMA target, step, history.

        Also records how to rebuild the wrapper for inference: ``model_config`` (the model's ``config`` dataclass,
        when it has one), ``aux_tasks`` and the ``tta`` settings (steps, lr, optimizer, norm policy).
        """
        model_config = getattr(self.wrapper.model, "config", None)
        w = self.wrapper
        return {
            "model_config": asdict(model_config) if is_dataclass(model_config) else None,
            "aux_tasks": list(w.aux_tasks),
            "tta": {"steps": w.config.steps, "lr": w.config.lr, "optimizer": w.config.optimizer, "norm": w.norm},
            "format": "pcr_tta.MetaAuxTrainer/1",
            "wrapper": self.wrapper.state_dict(),
            "optimizer": None if self.optimizer is None else self.optimizer.state_dict(),
            "phase": self.phase,
            "ema": self.ema,
            "step": self.step,
            "history": self.history,
            "config": asdict(self.config),
        }

    def save_checkpoint(self, path: str | os.PathLike) -> None:
        """Write :meth:`state_dict` with ``torch.save`` (only on rank 0 when distributed)."""
        if self.rank == 0:
            torch.save(self.state_dict(), path)

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        """Resume from :meth:`save_checkpoint` (tensors and plain containers only: ``weights_only=True``)."""
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - re-raised with the file name
            raise ValueError(f"cannot read trainer checkpoint {os.fspath(path)!r}: {exc}") from exc
        if not isinstance(state, dict) or state.get("format") != "pcr_tta.MetaAuxTrainer/1":
            raise ValueError(f"{os.fspath(path)!r} is not a pcr_tta MetaAuxTrainer checkpoint")
        self.wrapper.load_state_dict(state["wrapper"])
        self.ema = {n: t.clone() for n, t in state["ema"].items()}
        self.step = int(state["step"])
        self.history = list(state["history"])
        self.phase = state["phase"]
        self.optimizer = None
        if self.phase is not None and state["optimizer"] is not None:
            self.optimizer = self._make_optimizer(self.phase)
            self.optimizer.load_state_dict(state["optimizer"])
