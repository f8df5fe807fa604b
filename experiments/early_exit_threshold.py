"""Choose the early-exit threshold of a shipped model on its *validation* split (never the test pairs).

    python experiments/early_exit_threshold.py                       # pointdsc-indoor, 100 validation pairs
    python experiments/early_exit_threshold.py --model pointdsc-indoor --pairs 200 --target 0.98

``TTAWrapper(early_exit=τ)`` skips adaptation when the unadapted registration's inlier ratio is at least τ. This
script registers validation pairs (seed 1: training used seed 0, the test pairs of docs/results.md seed 2) without
adaptation, and prints, for candidate thresholds, the fraction of pairs that would exit and the plain recall among
them. The chosen τ is the smallest candidate whose exiting pairs register at least ``--target`` (0.95) of the time (so
adaptation is skipped only where the model is already right), with at least 10 exits.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="pointdsc-indoor")
    p.add_argument("--pairs", type=int, default=100)
    p.add_argument("--target", type=float, default=0.95, help="plain recall required among the exiting pairs")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    from tqdm import tqdm

    from pcr_tta import pretrained
    from pcr_tta.data.synthetic import valid_pairs
    from pcr_tta.metrics import PRESETS, registration_success

    wrapper = pretrained(args.model, steps=0)
    thr = PRESETS[wrapper.recipe.domain.thresholds]
    pairs, _ = valid_pairs(wrapper.recipe.domain.config(), args.pairs, 1)
    ratio, ok = [], []
    for pair in tqdm(pairs, desc="validation pairs"):
        out = wrapper.register(pair.without_ground_truth())
        ratio.append(out.inlier_ratio)
        ok.append(bool(registration_success(out.transform.double(), pair.T_target_source.double(), thr)))
    ratio_a, ok_a = np.array(ratio), np.array(ok, dtype=float)
    print(f"{args.model}: {len(pairs)} validation pairs (seed 1), plain recall {100 * ok_a.mean():.1f} %; "
          f"inlier ratio of successes median {np.median(ratio_a[ok_a == 1]) if ok_a.any() else float('nan'):.3f}, "
          f"of failures median {np.median(ratio_a[ok_a == 0]) if (ok_a == 0).any() else float('nan'):.3f}")
    print("| τ | pairs exiting % | plain RR % among exiting | plain RR % among adapted |")
    print("|---|---|---|---|")
    chosen = None
    # Candidates: the validation ratios' own quantiles (the ratios are small, ~0.03-0.06 for the shipped PointDSC's 2000
    # correspondences, so a fixed grid would miss them), rounded to 3 decimals.
    for tau in sorted({round(float(q), 3) for q in np.quantile(ratio_a, np.arange(0.30, 1.0, 0.05))}):
        gate = ratio_a >= tau
        among = ok_a[gate].mean() if gate.any() else float("nan")
        rest = ok_a[~gate].mean() if (~gate).any() else float("nan")
        print(f"| {tau:.3f} | {100 * gate.mean():.1f} | {100 * among:.1f} | {100 * rest:.1f} |")
        if chosen is None and gate.sum() >= 10 and among >= args.target:
            chosen = tau
    print(f"chosen τ = {chosen} (smallest with ≥ {100 * args.target:.0f} % plain recall among ≥ 10 exiting pairs)"
          if chosen is not None else "no candidate meets the target")


if __name__ == "__main__":
    main()
