"""pcr-tta demo (`make demo`): the whole Point-TTA loop on CPU in a few minutes.

1. builds the reference model (EdgeConv encoder, mutual-NN matching, spatial-consistency rejector, weighted SVD);
2. trains it jointly (primary + auxiliary losses) on generated `object` scans, then meta-auxiliary (MAML);
3. registers held-out pairs from a *shifted* domain (`object-noisy`: 3x sensor noise and 5% outliers) with and
   without test-time adaptation, and prints RR / RE / TE and seconds per pair.

The numbers come from a deliberately small run; `experiments/domain_shift.py` runs the bigger one reported in
docs/results.md. Pass --quick for an even shorter smoke run.
"""

from __future__ import annotations

import argparse
import time

import torch

from pcr_tta.pipelines import DomainShiftConfig, run_domain_shift


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny smoke run (~1 minute)")
    args = p.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)  # initialisation of the freshly built model
    if args.quick:
        cfg = DomainShiftConfig(num_points=256, train_pairs=8, test_pairs=4, joint_epochs=1, meta_pairs=4, tta_steps=2)
    else:
        cfg = DomainShiftConfig(num_points=512, train_pairs=32, test_pairs=12, joint_epochs=3, meta_pairs=8)
    print(f"pcr-tta demo: train on '{cfg.train_domain}' ({cfg.train_pairs} pairs), test on shifted "
          f"'{cfg.test_domain}' ({cfg.test_pairs} pairs), {cfg.num_points} points per cloud, "
          f"TTA = {cfg.tta_steps} {cfg.tta_optimizer} steps at lr {cfg.tta_lr}")
    t0 = time.perf_counter()
    report = run_domain_shift(cfg)
    print()
    print(report.table())
    print(f"\nRR: registration recall (RE < {cfg.thresholds.rotation_deg:g} deg and TE < "
          f"{100 * cfg.thresholds.translation_m:g} cm); RE/TE: means over successful pairs.")
    print(f"training: joint {report.train_seconds['joint']:.0f} s, meta {report.train_seconds['meta']:.0f} s; "
          f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
