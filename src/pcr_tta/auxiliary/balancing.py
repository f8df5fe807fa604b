"""Weighting of the auxiliary losses: ``L_aux = Σ_i λ_i ℓ_i`` with ``λ = softmax(1 / (2 c_i²))``."""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch
from torch import Tensor, nn

__all__ = ["LossBalancer"]


class LossBalancer(nn.Module):
    """Combine per-task losses with learnable or fixed weights.

    Learnable (default, the paper's scheme): one parameter ``c_i`` per task, initialised to 1, and
    ``λ = softmax(1 / (2 c²))`` — at initialisation every task has weight ``1 / n_tasks``. The ``c`` are trained with
    the auxiliary loss during joint training and are frozen at test time (the wrapper never adapts them).

    Fixed: pass ``weights`` (e.g. for the paper's ablation); they are stored as a buffer and not normalised.

    Args:
        names: task names, in order.
        weights: optional fixed weight per task name.
    """

    def __init__(self, names: Sequence[str], weights: Mapping[str, float] | None = None) -> None:
        super().__init__()
        if len(set(names)) != len(names):
            raise ValueError(f"task names must be unique, got {list(names)}")
        self.names = list(names)
        if weights is None:
            self.c = nn.Parameter(torch.ones(len(self.names)))
            self.register_buffer("fixed", None)
        else:
            missing = set(self.names) - set(weights)
            if missing:
                raise ValueError(f"fixed weights missing for tasks {sorted(missing)}")
            unknown = set(weights) - set(self.names)
            if unknown:
                raise ValueError(f"fixed weights given for unknown tasks {sorted(unknown)}; tasks are {self.names}")
            for name, w in weights.items():
                if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
                    raise ValueError(f"fixed weight of task {name!r} must be a finite number >= 0, got {w!r}")
            self.c = None
            self.register_buffer("fixed", torch.tensor([float(weights[n]) for n in self.names]))

    @property
    def learnable(self) -> bool:
        return self.c is not None

    def weights(self) -> Tensor:
        """``(n_tasks,)`` weights λ in task order."""
        if self.c is not None:
            return torch.softmax(1.0 / (2.0 * self.c**2), dim=0)
        return self.fixed

    def forward(self, losses: Mapping[str, Tensor]) -> Tensor:
        """``Σ λ_i ℓ_i`` over the tasks (every task name must be present)."""
        if not self.names:
            raise ValueError("no auxiliary tasks to balance")
        missing = [n for n in self.names if n not in losses]
        if missing:
            raise KeyError(f"missing losses for tasks {missing}")
        lam = self.weights()
        return sum(lam[i] * losses[n] for i, n in enumerate(self.names))
