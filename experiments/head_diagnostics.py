"""How well does a head rank inliers, and what does it register? A recipe's validation split, pair by pair.

    python experiments/head_diagnostics.py --recipe dhvr-indoor --untrained        # right after init, no training
    python experiments/head_diagnostics.py --checkpoint runs/dgr-indoor/checkpoint.pt --pairs 6

For the first ``--pairs`` validation pairs (the recipe's fixed split, seed ``domain.val_seed``) it prints the
solver the model used, the number of correspondences ``K``, their ground-truth inlier ratio (the model's own
``inlier_threshold``), the AUC of the inlier logits (the probability that an inlier scores above an outlier: 0.5 is
chance), and RE / TE; then the validation recall over the whole split, exactly as training's validation computes
it. ``--untrained`` builds the recipe's model and loads its ``init`` (e.g. ``dhvr-indoor``: the shipped encoder and a
fresh refiner, which reproduces plain Hough voting), so a head's training can be compared with where it starts.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch


def auc(logits: torch.Tensor, labels: torch.Tensor) -> float:
    """P(inlier logit > outlier logit), ties counted half; NaN when either class is empty."""
    pos, neg = logits[labels], logits[~labels]
    if pos.numel() == 0 or neg.numel() == 0:
        return float("nan")
    return float(((pos[:, None] > neg[None]).double() + 0.5 * (pos[:, None] == neg[None]).double()).mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--recipe", help="built-in recipe name or JSON (with --untrained)")
    src.add_argument("--checkpoint", help="a run's checkpoint.pt / final.pt / <stage>-end.pt")
    p.add_argument("--untrained", action="store_true", help="the recipe's model after init, before training")
    p.add_argument("--pairs", type=int, default=6, help="pairs printed one by one")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    from pcr_tta.metrics import rotation_error, translation_error
    from pcr_tta.protocol import inlier_labels
    from pcr_tta.recipes import get_recipe
    from pcr_tta.training import _Data, _load_init, build_wrapper, load_trained, validate

    if args.checkpoint:
        wrapper, recipe = load_trained(args.checkpoint)
    else:
        if not args.untrained:
            p.error("--recipe needs --untrained (a trained model is read with --checkpoint)")
        recipe = get_recipe(args.recipe)
        wrapper = build_wrapper(recipe)
        if recipe.init:
            _load_init(wrapper, recipe)
        wrapper.eval()
    data = _Data(recipe.replace(domain={**recipe.domain.__dict__, "cache": False}), Path("."))
    model = wrapper.model
    print("pair | solver | K | inlier ratio | AUC | RE deg | TE m")
    for i in range(min(args.pairs, len(data.val))):
        pair = data.val[i]
        with torch.no_grad(), wrapper.norm_mode():
            res = model(pair.source, pair.target)
        gt = pair.T_target_source.to(res.source_points.dtype)
        labels = inlier_labels(res.source_points, res.target_points, res.correspondences, gt,
                               model.inlier_threshold) > 0.5
        T = res.transform.double()
        print(f"{i} | {res.extras.get('solver', '-')} | {labels.numel()} | {labels.double().mean():.3f} | "
              f"{auc(res.inlier_logits.detach(), labels):.3f} | {float(rotation_error(T, pair.T_target_source)):.1f} | "
              f"{float(translation_error(T, pair.T_target_source)):.2f}", flush=True)
    record = validate(wrapper, data.val, recipe.domain.thresholds, "cpu")
    print(f"validation recall {record['recall']:.4f} on {record['pairs']} pairs "
          f"(median RE {record['median_re_deg']:.2f} deg, TE {record['median_te_m']:.3f} m)")


if __name__ == "__main__":
    main()
