"""Why a low-overlap condition fails: per pair, the overlap, the model's correspondences and who registers it.

    python experiments/overlap_diagnostics.py indoor-lomatch --pairs 30
    python experiments/overlap_diagnostics.py indoor-varied --pairs 20 --knob "overlap_range=(0.1, 0.3)"
    python experiments/overlap_diagnostics.py indoor-varied --pairs 20

For the first ``--pairs`` test pairs of a synthetic domain (seed 2, as experiments/results.py; ``--knob`` shifts
the domain, :func:`pcr_tta.data.synthetic.shift`), it prints the measured overlap, the number of correspondences
``K`` the model keeps, how many of them are inliers under the ground truth (the model's ``inlier_threshold``) and
whether the model (plain inference) and FPFH + RANSAC (1M iterations) register the pair (indoor thresholds:
RE < 15 deg, TE < 30 cm); then the medians and both recalls. Nothing is written. This is how the 2026-12-24 look at
``indoor-lomatch`` found that its pairs also turn the views beyond training (docs/training.md).
"""

from __future__ import annotations

import argparse
import ast

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("domain", help="a synthetic domain name (pcr_tta.data.synthetic.DOMAINS)")
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--model", default="pointdsc-indoor")
    p.add_argument("--knob", action="append", default=[], help="NAME=VALUE (a Python literal), repeatable")
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    from pcr_tta import pretrained
    from pcr_tta.data.synthetic import PairGenerationError, SyntheticPairs, get_domain, shift
    from pcr_tta.methods import build_method
    from pcr_tta.metrics import INDOOR, registration_success
    from pcr_tta.protocol import inlier_labels

    knobs = {}
    for item in args.knob:
        name, _, value = item.partition("=")
        knobs[name.strip()] = ast.literal_eval(value.strip())
    config = shift(get_domain(args.domain), **knobs) if knobs else get_domain(args.domain)
    wrapper = pretrained(args.model)
    wrapper.eval()
    model = wrapper.model
    ransac = build_method("fpfh-ransac", preset="indoor")

    def registered(T: torch.Tensor, gt: torch.Tensor) -> bool:
        return bool(registration_success(T.double(), gt.double(), INDOOR))

    pool = SyntheticPairs(config, 2 * args.pairs + 16, seed=args.seed)
    rows = []
    print("pair | overlap | K | inliers | inlier ratio | model | FPFH + RANSAC")
    for i in range(len(pool)):
        if len(rows) == args.pairs:
            break
        try:
            pair = pool[i]
        except PairGenerationError:
            continue
        with torch.no_grad(), wrapper.norm_mode():
            res = model(pair.source, pair.target)
        gt = pair.T_target_source
        labels = inlier_labels(res.source_points, res.target_points, res.correspondences,
                               gt.to(res.source_points.dtype), model.inlier_threshold) > 0.5
        row = (pair.meta["overlap"], labels.numel(), int(labels.sum()), float(labels.double().mean()),
               registered(res.transform, gt), registered(ransac(pair).transform, gt))
        rows.append(row)
        print(f"{i} | {row[0]:.2f} | {row[1]} | {row[2]} | {row[3]:.3f} | {row[4]} | {row[5]}", flush=True)
    overlap, _, inliers, ratio, ok, ok_ransac = (np.array(c, dtype=float) for c in zip(*rows))
    print(f"{len(rows)} pairs of {config.name}: overlap median {np.median(overlap):.2f} "
          f"[{overlap.min():.2f}, {overlap.max():.2f}]; inliers median {np.median(inliers):.1f}, inlier ratio median "
          f"{np.median(ratio):.3f}; {args.model} registers {int(ok.sum())}, FPFH + RANSAC {int(ok_ransac.sum())}")


if __name__ == "__main__":
    main()
