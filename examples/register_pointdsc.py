"""Register one pair with the native PointDSC, with and without test-time adaptation (Point-TTA).

Usage::

    python examples/register_pointdsc.py [--pair DIR] [--generated] [--train-steps 250] [--out pointdsc_pair.png]

The pair comes from ``../shared/data/pairs/pcl_bunny_bun4_bun0`` when that folder exists (``--pair`` picks another
``pairs/<source>/<pair>`` folder with source.npy / target.npy / T_gt.npy), otherwise a generated one: a random
smooth surface, partially overlapping copies, sensor noise and a random rigid motion.

No pretrained weights ship with pcr-tta, so the script first trains PointDSC for a few seconds on generated pairs
at the scale of the chosen pair and says so. The descriptor is a toy rotation-invariant encoder (an MLP over
sorted distances to the nearest neighbours) standing in for FCGF; with FCGF weights use
``PointDSCAdapter.from_checkpoint(path, encoder=FCGFEncoder(...))`` instead. Expect modest accuracy on real scans
with this toy descriptor: the point of the example is the API and the timing, not the benchmark number.

Prints rotation/translation error and time for plain registration and for registration after adaptation, and
writes a PNG (top view) of the input pair and both registrations.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pcr_tta.backbones.pointdsc import PointDSC, PointDSCModel
from pcr_tta.geometry import apply_transform, random_transform
from pcr_tta.metrics import rotation_error, translation_error

REPO = Path(__file__).resolve().parents[1]
PAIRS = REPO / ".." / "shared" / "data" / "pairs"
DEFAULT_PAIR = PAIRS / "pcl_bunny_bun4_bun0" / "bun4_to_bun0"


class SortedDistanceEncoder(nn.Module):
    """Rigid-motion-invariant toy descriptor: MLP over the sorted distances to the ``k`` nearest neighbours."""

    def __init__(self, scale: float, k: int = 10, out_channels: int = 32, generator: torch.Generator | None = None):
        super().__init__()
        self.k, self.scale, self.out_channels = k, scale, out_channels
        self.mlp = nn.Sequential(nn.Linear(k, 64), nn.ReLU(), nn.Linear(64, out_channels))
        with torch.no_grad():
            for p in self.mlp.parameters():
                p.copy_(torch.randn(p.shape, generator=generator) / p.shape[-1] ** 0.5)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        k = min(self.k, points.shape[0] - 1)
        d = torch.cdist(points, points).topk(k + 1, largest=False).values[:, 1:] / self.scale
        d = nn.functional.pad(d, (0, self.k - k))
        return nn.functional.normalize(self.mlp(d), dim=1)


def load_pair(folder: Path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]:
    src = torch.from_numpy(np.load(folder / "source.npy")).float()
    tgt = torch.from_numpy(np.load(folder / "target.npy")).float()
    T = torch.from_numpy(np.load(folder / "T_gt.npy")).double()
    return src, tgt, T, f"{folder.parent.name}/{folder.name}"


def generated_pair(g: torch.Generator, n: int = 600, size: float = 0.15, spacing: float | None = None):
    """A random smooth height field ``size`` metres across; the target is a moved, partial, noisy copy."""
    xy = (torch.rand(n, 2, generator=g) - 0.5) * size
    freq = torch.randn(4, 2, generator=g) * 2.0 / size
    phase = torch.rand(4, generator=g) * 6.28
    z = 0.15 * size * torch.sin(xy @ freq.T + phase).sum(dim=1, keepdim=True)
    cloud = torch.cat([xy, z], dim=1)
    spacing = spacing if spacing is not None else size / n**0.5
    keep_s = torch.randperm(n, generator=g)[: int(0.85 * n)]
    keep_t = torch.randperm(n, generator=g)[: int(0.85 * n)]
    T = random_transform(g, max_translation=size, dtype=torch.float64)
    src = cloud[keep_s] + 0.1 * spacing * torch.randn(len(keep_s), 3, generator=g)
    tgt = apply_transform(T.float(), cloud[keep_t]) + 0.1 * spacing * torch.randn(len(keep_t), 3, generator=g)
    return src, tgt, T


def median_spacing(points: torch.Tensor) -> float:
    d = torch.cdist(points, points)
    d.fill_diagonal_(float("inf"))
    return float(d.min(dim=1).values.median())


def build_model(scale: float, g: torch.Generator) -> PointDSCModel:
    thr = 2.0 * scale  # inlier threshold, sigma_d and NMS radius scale with the point spacing
    pointdsc = PointDSC(num_layers=6, inlier_threshold=thr, sigma_d=thr, nms_radius=thr, generator=g)
    return PointDSCModel(SortedDistanceEncoder(scale, generator=g), pointdsc, voxel_size=scale / 4,
                         max_correspondences=2000)


def train(model: PointDSCModel, steps: int, size: float, scale: float, g: torch.Generator) -> int:
    opt = torch.optim.Adam(model.pointdsc.parameters(), lr=1e-3, weight_decay=1e-6)
    model.train()
    # A step budget (not a time budget) keeps the result the same on every machine.
    for _ in range(steps):
        src, tgt, T = generated_pair(g, size=size, spacing=scale)
        result = model(src, tgt)
        loss = model.primary_loss(src, tgt, result, T)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return steps


def report(name: str, result, T_gt: torch.Tensor, seconds: float) -> None:
    re = rotation_error(result.transform.detach(), T_gt).item()
    te = translation_error(result.transform.detach(), T_gt).item()
    print(f"  {name:<18} RE {re:7.2f} deg   TE {100 * te:7.2f} cm   time {seconds:6.2f} s   "
          f"correspondences {result.correspondences.shape[0]}")


def plot(path: Path, src: torch.Tensor, tgt: torch.Tensor, transforms: dict[str, torch.Tensor]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(5 * len(transforms), 5))
    for i, (title, T) in enumerate(transforms.items(), start=1):
        ax = fig.add_subplot(1, len(transforms), i, projection="3d")
        moved = apply_transform(T.to(src.dtype), src).numpy()
        t = tgt.numpy()
        ax.scatter(t[:, 0], t[:, 1], t[:, 2], s=2, c="tab:blue", label="target")
        ax.scatter(moved[:, 0], moved[:, 1], moved[:, 2], s=2, c="tab:orange", label="source")
        ax.view_init(elev=90, azim=-90)  # top view
        ax.set_title(title, y=0.95)
        ax.set_axis_off()
    fig.axes[0].legend(loc="lower left")
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.02, top=0.93, wspace=0.02)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pair", type=Path, default=None, help="pairs/<source>/<pair> folder")
    parser.add_argument("--generated", action="store_true", help="use a generated pair even if shared data exists")
    parser.add_argument("--train-steps", type=int, default=250, help="training steps on generated pairs")
    parser.add_argument("--steps", type=int, default=5, help="TTA steps")
    parser.add_argument("--lr", type=float, default=1e-4, help="TTA step size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("pointdsc_pair.png"))
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    g = torch.Generator().manual_seed(args.seed)

    folder = args.pair if args.pair is not None else DEFAULT_PAIR
    if not args.generated and (folder / "source.npy").is_file():
        src, tgt, T_gt, name = load_pair(folder)
    else:
        if args.pair is not None and not args.generated:
            print(f"no pair at {folder}; using a generated pair", file=sys.stderr)
        src, tgt, T_gt = generated_pair(g)
        name = "generated smooth surface"
    size = float((src.max(0).values - src.min(0).values).max())
    scale = median_spacing(src[:2000])
    print(f"pair: {name}  ({src.shape[0]} / {tgt.shape[0]} points, {100 * size:.1f} cm across, "
          f"spacing {1000 * scale:.1f} mm)")

    model = build_model(scale, g)
    print(f"no pretrained weights: training PointDSC on generated pairs for {args.train_steps} steps ...")
    t_train = time.perf_counter()
    steps = train(model, args.train_steps, size, scale, g)
    print(f"  {steps} training steps in {time.perf_counter() - t_train:.1f} s")

    try:
        from pcr_tta import TTAWrapper
    except ImportError as err:
        print(f"pcr_tta.TTAWrapper is not available ({err}); registering without adaptation only")
        TTAWrapper = None

    print("results (RE/TE against the ground truth):")
    transforms = {"input (identity)": torch.eye(4, dtype=torch.float64)}
    t0 = time.perf_counter()
    if TTAWrapper is None:
        with torch.no_grad():
            base = model(src, tgt)
    else:
        wrapper = TTAWrapper(model, aux_tasks=["correspondence"], steps=args.steps, lr=args.lr, seed=args.seed)
        base = wrapper.register(src, tgt)
    report("without TTA", base, T_gt, time.perf_counter() - t0)
    transforms["PointDSC"] = base.transform.detach().double()
    if TTAWrapper is not None:
        t0 = time.perf_counter()
        adapted = wrapper(src, tgt)
        report(f"with TTA ({args.steps} steps)", adapted, T_gt, time.perf_counter() - t0)
        transforms["PointDSC + TTA"] = adapted.transform.detach().double()
    plot(args.out, src, tgt, transforms)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
