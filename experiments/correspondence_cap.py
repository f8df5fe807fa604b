"""Choose a shipped model's correspondence cap on its *validation* split (never the test pairs).

    python experiments/correspondence_cap.py --model pointdsc-outdoor      # 100 validation pairs, caps 2000..500
    python experiments/correspondence_cap.py --model pointdsc-indoor --caps 2000 1000 --pairs 200

Matching keeps at most ``max_correspondences`` matches (best feature distance first), and PointDSC's attention
and seeding cost grows with their square, so a smaller cap is faster. The models were trained with the recipe's
cap (2000). This script registers validation pairs (seed 1: training used seed 0, the test pairs of
docs/results.md seed 2) without adaptation under each candidate cap, the caps of one pair back to back (so load
changes hit them alike), and prints recall, the pairs lost and gained against the trained cap, median errors and
mean seconds per pair. The chosen cap is the smallest that, like every larger candidate, loses no validation pair
the trained cap registers. A cap smaller than the trained one would then be tested on the test pairs (`experiments/results.py`) before
it became a model card's ``test_time`` setting; for `pointdsc-outdoor` none qualified (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="pointdsc-outdoor")
    p.add_argument("--pairs", type=int, default=100)
    p.add_argument("--caps", type=int, nargs="+", default=[2000, 1500, 1000, 700, 500])
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    from tqdm import tqdm

    from pcr_tta import pretrained
    from pcr_tta.data.synthetic import valid_pairs
    from pcr_tta.metrics import PRESETS, registration_success, rotation_error, translation_error

    wrapper = pretrained(args.model, steps=0)
    trained = wrapper.recipe.model.max_correspondences
    caps = list(dict.fromkeys([trained, *sorted(args.caps, reverse=True)]))  # the trained cap first: the reference
    thr = PRESETS[wrapper.recipe.domain.thresholds]
    pairs, _ = valid_pairs(wrapper.recipe.domain.config(), args.pairs, 1)
    wrapper.register(pairs[0].without_ground_truth())  # warm-up, not timed
    ok = {c: [] for c in caps}
    seconds = {c: [] for c in caps}
    errors = {c: [] for c in caps}
    for pair in tqdm(pairs, desc="validation pairs"):
        blind = pair.without_ground_truth()
        gt = pair.T_target_source.double()
        for cap in caps:
            wrapper.model.max_correspondences = cap
            tick = time.perf_counter()
            T = wrapper.register(blind).transform.double()
            seconds[cap].append(time.perf_counter() - tick)
            good = bool(registration_success(T, gt, thr))
            ok[cap].append(good)
            if good:
                errors[cap].append((float(rotation_error(T, gt)), float(translation_error(T, gt))))
    ref = np.array(ok[trained])
    print(f"{args.model}: {len(pairs)} validation pairs (seed 1), trained cap {trained}, {args.threads} thread(s)")
    print("| cap | RR % | lost / gained vs trained cap | RE med ° | TE med cm | s/pair mean | time vs trained cap |")
    print("|---|---|---|---|---|---|---|")
    chosen, losing = trained, False
    for cap in caps:
        a = np.array(ok[cap])
        lost, gained = int((ref & ~a).sum()), int((~ref & a).sum())
        re = statistics.median(e[0] for e in errors[cap]) if errors[cap] else float("nan")
        te = statistics.median(e[1] for e in errors[cap]) if errors[cap] else float("nan")
        mean = statistics.fmean(seconds[cap])
        print(f"| {cap} | {100 * a.mean():.1f} | {lost} / {gained} | {re:.2f} | {100 * te:.1f} | {mean:.3f} | "
              f"{mean / statistics.fmean(seconds[trained]):.2f}x |")
        losing |= lost > 0
        if not losing and cap < chosen:
            chosen = cap
    print(f"chosen cap = {chosen} (the smallest that, like every larger candidate, loses no validation pair the "
          f"trained cap {trained} registers)")


if __name__ == "__main__":
    main()
