"""Summaries: means and medians over successful pairs, failures counted and never successful."""

from __future__ import annotations

import math

import pytest

from pcr_tta.evaluation import PairScore, format_table, summarize


def score(pair: str, re: float, te: float, ok: bool, seconds: float = 1.0) -> PairScore:
    return PairScore("m", pair, "s", re, te, ok, seconds)


class TestSummarize:
    def test_medians_next_to_means_over_successful_pairs(self):
        rows = [score("a", 1.0, 0.01, True), score("b", 2.0, 0.02, True), score("c", 9.0, 0.30, True),
                score("d", 90.0, 5.0, False)]
        s = summarize(rows)
        assert s.mean_re == pytest.approx(4.0) and s.median_re == pytest.approx(2.0)
        assert s.mean_te == pytest.approx(0.11) and s.median_te == pytest.approx(0.02)
        assert s.recall == pytest.approx(0.75) and s.failed == 0

    def test_failures_count_against_recall_and_are_counted(self):
        failed = PairScore.failure("m", "x", "cannot read pair:\n  bad file")
        assert failed.error == "cannot read pair: bad file" and not failed.success
        assert math.isnan(failed.rotation_error) and math.isnan(failed.seconds)
        s = summarize([score("a", 1.0, 0.01, True), failed])
        assert s.failed == 1 and s.pairs == 2 and s.recall == pytest.approx(0.5)
        assert s.seconds_per_pair == pytest.approx(1.0)  # failed pairs have no time

    def test_table_shows_medians_and_failures(self):
        table = format_table([summarize([score("a", 1.0, 0.01, True), PairScore.failure("m", "x", "e")])])
        header, _, row = table.splitlines()
        assert "RE med" in header and "TE med" in header and "failed" in header
        assert row.split()[:3] == ["m", "2", "1"]


class TestBootstrapInterval:
    def test_interval_brackets_the_mean_and_is_seeded(self):
        from pcr_tta.evaluation import bootstrap_interval

        values = [1] * 70 + [0] * 30
        lo, hi = bootstrap_interval(values)
        assert lo < 0.7 < hi and 0.5 < lo and hi < 0.85
        assert bootstrap_interval(values) == (lo, hi)

    def test_paired_difference_of_identical_outcomes_is_exactly_zero(self):
        from pcr_tta.evaluation import bootstrap_interval

        a = [1, 0, 1, 1, 0, 1]
        assert bootstrap_interval(a, a) == (0.0, 0.0)
        # Paired: the same pairs resampled for both, so a constant +1 difference has no spread at all.
        assert bootstrap_interval([1] * 6, [0] * 6) == (1.0, 1.0)

    def test_bad_input_is_named(self):
        from pcr_tta.evaluation import bootstrap_interval

        with pytest.raises(ValueError, match="non-empty"):
            bootstrap_interval([])
        with pytest.raises(ValueError, match="same length"):
            bootstrap_interval([1, 0], [1])
        with pytest.raises(ValueError, match="level"):
            bootstrap_interval([1, 0], level=1.5)
