"""Why the fast DGR head does not learn here: how much rigidity signal does a local 6-D neighbourhood carry?

    python experiments/dgr_receptive_field.py --pairs 16

DGR's inlier network sees each correspondence's neighbourhood in the 6-D space ``[src / v | tgt / v]`` (v: voxel).
The fast :class:`~pcr_tta.backbones.dgr.KNNGraphInlierNet` sees its ``k`` nearest correspondences there. Rigid
motion preserves lengths, so two inliers ``i, j`` satisfy ``| |s_i - s_j| - |t_i - t_j| | ~ 0``; the number of
such length-consistent partners is the signal PointDSC's spatial compatibility feeds its head. This script scores
every correspondence by that count, restricted to partners inside a 6-D radius (or among its ``k`` nearest), and
prints the AUC of the score against the ground-truth inlier labels (P(an inlier outscores an outlier); 0.5 is
chance) -- the best a network whose receptive field is that neighbourhood could do from this cue alone.

Correspondences are those of ``dgr-indoor``'s recipe on its validation split: ``pointdsc-indoor``'s shipped
encoder (the DGR head is not involved in matching), one-way nearest neighbours, the best 2000 by feature distance
(the recipe's cap) or all of them (``--no-cap``, DGR's default). Labels: residual under the ground truth below the
recipe's ``label_multiplier`` x voxel (4 voxels, 20 cm).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from head_diagnostics import auc  # noqa: E402


def consistency_scores(
    coords: torch.Tensor, tolerance: float, radii: list[float], ks: list[int]
) -> dict[str, torch.Tensor]:
    """Per-correspondence counts of length-consistent partners, ``(K,)`` each, keyed by neighbourhood name (a
    correspondence is its own partner, in every neighbourhood).

    ``coords``: ``(K, 6)`` correspondence coordinates in voxels; ``tolerance`` in voxels.
    """
    from pcr_tta.backbones.dgr import knn_graph

    d6 = torch.cdist(coords, coords).fill_diagonal_(0.0)  # (K, K) 6-D distances; cdist's diagonal can be ~1e-7
    src, tgt = coords[:, :3], coords[:, 3:]
    consistent = (torch.cdist(src, src) - torch.cdist(tgt, tgt)).abs() < tolerance  # (K, K)
    out: dict[str, torch.Tensor] = {}
    for k in ks:
        idx = knn_graph(coords, k)  # (K, k), what KNNGraphInlierNet connects
        out[f"{k} nearest"] = consistent.gather(1, idx).sum(1).double()
    for r in radii:
        out[f"radius {r:g} vox"] = (consistent & (d6 < r)).sum(1).double()
    out["all (PointDSC's degree)"] = consistent.sum(1).double()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=16, help="validation pairs (the recipe's fixed split)")
    p.add_argument("--tolerance", type=float, default=2.0, help="length consistency, voxels")
    p.add_argument("--radii", type=float, nargs="+", default=[5, 10, 20, 40], help="6-D radii, voxels")
    p.add_argument("--ks", type=int, nargs="+", default=[16, 32], help="nearest-neighbour counts")
    p.add_argument("--no-cap", action="store_true", help="every one-way match (DGR's default) instead of 2000")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()

    from pcr_tta.backbones.dgr import correspondence_coordinates
    from pcr_tta.protocol import inlier_labels
    from pcr_tta.recipes import get_recipe
    from pcr_tta.training import _Data, _load_init, build_wrapper

    recipe = get_recipe("dgr-indoor")
    wrapper = build_wrapper(recipe)
    _load_init(wrapper, recipe)
    wrapper.eval()
    model = wrapper.model
    if args.no_cap:
        model.max_correspondences = None
    data = _Data(recipe.replace(domain={**recipe.domain.__dict__, "cache": False}), Path("."))
    rows: dict[str, list[float]] = {}
    sizes, ratios = [], []
    for i in range(min(args.pairs, len(data.val))):
        pair = data.val[i]
        with torch.no_grad(), wrapper.norm_mode():
            res = model(pair.source, pair.target)
        src, tgt, corr = res.source_points, res.target_points, res.correspondences
        labels = inlier_labels(src, tgt, corr, pair.T_target_source.to(src.dtype), model.inlier_threshold) > 0.5
        coords = correspondence_coordinates(src, tgt, corr, model.voxel_size).double()
        sizes.append(corr.shape[0])
        ratios.append(float(labels.double().mean()))
        for name, score in consistency_scores(coords, args.tolerance, args.radii, args.ks).items():
            rows.setdefault(name, []).append(auc(score, labels))

    cap = "every one-way match" if args.no_cap else f"best {model.max_correspondences}"
    print(f"`python experiments/dgr_receptive_field.py {' '.join(sys.argv[1:])}`: {len(sizes)} validation pairs of "
          f"dgr-indoor's recipe, correspondences: {cap} (K median {statistics.median(sizes):.0f}), inlier ratio "
          f"median {statistics.median(ratios):.3f}, tolerance {args.tolerance:g} voxels; "
          f"{time.perf_counter() - t0:.0f} s")
    print()
    print("| neighbourhood of each correspondence | AUC median | min | max |")
    print("|---|---|---|---|")
    for name, values in rows.items():
        v = [x for x in values if x == x]
        print(f"| {name} | {statistics.median(v):.3f} | {min(v):.3f} | {max(v):.3f} |")


if __name__ == "__main__":
    main()
