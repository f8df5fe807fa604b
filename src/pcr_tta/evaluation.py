"""Scoring registration methods on pairs with the standard protocol (RR, RE/TE over successful pairs, time)."""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Iterable, Sequence

from tqdm.auto import tqdm

from .metrics import INDOOR, RecallThresholds, rotation_error, translation_error
from .types import RegistrationPair, RegistrationResult

__all__ = ["PairScore", "Summary", "bootstrap_interval", "score_method", "summarize", "format_table"]

Method = Callable[[RegistrationPair], RegistrationResult]


def bootstrap_interval(values: Sequence[float] | Sequence[bool], other: Sequence[float] | Sequence[bool] | None = None,
                       *, level: float = 0.95, resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` over pairs, or of the *paired* difference
    ``values - other`` (the same pairs resampled for both, e.g. TTA vs no TTA on one model).

    Args:
        values: ``(n,)`` per-pair outcomes (success as bool/0-1, or errors).
        other: ``(n,)`` the second method's outcomes on the same pairs, in the same order.
        level: coverage (0.95: the 2.5 and 97.5 percentiles).
        resamples: bootstrap resamples.
        seed: seed of the resampling (``numpy.random.default_rng``).

    Returns:
        ``(low, high)``, in the units of ``values``.

    Raises:
        ValueError: no values, ``other`` of another length, or ``level`` outside (0, 1).
    """
    import numpy as np

    a = np.asarray(values, dtype=float)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"values must be a non-empty 1-D sequence, got shape {a.shape}")
    if other is not None:
        b = np.asarray(other, dtype=float)
        if b.shape != a.shape:
            raise ValueError(f"paired outcomes must have the same length: {a.shape} vs {b.shape}")
        a = a - b
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    means = a[rng.integers(0, a.size, size=(resamples, a.size))].mean(axis=1)
    tail = 100 * (1 - level) / 2
    return float(np.percentile(means, tail)), float(np.percentile(means, 100 - tail))


@dataclass
class PairScore:
    """One pair's outcome. ``rotation_error`` in degrees, ``translation_error`` in metres, ``seconds`` wall time.

    ``error`` is empty for a scored pair; for a pair that could not be read or registered it holds the reason
    (one line), RE/TE are NaN and ``success`` is ``False`` (a failure counts against recall).
    """

    method: str
    pair: str
    scene: str
    rotation_error: float
    translation_error: float
    success: bool
    seconds: float
    extras: dict[str, Any] = field(default_factory=dict)
    error: str = ""

    @classmethod
    def failure(cls, method: str, pair: str, reason: str, *, scene: str = "", seconds: float = math.nan,
                extras: dict[str, Any] | None = None) -> "PairScore":
        """The row of a pair that could not be scored: NaN errors, ``success=False``, ``error=reason``."""
        reason = " ".join(str(reason).split()) or "unknown error"  # one line, whatever the exception said
        return cls(method=method, pair=pair, scene=scene, rotation_error=math.nan, translation_error=math.nan,
                   success=False, seconds=seconds, extras=dict(extras or {}), error=reason)

    def as_row(self) -> dict[str, Any]:
        row = asdict(self)
        row.update(row.pop("extras"))
        return row


@dataclass(frozen=True)
class Summary:
    """Aggregate over pairs: recall over pairs and averaged over scenes; RE/TE means and medians over
    *successful* pairs (as DGR and PointDSC report; RE in degrees, TE in metres); median seconds per pair.

    ``failed`` counts pairs that could not be read or registered (included in ``pairs``, never successful).
    """

    method: str
    pairs: int
    recall: float
    scene_recall: float
    mean_re: float
    mean_te: float
    seconds_per_pair: float
    median_re: float = math.nan
    median_te: float = math.nan
    failed: int = 0


def score_method(
    name: str,
    method: Method,
    pairs: Iterable[RegistrationPair],
    thresholds: RecallThresholds = INDOOR,
    *,
    progress: bool = True,
    total: int | None = None,
) -> list[PairScore]:
    """Run ``method`` on every pair (ground truth is hidden from it) and score the result."""
    scores = []
    for pair in tqdm(pairs, desc=name, total=total, disable=not progress, dynamic_ncols=True):
        T_gt = pair.T_target_source
        if T_gt is None:
            raise ValueError(f"pair {pair.name!r} has no ground truth; cannot score it")
        t0 = time.perf_counter()
        result = method(pair.without_ground_truth())
        seconds = time.perf_counter() - t0
        T = result.transform.detach().double().cpu()
        re = float(rotation_error(T, T_gt.double()))
        te = float(translation_error(T, T_gt.double()))
        extras = {}
        diag = result.extras.get("tta")
        if diag is not None:
            extras = {
                "tta_accepted": diag.accepted,
                "tta_loss_first": diag.losses[0] if diag.losses else math.nan,
                "tta_loss_last": diag.losses[-1] if diag.losses else math.nan,
                "tta_fallback": diag.fallback_reason or "",
            }
        scores.append(
            PairScore(
                method=name,
                pair=pair.name,
                scene=str(pair.meta.get("scene", pair.meta.get("domain", ""))),
                rotation_error=re,
                translation_error=te,
                success=re < thresholds.rotation_deg and te < thresholds.translation_m,
                seconds=seconds,
                extras=extras,
            )
        )
    return scores


def summarize(scores: Sequence[PairScore]) -> Summary:
    """Aggregate :class:`PairScore` rows of one method."""
    if not scores:
        raise ValueError("no scores to summarise")
    ok = [s for s in scores if s.success]
    timed = [s.seconds for s in scores if math.isfinite(s.seconds)]
    scenes: dict[str, list[bool]] = {}
    for s in scores:
        scenes.setdefault(s.scene, []).append(s.success)
    return Summary(
        method=scores[0].method,
        pairs=len(scores),
        recall=len(ok) / len(scores),
        scene_recall=statistics.fmean(sum(v) / len(v) for v in scenes.values()),
        mean_re=statistics.fmean(s.rotation_error for s in ok) if ok else math.nan,
        mean_te=statistics.fmean(s.translation_error for s in ok) if ok else math.nan,
        seconds_per_pair=statistics.median(timed) if timed else math.nan,
        median_re=statistics.median(s.rotation_error for s in ok) if ok else math.nan,
        median_te=statistics.median(s.translation_error for s in ok) if ok else math.nan,
        failed=sum(1 for s in scores if s.error),
    )


def format_table(summaries: Sequence[Summary]) -> str:
    """A fixed-width text table: method, pairs, failed, RR (%), scene RR (%), mean and median RE (deg) and TE (cm)
    over successful pairs, median seconds per pair."""
    header = (f"{'method':<28} {'pairs':>5} {'failed':>6} {'RR %':>6} {'sceneRR %':>9} {'RE deg':>7} {'RE med':>7} "
              f"{'TE cm':>7} {'TE med':>7} {'s/pair':>7}")
    lines = [header, "-" * len(header)]
    for s in summaries:
        lines.append(
            f"{s.method:<28} {s.pairs:>5d} {s.failed:>6d} {100 * s.recall:>6.1f} {100 * s.scene_recall:>9.1f} "
            f"{s.mean_re:>7.2f} {s.median_re:>7.2f} {100 * s.mean_te:>7.2f} {100 * s.median_te:>7.2f} "
            f"{s.seconds_per_pair:>7.3f}"
        )
    return "\n".join(lines)
