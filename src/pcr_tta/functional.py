"""Functional parameter handling and the one inner loop shared by test-time adaptation and meta-training.

Parameters are plain ``dict[str, Tensor]`` run through :func:`torch.func.functional_call`; the module itself is never
modified. :func:`inner_loop` is the only place where adaptation steps are taken, so :class:`~pcr_tta.TTAWrapper`
(test time, first order, no graph kept) and :class:`~pcr_tta.MetaAuxTrainer` (meta-training, second order) cannot
drift apart.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Mapping

import torch
from torch import Tensor, nn
from torch.func import functional_call

__all__ = [
    "call_method",
    "InnerLoopConfig",
    "InnerLoopResult",
    "inner_loop",
    "NonFiniteLossError",
]

OptimizerName = Literal["sgd", "adam"]


class NonFiniteLossError(FloatingPointError):
    """The auxiliary loss became NaN or infinite during adaptation."""


class _MethodCall(nn.Module):
    # functional_call only runs forward(); routing through this shim lets it run any method (encode, reject, …)
    # with substituted parameters, without touching torch's private reparametrisation helpers.
    def __init__(self, module: nn.Module, method: str) -> None:
        super().__init__()
        self.module = module
        self.method = method

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        return getattr(self.module, self.method)(*args, **kwargs)


def call_method(
    module: nn.Module,
    params_and_buffers: Mapping[str, Tensor],
    method: str,
    *args: Any,
    **kwargs: Any,
) -> Any:
    """Call ``module.<method>(*args, **kwargs)`` with the given parameters/buffers substituted.

    Names are those of ``module.named_parameters()`` / ``named_buffers()``; missing names fall back to the module's
    own tensors. In-place buffer updates (BatchNorm running stats in train mode) are written into the dict passed,
    never into the module.
    """
    shim = _MethodCall(module, method)
    prefixed = {"module." + k: v for k, v in params_and_buffers.items()}
    return functional_call(shim, prefixed, args, kwargs, strict=False, tie_weights=True)


@dataclass(frozen=True)
class InnerLoopConfig:
    """Settings of the adaptation inner loop.

    Attributes:
        steps: number of gradient steps (paper: 5). ``0`` returns the initial parameters unchanged.
        lr: step size α (paper: 2.5e-5 for SGD).
        optimizer: ``"sgd"`` (plain gradient descent, as in the paper) or ``"adam"`` (functional Adam,
            state reset per call).
        betas: Adam's moment decay rates.
        adam_eps: Adam's denominator epsilon.
        create_graph: keep the graph of the updates (second-order MAML). Test-time adaptation uses ``False``.
        grad_clip: optional max global gradient norm per step (``None``: no clipping).
    """

    steps: int = 5
    lr: float = 2.5e-5
    optimizer: OptimizerName = "sgd"
    betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    create_graph: bool = False
    grad_clip: float | None = None

    def __post_init__(self) -> None:
        # Types first: `steps=2.5` or `steps="5"` would otherwise fail inside range() far from the call site, and
        # `lr=None` inside the update. Numpy scalars are normalised to Python numbers.
        def real(name: str, value: Any) -> float:
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
            return value

        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 - frozen dataclass
        if isinstance(self.steps, bool) or not isinstance(self.steps, numbers.Integral):
            raise TypeError(f"steps must be an int, got {self.steps!r} ({type(self.steps).__name__})")
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        put("steps", int(self.steps))
        put("lr", real("lr", self.lr))
        if self.lr < 0:
            raise ValueError(f"lr must be a finite non-negative number, got {self.lr}")
        if not isinstance(self.optimizer, str) or self.optimizer not in ("sgd", "adam"):
            raise ValueError(f"optimizer must be 'sgd' or 'adam', got {self.optimizer!r}")
        if not isinstance(self.betas, (tuple, list)) or len(self.betas) != 2:
            raise TypeError(f"betas must be a pair of numbers in [0, 1), got {self.betas!r}")
        betas = tuple(real(f"betas[{i}]", b) for i, b in enumerate(self.betas))
        if not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"betas must lie in [0, 1), got {betas}")
        put("betas", betas)
        put("adam_eps", real("adam_eps", self.adam_eps))
        if not self.adam_eps > 0:
            raise ValueError(f"adam_eps must be positive, got {self.adam_eps}")
        if not isinstance(self.create_graph, bool):
            raise TypeError(f"create_graph must be True or False, got {self.create_graph!r}")
        if self.grad_clip is not None:
            put("grad_clip", real("grad_clip", self.grad_clip))
            if not self.grad_clip > 0:
                raise ValueError(f"grad_clip must be positive or None, got {self.grad_clip}")


@dataclass
class InnerLoopResult:
    """Outcome of :func:`inner_loop`.

    Attributes:
        params: adapted parameters (only the adapted names; graph-connected to the inputs when
            ``create_graph=True``).
        losses: total auxiliary loss before each step, plus the loss of the final parameters when
            ``evaluate_final`` was requested (length ``steps`` or ``steps + 1``).
        task_losses: per-task losses before each step (same length as ``losses`` minus the final entry).
        finite: ``False`` when a non-finite loss, gradient or updated parameter stopped the loop early
            (``params`` are then the last finite ones).
        seconds: wall time of the loop.
        phases: seconds spent in ``"loss"`` (evaluating ``loss_fn``), ``"grad"`` (``autograd.grad``) and
            ``"update"`` (the optimizer arithmetic).
    """

    params: dict[str, Tensor]
    losses: list[float] = field(default_factory=list)
    task_losses: list[dict[str, float]] = field(default_factory=list)
    finite: bool = True
    seconds: float = 0.0
    phases: dict[str, float] = field(default_factory=lambda: {"loss": 0.0, "grad": 0.0, "update": 0.0})


LossFn = Callable[[Mapping[str, Tensor]], "tuple[Tensor, dict[str, Tensor]]"]


def inner_loop(
    loss_fn: LossFn,
    params: Mapping[str, Tensor],
    config: InnerLoopConfig,
    *,
    evaluate_final: bool = False,
) -> InnerLoopResult:
    """Take ``config.steps`` gradient steps on ``loss_fn`` starting from ``params``.

    Args:
        loss_fn: maps the current adapted parameters to ``(total_loss, per_task_losses)``. It must build the
            loss from those tensors (e.g. via :func:`call_method`) so gradients reach them.
        params: the parameters to adapt. For test-time adaptation pass detached leaf copies with
            ``requires_grad=True``; for MAML pass the live parameters (graph-connected).
        config: steps, step size, optimizer, second-order flag.
        evaluate_final: also evaluate the loss at the final parameters (for acceptance rules; note that
            ``TTAWrapper`` evaluates its own final loss on the first step's draws instead).

    Returns:
        :class:`InnerLoopResult`; a non-finite loss stops the loop, keeps the last finite parameters and sets
        ``finite=False`` (callers decide whether to fall back).
    """
    t0 = time.perf_counter()
    names = list(params)
    current = dict(params)
    result = InnerLoopResult(params=current)
    m = {n: torch.zeros_like(p) for n, p in current.items()} if config.optimizer == "adam" else {}
    v = {n: torch.zeros_like(p) for n, p in current.items()} if config.optimizer == "adam" else {}
    phases = result.phases
    for step in range(config.steps):
        tick = time.perf_counter()
        loss, per_task = loss_fn(current)
        value = float(loss.detach())
        phases["loss"] += time.perf_counter() - tick
        tick = time.perf_counter()
        result.losses.append(value)
        result.task_losses.append({k: float(t.detach()) for k, t in per_task.items()})
        if not math.isfinite(value):
            result.finite = False
            break
        if loss.requires_grad:
            grads = torch.autograd.grad(
                loss,
                [current[n] for n in names],
                create_graph=config.create_graph,
                allow_unused=True,
            )
        else:  # no task loss depends on the adapted parameters (e.g. a non-differentiable rejector)
            grads = [None] * len(names)
        grads = [torch.zeros_like(current[n]) if g is None else g for n, g in zip(names, grads)]
        phases["grad"] += time.perf_counter() - tick
        tick = time.perf_counter()
        if not all(bool(torch.isfinite(g).all()) for g in grads):
            result.finite = False
            break
        if config.grad_clip is not None:
            norm = torch.sqrt(sum((g.detach() ** 2).sum() for g in grads))
            scale = (config.grad_clip / (norm + 1e-12)).clamp(max=1.0)
            grads = [g * scale for g in grads]
        updated = {}
        for n, g in zip(names, grads):
            p = current[n]
            if config.optimizer == "sgd":
                updated[n] = p - config.lr * g
            else:
                b1, b2 = config.betas
                m[n] = b1 * m[n] + (1 - b1) * g
                v[n] = b2 * v[n] + (1 - b2) * g * g
                m_hat = m[n] / (1 - b1 ** (step + 1))
                v_hat = v[n] / (1 - b2 ** (step + 1))
                # sqrt(v + tiny) instead of sqrt(v): at v = 0 (a parameter with zero gradient) sqrt has an infinite
                # derivative, which turns second-order meta-gradients into NaN. The forward value is unchanged
                # to ~1e-14.
                updated[n] = p - config.lr * m_hat / (torch.sqrt(v_hat + 1e-30) + config.adam_eps)
        # A huge step can overflow parameters even when the gradient was finite.
        if not all(bool(torch.isfinite(p.detach()).all()) for p in updated.values()):
            result.finite = False
            phases["update"] += time.perf_counter() - tick
            break
        current = updated
        result.params = current
        phases["update"] += time.perf_counter() - tick
    if evaluate_final and result.finite:
        with torch.no_grad() if not config.create_graph else contextlib.nullcontext():
            loss, _ = loss_fn(current)
        value = float(loss.detach())
        result.losses.append(value)
        if not math.isfinite(value):
            result.finite = False
    result.seconds = time.perf_counter() - t0
    return result
