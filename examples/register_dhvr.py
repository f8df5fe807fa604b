"""Register a real pair with the native DHVR-style model (Hough voting), with and without test-time adaptation.

Usage::

    python examples/register_dhvr.py [--pair PATH_TO_PAIR_DIR] [--out register_dhvr.png] [--trials 20000]

The pair defaults to ``../shared/data/pairs/3dmatch_redkitchen/bin1_to_bin0`` when present, else a generated pair.
No pretrained weights ship with pcr-tta: descriptors are FPFH (:class:`~pcr_tta.backbones.dgr.FPFHEncoder`) and the
Hough refiner is UNTRAINED, which by construction (zero-initialised residual head) is plain Hough voting on the
vote counts; no training happens here. Prints RE (degrees), TE (metres) and wall time, writes a before/after PNG.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from pcr_tta.backbones.dgr import FPFHEncoder
from pcr_tta.backbones.dhvr import DHVRConfig, DHVRModel, HoughRefiner

# Shared helpers of the DGR example (this script's folder is on sys.path when run as a script).
from register_dgr import DEFAULT_PAIR, load_pair, report, save_png


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", type=Path, default=DEFAULT_PAIR, help="pair folder (source.npy, target.npy, T_gt.npy)")
    parser.add_argument("--voxel", type=float, default=0.05, help="voxel size in metres")
    parser.add_argument("--trials", type=int, default=20_000, help="triplets voted (DHVR: 100k-200k on a GPU)")
    parser.add_argument("--out", type=Path, default=Path("register_dhvr.png"))
    args = parser.parse_args()

    g = torch.Generator().manual_seed(0)
    src, tgt, T_gt, what = load_pair(args.pair, g)
    print(f"pair: {what}  ({src.shape[0]} -> {tgt.shape[0]} points)")
    print("note: untrained Hough refiner (plain Hough voting); FPFH descriptors instead of FCGF")
    # DHVR's 0.02 bins suit 100k+ votes; with fewer CPU votes coarser bins keep the peak populated.
    config = DHVRConfig(num_trial=args.trials, r_binsize=0.05, t_binsize=0.05)
    with torch.random.fork_rng():  # deterministic initialisation without seeding the caller's global RNG
        torch.manual_seed(0)
        model = DHVRModel(FPFHEncoder(args.voxel), HoughRefiner(), voxel_size=args.voxel, config=config).eval()

    t0 = time.perf_counter()
    with torch.no_grad():
        plain = model(src, tgt, torch.Generator().manual_seed(0))
    report("no TTA", plain, T_gt, time.perf_counter() - t0)
    print(f"{'':>12}  {plain.extras['num_triplets']} triplets survived the edge checks, "
          f"{plain.extras['votes'].coords.shape[0] if plain.extras['votes'] is not None else 0} occupied bins")
    transforms = {"no TTA": plain.transform}

    try:
        from pcr_tta import TTAWrapper
    except ImportError as exc:
        print(f"TTA skipped: pcr_tta.TTAWrapper is not available in this installation ({exc})")
    else:
        # DHVR's pseudo inlier logits carry no gradient (argmax peak, hard inlier set), so the "correspondence"
        # task, which backpropagates through reject(), has nothing to adapt here. The feature-level tasks reach
        # the encoder directly.
        wrapper = TTAWrapper(model, aux_tasks=["reconstruction", "byol"], steps=5, lr=1e-3)
        t0 = time.perf_counter()
        adapted = wrapper(src, tgt)
        report("TTA", adapted, T_gt, time.perf_counter() - t0)
        transforms["TTA (5 steps)"] = adapted.transform
    transforms["ground truth"] = T_gt
    save_png(args.out, src, tgt, transforms, f"DHVR-style registration: {what}")


if __name__ == "__main__":
    main()
