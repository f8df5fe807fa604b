"""End-to-end pipelines on generated data: train the reference model, then compare no-TTA / TTA.

Used by ``examples/demo.py`` (quick settings) and ``experiments/domain_shift.py`` (the reported experiment), so
both run the same code. Models and loops stay separate: this module only wires them together.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .data.synthetic import SyntheticPairs, shift
from .evaluation import PairScore, Summary, format_table, score_method, summarize
from .metrics import INDOOR, RecallThresholds
from .models.reference import ReferenceConfig, ReferenceModel
from .trainer import MetaAuxTrainer
from .wrapper import TTAWrapper

__all__ = ["DomainShiftConfig", "DomainShiftReport", "run_domain_shift"]


@dataclass(frozen=True)
class DomainShiftConfig:
    """One train-on-A / test-on-B experiment.

    Attributes:
        train_domain / test_domain: names from :data:`pcr_tta.data.synthetic.DOMAINS`.
        num_points: points per cloud (synthetic generator cap).
        train_pairs / test_pairs: dataset sizes.
        batch_size: pairs per optimisation step.
        joint_epochs / meta_epochs: passes over the training pairs per phase (meta uses ``meta_pairs`` of them).
        meta_pairs: training pairs used for the (slower, second-order) meta phase.
        tta_steps / tta_lr / tta_optimizer: test-time adaptation settings (also the meta inner loop's).
        joint_lr / outer_lr: learning rates of the two phases.
        first_order: first-order meta-gradients.
        model: reference model configuration.
        seed: data and trainer seed (test pairs use ``seed + 1``).
    """

    train_domain: str = "object"
    test_domain: str = "object-noisy"
    num_points: int = 512
    train_pairs: int = 64
    test_pairs: int = 24
    batch_size: int = 4
    joint_epochs: int = 3
    meta_epochs: int = 1
    meta_pairs: int = 16
    tta_steps: int = 3
    tta_lr: float = 1e-3
    tta_optimizer: str = "adam"
    joint_lr: float = 2e-3
    outer_lr: float = 2e-4
    first_order: bool = False
    model: ReferenceConfig = field(
        default_factory=lambda: ReferenceConfig(k=32, radius=0.05, inlier_threshold=0.02, max_points=512)
    )
    seed: int = 0
    thresholds: RecallThresholds = INDOOR


@dataclass
class DomainShiftReport:
    config: DomainShiftConfig
    summaries: list[Summary]
    scores: list[PairScore]
    train_seconds: dict[str, float]
    history: list[dict[str, Any]]

    def table(self) -> str:
        return format_table(self.summaries)


def _batches(dataset, batch_size: int, limit: int | None = None) -> list[list]:
    n = len(dataset) if limit is None else min(limit, len(dataset))
    items = [dataset[i] for i in range(n)]
    return [items[i : i + batch_size] for i in range(0, n, batch_size)]


def run_domain_shift(
    config: DomainShiftConfig = DomainShiftConfig(),
    *,
    progress: bool = True,
    checkpoint_dir: str | os.PathLike | None = None,
) -> DomainShiftReport:
    """Train the reference model jointly, then meta-auxiliary; score four settings on the shifted test domain:
    joint / no TTA, joint / TTA, meta / no TTA, meta / TTA. With ``checkpoint_dir``, trainer checkpoints
    ``joint.pt`` and ``meta.pt`` are written there (usable with ``pcr-tta eval --method reference --checkpoint``)."""
    train = SyntheticPairs(shift(config.train_domain, num_points=config.num_points), config.train_pairs, seed=config.seed)
    test = SyntheticPairs(shift(config.test_domain, num_points=config.num_points), config.test_pairs, seed=config.seed + 1)
    train_batches = _batches(train, config.batch_size)
    test_pairs = [test[i] for i in range(len(test))]

    model = ReferenceModel(config.model)
    wrapper = TTAWrapper(model, steps=config.tta_steps, lr=config.tta_lr, optimizer=config.tta_optimizer)
    trainer = MetaAuxTrainer(
        wrapper,
        inner_steps=config.tta_steps,
        inner_lr=config.tta_lr,
        outer_lr=config.outer_lr,
        joint_lr=config.joint_lr,
        first_order=config.first_order,
        seed=config.seed,
    )
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    trainer.fit_joint(train_batches, epochs=config.joint_epochs, progress=progress)
    seconds["joint"] = time.perf_counter() - t0
    if checkpoint_dir is not None:
        Path(checkpoint_dir).mkdir(parents=True, exist_ok=True)
        trainer.save_checkpoint(Path(checkpoint_dir) / "joint.pt")

    def evaluate(label: str) -> list[PairScore]:
        plain = score_method(f"{label} / no TTA", wrapper.register, test_pairs, config.thresholds, progress=progress)
        tta = score_method(f"{label} / TTA", wrapper, test_pairs, config.thresholds, progress=progress)
        return plain + tta

    scores = evaluate("joint")
    t0 = time.perf_counter()
    trainer.fit_meta(_batches(train, config.batch_size, config.meta_pairs), epochs=config.meta_epochs, progress=progress)
    seconds["meta"] = time.perf_counter() - t0
    if checkpoint_dir is not None:
        trainer.save_checkpoint(Path(checkpoint_dir) / "meta.pt")
    scores += evaluate("meta-aux")
    by_method: dict[str, list[PairScore]] = {}
    for s in scores:
        by_method.setdefault(s.method, []).append(s)
    summaries = [summarize(v) for v in by_method.values()]
    return DomainShiftReport(config, summaries, scores, seconds, trainer.history)
