"""Register a real pair with the native DHVR-style model (Hough voting), with and without test-time adaptation.

Usage::

    python examples/register_dhvr.py [--pair PATH_TO_PAIR_DIR] [--out register_dhvr.png] [--trials 20000]

``--pair`` is a pair folder (``source.*``, ``target.*``, ``T_gt.npy``/``T_gt.txt``); a missing or unreadable one is
an error (one line, exit status 2). Without ``--pair``: ``../shared/data/pairs/3dmatch_redkitchen/bin1_to_bin0``
when present, else a generated pair.
No pretrained weights ship with pcr-tta: descriptors are FPFH (:class:`~pcr_tta.backbones.dgr.FPFHEncoder`) and the
Hough refiner is UNTRAINED, which by construction (zero-initialised residual head) is plain Hough voting on the
vote counts; no training happens here. Prints RE (degrees), TE (metres) and wall time, writes a before/after PNG.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import pcr_tta
from pcr_tta.backbones.dgr import FPFHEncoder
from pcr_tta.backbones.dhvr import DHVRConfig, DHVRModel, HoughRefiner

# Shared helpers of the DGR example (this script's folder is on sys.path when run as a script).
from register_dgr import PairError, fail, load_pair, output_png, positive_float, positive_int, report, save_png


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", type=Path, default=None,
                        help="pair folder (source.*, target.*, T_gt.npy|txt); default: the shared 3DMatch pair")
    parser.add_argument("--voxel", type=positive_float, default=0.05, help="voxel size in metres (0.3 for LiDAR)")
    parser.add_argument("--trials", type=positive_int, default=20_000, help="triplets voted (DHVR: 100k-200k on a GPU)")
    parser.add_argument("--out", type=output_png, default=Path("register_dhvr.png"))
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch CPU threads (default 1: busy machines oversubscribe)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    pcr_tta.tune_malloc()  # faster CPU inference, same results (pcr_tta.runtime)

    g = torch.Generator().manual_seed(0)
    try:
        src, tgt, T_gt, what = load_pair(args.pair, g)
    except PairError as err:
        return fail(str(err))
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
