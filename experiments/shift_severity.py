"""How hard is a sensor shift for a shipped model? Plain recall on *validation* pairs at several severities.

    python experiments/shift_severity.py dgr-outdoor-aux max_range=30 max_range=20 max_range=15
    python experiments/shift_severity.py pointdsc-outdoor-aux outlier_ratio=0.1 outlier_ratio=0.2 outlier_ratio=0.3
    python experiments/shift_severity.py pointdsc-indoor --domain indoor-varied noise_std=0.006,outlier_ratio=0.1

A shift condition of ``experiments/results.py`` is only informative about TTA if plain inference leaves room (a
shift at which the model still registers everything cannot show a gain). This script picks that severity on the
validation seed (1) of the model's training domain, so the test pairs (seed 2) are never looked at before the
condition runs. Each severity is one or more ``knob=value`` settings of :class:`~pcr_tta.data.synthetic.DomainConfig`
joined by commas; the first ``--pairs`` pairs that generate (:func:`~pcr_tta.data.synthetic.valid_pairs`) are
registered without TTA, one torch thread.

Prints one line per severity: the knobs, successes / pairs under the domain's recall thresholds, seconds per pair.
"""

from __future__ import annotations

import argparse
import time

import torch

from pcr_tta import TTAWrapper, pretrained
from pcr_tta.data.synthetic import shift, valid_pairs
from pcr_tta.metrics import PRESETS, registration_success

VALIDATION_SEED = 1


def parse_severity(text: str) -> dict[str, float]:
    """``"max_range=15,noise_std=0.05"`` -> ``{"max_range": 15.0, "noise_std": 0.05}``."""
    knobs = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"severity {text!r}: expected knob=value[,knob=value...]")
        knobs[key] = float(value)
    return knobs


def plain_recall(wrapper: TTAWrapper, domain: str, knobs: dict[str, float], pairs: int) -> tuple[int, int, float]:
    """(successes, pairs, seconds per pair) of a pretrained ``wrapper`` without TTA on shifted validation pairs."""
    thresholds = PRESETS[wrapper.recipe.domain.thresholds]
    batch, _ = valid_pairs(shift(domain, **knobs), pairs, seed=VALIDATION_SEED)
    tick = time.perf_counter()
    ok = sum(int(registration_success(wrapper.register(pair.without_ground_truth()).transform.double(),
                                      pair.T_target_source.double(), thresholds)) for pair in batch)
    return ok, len(batch), (time.perf_counter() - tick) / max(len(batch), 1)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="a shipped model, e.g. dgr-outdoor-aux")
    p.add_argument("severities", nargs="+", help="knob=value[,knob=value...] per severity")
    p.add_argument("--domain", default=None, help="the domain to shift (default: the model's training domain)")
    p.add_argument("--pairs", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    wrapper = pretrained(args.model)
    domain = args.domain or wrapper.recipe.domain.name
    for text in args.severities:
        ok, n, seconds = plain_recall(wrapper, domain, parse_severity(text), args.pairs)
        print(f"{args.model} on {domain} + {text}: plain {ok}/{n} ({100 * ok / max(n, 1):.0f} %), "
              f"{seconds:.2f} s/pair", flush=True)


if __name__ == "__main__":
    main()
