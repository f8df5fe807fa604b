"""How far can the real pairs be turned before a shipped model fails, and does rotation search bring them back?

    python experiments/rotation_robustness.py                       # 3DMatch with pointdsc-indoor, KITTI with
                                                                    # pointdsc-outdoor, turned about z
    python experiments/rotation_robustness.py --axis random --search-indoor group:I --datasets 3dmatch_redkitchen
    python experiments/rotation_robustness.py --validation 32 --methods plain --angles 0 15 22.5 30 45

Each real pair of ``../shared/data/pairs/<dataset>`` is registered with its source turned about its centroid by
each angle of ``--angles`` (both senses for 0 < angle < 180): about the source frame's z axis (``--axis z``: the
vertical for LiDAR, the optical axis for a camera frame such as 3DMatch's), its y axis (``--axis y``: the vertical of a
level camera, x right, y down), a vector of that frame (``--axis a,b,c``: e.g. a measured floor normal), or about
``--axes-per-angle`` random axes (``--axis random``, seeded). Methods: the shipped
model as it comes (``plain``), the same with :class:`pcr_tta.RotationSearch` (``--search-indoor`` /
``--search-outdoor``), and FPFH + RANSAC (1M iterations, seeded; rotation-invariant up to the sign of Open3D's unoriented normals, the
reference). One torch
thread. The ground truth follows the turn, so the pair is the same pair in another heading.

``--validation N`` replaces the real pairs by the first N *validation* pairs (seed 1) of each model's training
domain, each turned by one angle of alternating sense: how the search's K was chosen without looking at test pairs.

Prints a markdown table (successes / registrations per angle and method, with the domain's recall thresholds) and
writes a recall-against-angle plot to ``--png``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _provenance import ROOT, commit  # noqa: E402

from pcr_tta import pretrained, tune_malloc  # noqa: E402
from pcr_tta.data.folder import FolderPairs  # noqa: E402
from pcr_tta.data.synthetic import shift, valid_pairs  # noqa: E402
from pcr_tta.methods import build_method  # noqa: E402
from pcr_tta.rotation_search import _axis  # noqa: E402
from pcr_tta.metrics import PRESETS, registration_success  # noqa: E402
from pcr_tta.types import RegistrationPair  # noqa: E402

PAIRS = ROOT.parent / "shared" / "data" / "pairs"
VALIDATION_SEED = 1
#: dataset folder -> (shipped model, recall preset)
DATASETS = {"3dmatch_redkitchen": ("pointdsc-indoor", "indoor"), "kitti_seq00": ("pointdsc-outdoor", "outdoor")}


def turn(pair: RegistrationPair, axis: np.ndarray, angle_deg: float) -> RegistrationPair:
    """The pair with its source turned by ``angle_deg`` about ``axis`` through the source's centroid; the ground
    truth follows (``T' = T A⁻¹``)."""
    src = pair.source.double()
    c = src.mean(0)
    a = torch.as_tensor(axis, dtype=torch.float64)
    K = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dtype=torch.float64)
    th = math.radians(angle_deg)
    R = torch.eye(3, dtype=torch.float64) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)
    A = torch.eye(4, dtype=torch.float64)
    A[:3, :3], A[:3, 3] = R, c - R @ c
    T = pair.T_target_source.double() @ torch.linalg.inv(A)
    return RegistrationPair((src @ R.T + A[:3, 3]).float(), pair.target, T, dict(pair.meta))


def _axis_arg(text: str) -> np.ndarray | str:
    """``--axis``: ``"random"``, or the unit vector of ``x`` / ``y`` / ``z`` / ``a,b,c`` (parsed as
    :class:`pcr_tta.RotationSearch` parses its axes)."""
    if text == "random":
        return text
    try:
        return _axis(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: random, or {exc}") from None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=list(DATASETS))
    p.add_argument("--angles", nargs="+", type=float, default=[0, 30, 60, 90, 120, 150, 180])
    p.add_argument("--axis", type=_axis_arg, default="z",
                   help="x, y or z of the source's frame, a vector a,b,c in it, or random (default z)")
    p.add_argument("--axes-per-angle", type=int, default=2, help="random axes per angle and pair (--axis random)")
    p.add_argument("--model-indoor", default=DATASETS["3dmatch_redkitchen"][0], help="shipped model for 3DMatch")
    p.add_argument("--model-outdoor", default=DATASETS["kitti_seq00"][0], help="shipped model for KITTI")
    p.add_argument("--search-indoor", default="yaw:12", help="RotationSearch spec for the indoor model")
    p.add_argument("--search-outdoor", default="yaw:8", help="RotationSearch spec for the outdoor model")
    p.add_argument("--methods", nargs="+", choices=("plain", "search", "fpfh-ransac"),
                   default=["plain", "search", "fpfh-ransac"])
    p.add_argument("--validation", type=int, metavar="N",
                   help="turn the first N validation pairs (seed 1) of each model's domain instead of the real pairs")
    p.add_argument("--png", default=str(ROOT / "docs" / "results" / "rotation-real.png"))
    args = p.parse_args()
    if args.validation is None and not PAIRS.is_dir():
        raise SystemExit(f"{PAIRS} is not present: this experiment runs on the real sample pairs")
    tune_malloc()
    torch.set_num_threads(1)
    started, t_start = commit(), time.perf_counter()
    rng = np.random.default_rng(0)
    table: dict[str, dict[str, list[tuple[float, int, int]]]] = {}
    for dataset in args.datasets:
        preset = DATASETS[dataset][1]
        model = args.model_indoor if preset == "indoor" else args.model_outdoor
        spec = args.search_indoor if preset == "indoor" else args.search_outdoor
        methods = {}
        if "plain" in args.methods:
            methods["plain"] = pretrained(model, steps=0).register
        if "search" in args.methods:
            methods[f"search {spec}"] = pretrained(model, steps=0, rotation_search=spec).register
        if "fpfh-ransac" in args.methods:
            methods["fpfh-ransac"] = build_method("fpfh-ransac", preset=preset, seed=0)
        if args.validation is None:
            ds = FolderPairs(PAIRS / dataset)
            pairs = [ds[i] for i in range(len(ds))]
        else:
            domain = pretrained(model, steps=0).recipe.domain
            cfg = domain.config()
            if cfg.max_rotation_deg:  # a model trained on turned sources (pointdsc-*-yaw): turn unturned pairs here
                cfg = shift(cfg, max_rotation_deg=0.0)
            pairs, _ = valid_pairs(cfg, args.validation, VALIDATION_SEED)
            dataset = f"{domain.name} validation"
        rows: dict[str, list[tuple[float, int, int]]] = {m: [] for m in methods}
        seconds = {m: 0.0 for m in methods}
        for angle in args.angles:
            turned = []
            for i, pair in enumerate(pairs):
                if args.validation is not None:  # one turn per pair, the sense alternating
                    if isinstance(args.axis, str):  # random
                        axis_vec = rng.normal(size=3)
                        axis_vec /= np.linalg.norm(axis_vec)
                    else:
                        axis_vec = args.axis if i % 2 else -args.axis
                    turned.append(turn(pair, axis_vec, angle))
                elif not isinstance(args.axis, str):
                    signs = [1.0] if angle in (0.0, 180.0) else [1.0, -1.0]
                    turned += [turn(pair, s * args.axis, angle) for s in signs]
                else:
                    for _ in range(args.axes_per_angle):
                        v = rng.normal(size=3)
                        turned.append(turn(pair, v / np.linalg.norm(v), angle))
            for name, fn in methods.items():
                ok = 0
                for q in turned:
                    t0 = time.perf_counter()
                    T = fn(q.without_ground_truth()).transform.double()
                    seconds[name] += time.perf_counter() - t0
                    ok += bool(registration_success(T, q.T_target_source, PRESETS[preset]))
                rows[name].append((angle, ok, len(turned)))
                print(f"{dataset} {name:>16s} {angle:5g} deg: {ok}/{len(turned)}", file=sys.stderr, flush=True)
        table[f"{dataset} ({model})"] = rows
        per = {m: seconds[m] / sum(n for _, _, n in rows[m]) for m in methods}
        print(f"{dataset}: seconds per registration " + ", ".join(f"{m} {s:.2f}" for m, s in per.items()),
              file=sys.stderr)
    axis = (f"{args.axes_per_angle} random axes per pair" if isinstance(args.axis, str)
            else ",".join(f"{v:g}" for v in args.axis))
    axis = {"0,0,1": "z", "0,1,0": "y", "1,0,0": "x"}.get(axis, axis)
    print(f"`python experiments/rotation_robustness.py {' '.join(sys.argv[1:])}` at commit `{started}`, "
          f"axis {axis}, {time.perf_counter() - t_start:.0f} s in all\n")
    for key, rows in table.items():
        methods = list(rows)
        print(f"**{key}**\n\n| turned by | " + " | ".join(methods) + " |\n|---|" + "---|" * len(methods))
        for i, (angle, _, n) in enumerate(rows[methods[0]]):
            print(f"| {angle:g} deg | " + " | ".join(f"{rows[m][i][1]}/{n}" for m in methods) + " |")
        print()
    _plot(table, args.png, axis)
    print(f"wrote {args.png}", file=sys.stderr)


def _plot(table, path: str, axis: str) -> None:
    """Grouped bars per angle (lines of equal recall would hide each other), each labelled successes / turns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(table), figsize=(5.5 * len(table), 4), squeeze=False)
    for ax, (key, rows) in zip(axes[0], table.items()):
        width = 0.8 / len(rows)
        angles = [a for a, _, _ in next(iter(rows.values()))]
        for j, (name, pts) in enumerate(rows.items()):
            x = np.arange(len(pts)) + (j - (len(rows) - 1) / 2) * width
            bars = ax.bar(x, [100 * ok / n for _, ok, n in pts], width, label=name)
            ax.bar_label(bars, labels=[f"{ok}/{n}" for _, ok, n in pts], fontsize=7, padding=1)
        ax.set(title=key, xlabel=f"source turned by (deg; axis {axis})", ylabel="registration recall (%)",
               ylim=(0, 130), yticks=range(0, 101, 20), xticks=np.arange(len(angles)),
               xticklabels=[f"{a:g}" for a in angles])
        ax.grid(alpha=0.3, axis="y")
        ax.legend(loc="upper center", ncol=len(rows), fontsize=8)  # above the 100 % bars, not over them
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
