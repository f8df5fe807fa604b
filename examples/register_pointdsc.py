"""Register one pair with the native PointDSC, with and without test-time adaptation (Point-TTA).

Usage::

    python examples/register_pointdsc.py [--pair DIR] [--generated] [--max-points 3000] [--voxel V]
        [--max-correspondences 1000] [--train-steps 250] [--out pointdsc_pair.png]

``--pair`` is a pair folder (``source.*``, ``target.*``, ``T_gt.npy``/``T_gt.txt``, see
:class:`pcr_tta.data.FolderPairs`); a missing or unreadable one is an error (one line, exit status 2). Without it
the pair is ``../shared/data/pairs/pcl_bunny_bun4_bun0/bun4_to_bun0`` when that folder exists, otherwise (or with
``--generated``) a generated one: a random smooth surface, partially overlapping copies, sensor noise and a random
rigid motion.

Real scans are large (a full-resolution 3DMatch fragment has ~300k points; the toy descriptor and PointDSC are
O(N²) in memory), so each cloud is voxelised to at most ``--max-points`` points (the voxel is chosen for it unless
``--voxel`` is given; a random subset caps what remains) and PointDSC sees at most ``--max-correspondences``
correspondences. Small clouds (both within ``--max-points``) are used as they are.

The shipped FCGF + PointDSC models (``pcr_tta.pretrained``) need FCGF's voxel grid; this example shows the
protocol with a toy descriptor on any pair, so the script first trains PointDSC briefly (a step budget) on pairs cut
from the target cloud by random rigid motions, and says so (the source cloud and the ground truth are not used). The descriptor is a toy rotation-invariant encoder (an MLP over
sorted distances to the nearest neighbours) standing in for FCGF; with FCGF weights use
``PointDSCAdapter.from_checkpoint(path, encoder=FCGFEncoder(...))`` instead. Expect modest accuracy on real scans
with this toy descriptor: the point of the example is the API and the timing, not the benchmark number.

Prints rotation/translation error and time for plain registration and for registration after adaptation, and
writes a PNG (top view) of the input pair and both registrations.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torch import nn

import pcr_tta
from pcr_tta.backbones.pointdsc import PointDSC, PointDSCModel
from pcr_tta.data.preprocessing import voxel_downsample
from pcr_tta.geometry import apply_transform, random_transform
from pcr_tta.metrics import rotation_error, translation_error

# Pair reading and argument checks shared with the other examples (this script's folder is on sys.path when run).
from register_dgr import PairError, fail, output_png, positive_float, positive_int, read_pair

REPO = Path(__file__).resolve().parents[1]
PAIRS = REPO / ".." / "shared" / "data" / "pairs"
DEFAULT_PAIR = PAIRS / "pcl_bunny_bun4_bun0" / "bun4_to_bun0"
#: Rows of the N x N distance matrix the toy descriptor computes at a time (bounded memory for any N).
_CHUNK = 2048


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
        d = torch.cat([
            torch.cdist(rows, points).topk(k + 1, largest=False).values[:, 1:]
            for rows in points.split(_CHUNK)
        ]) / self.scale
        d = nn.functional.pad(d, (0, self.k - k))
        return nn.functional.normalize(self.mlp(d), dim=1)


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


def median_spacing(points: torch.Tensor, g: torch.Generator, sample: int = 2000) -> float:
    """Median nearest-neighbour distance of a random subset (a file's first rows can be one scan line)."""
    if points.shape[0] > sample:
        points = points[torch.randperm(points.shape[0], generator=g)[:sample]]
    d = torch.cdist(points, points)
    d.fill_diagonal_(float("inf"))
    return float(d.min(dim=1).values.median())


def fit_voxel(src: torch.Tensor, tgt: torch.Tensor, max_points: int, start: float) -> float:
    """The voxel (metres, from ``start`` up) at which both clouds keep at most ``max_points`` points."""
    voxel = start
    for _ in range(60):
        n = max(voxel_downsample(src, voxel).shape[0], voxel_downsample(tgt, voxel).shape[0])
        if n <= max_points:
            return voxel
        # A surface keeps ~area / voxel² points: jump by the square root of the excess, at least 5 %.
        voxel *= max(1.05, (n / max_points) ** 0.5)
    raise ValueError(f"no voxel from {start:.3g} m up brings the clouds to {max_points} points")


def prepare_clouds(
    src: torch.Tensor, tgt: torch.Tensor, max_points: int, voxel: float | None, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, float | None]:
    """Voxelise (and if needed randomly subsample) both ``(N, 3)`` clouds to at most ``max_points`` points each.

    Returns the clouds and the voxel used (``None``: both clouds were small enough and are unchanged).
    """
    if voxel is None:
        if max(src.shape[0], tgt.shape[0]) <= max_points:
            return src, tgt, None
        voxel = fit_voxel(src, tgt, max_points, start=median_spacing(src, g))
    out = []
    for cloud in (voxel_downsample(src, voxel), voxel_downsample(tgt, voxel)):
        if cloud.shape[0] > max_points:  # only with an explicit --voxel
            cloud = cloud[torch.randperm(cloud.shape[0], generator=g)[:max_points].sort().values]
        out.append(cloud)
    return out[0], out[1], voxel


def build_model(scale: float, voxel: float | None, max_correspondences: int, g: torch.Generator) -> PointDSCModel:
    thr = 2.0 * scale  # inlier threshold, sigma_d, NMS radius and refinement τ scale with the point spacing
    pointdsc = PointDSC(num_layers=6, inlier_threshold=thr, sigma_d=thr, nms_radius=thr, refine_threshold=thr,
                        generator=g)
    # Clouds already on the voxel grid pass the model's own voxelisation unchanged (same grid, one point per voxel).
    return PointDSCModel(SortedDistanceEncoder(scale, generator=g), pointdsc,
                         voxel_size=voxel if voxel is not None else scale / 4,
                         max_correspondences=max_correspondences)


def patch_pair(cloud: torch.Tensor, g: torch.Generator, scale: float, patch: int = 800):
    """A training pair cut from ``cloud``: a patch of its ``patch`` points nearest a random one (the density of
    the real input, unlike a random subset), two 85 % subsets of it, one moved by a random motion, both noisy."""
    n = cloud.shape[0]
    k = min(patch, n)
    centre = cloud[torch.randint(n, (1,), generator=g)]
    piece = cloud[torch.cdist(centre, cloud)[0].topk(k, largest=False).indices]
    extent = float((piece.max(0).values - piece.min(0).values).max())
    keep_s = torch.randperm(k, generator=g)[: int(0.85 * k)]
    keep_t = torch.randperm(k, generator=g)[: int(0.85 * k)]
    T = random_transform(g, max_translation=extent, dtype=torch.float64)
    src = piece[keep_s] + 0.1 * scale * torch.randn(len(keep_s), 3, generator=g)
    tgt = apply_transform(T.float(), piece[keep_t]) + 0.1 * scale * torch.randn(len(keep_t), 3, generator=g)
    return src, tgt, T


def train(model: PointDSCModel, steps: int, cloud: torch.Tensor, scale: float, g: torch.Generator) -> int:
    """Supervised PointDSC steps on pairs cut from ``cloud`` (the input's target: in-distribution geometry)."""
    opt = torch.optim.Adam(model.pointdsc.parameters(), lr=1e-3, weight_decay=1e-6)
    model.train()
    # A step budget (not a time budget) keeps the result the same on every machine.
    for _ in range(steps):
        src, tgt, T = patch_pair(cloud, g, scale)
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

    g = torch.Generator().manual_seed(0)
    src = src[torch.randperm(src.shape[0], generator=g)[:4000]]  # a scatter of 300k points says no more
    tgt = tgt[torch.randperm(tgt.shape[0], generator=g)[:4000]]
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


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def at_least_three(text: str) -> int:
    """argparse type: an integer >= 3 (a rigid fit needs three points)."""
    value = positive_int(text)
    if value < 3:
        raise argparse.ArgumentTypeError(f"must be >= 3, got {text!r}")
    return value


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pair", type=Path, default=None,
                        help="pair folder (source.*, target.*, T_gt.npy|txt); default: the shared PCL bunny pair")
    parser.add_argument("--generated", action="store_true", help="use a generated pair (not with --pair)")
    parser.add_argument("--max-points", type=at_least_three, default=3000,
                        help="points per cloud after voxelisation (default 3000)")
    parser.add_argument("--voxel", type=positive_float, default=None,
                        help="voxel size in metres (default: the smallest that keeps --max-points)")
    parser.add_argument("--max-correspondences", type=at_least_three, default=1000,
                        help="cap on the correspondences PointDSC sees (O(K²) memory; default 1000)")
    parser.add_argument("--train-steps", type=non_negative_int, default=250, help="supervised steps before registering")
    parser.add_argument("--steps", type=positive_int, default=5, help="TTA steps")
    parser.add_argument("--lr", type=positive_float, default=1e-4, help="TTA step size")
    parser.add_argument("--norm", choices=["frozen", "batch"], default="frozen",
                        help="BatchNorm statistics at test time: running averages (the wrapper's default) or the "
                             "pair's own (what a model trained one pair per step saw; see docs/results.md)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch CPU threads (default 1: small tensors, and busy machines oversubscribe)")
    parser.add_argument("--out", type=output_png, default=Path("pointdsc_pair.png"))
    args = parser.parse_args(argv)
    if args.generated and args.pair is not None:
        parser.error("--generated and --pair exclude each other")
    return args


def load_input(args: argparse.Namespace, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]:
    """The pair to register: ``--pair`` (must be valid), else the shared bunny pair if present, else generated."""
    if args.pair is not None:
        return read_pair(args.pair)
    if not args.generated and DEFAULT_PAIR.is_dir():
        return read_pair(DEFAULT_PAIR)
    src, tgt, T_gt = generated_pair(g)
    return src, tgt, T_gt, "generated smooth surface"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    pcr_tta.tune_malloc()  # faster CPU inference, same results (pcr_tta.runtime)
    g = torch.Generator().manual_seed(args.seed)
    try:
        src, tgt, T_gt, name = load_input(args, g)
    except PairError as err:
        return fail(str(err))
    raw = (src.shape[0], tgt.shape[0])
    src, tgt, voxel = prepare_clouds(src, tgt, args.max_points, args.voxel, g)
    size = float((src.max(0).values - src.min(0).values).max())
    scale = voxel if voxel is not None else median_spacing(src, g)
    kept = "as they are" if voxel is None else f"voxelised at {100 * voxel:.1f} cm to {src.shape[0]} / {tgt.shape[0]}"
    print(f"pair: {name}  ({raw[0]} / {raw[1]} points, {kept}; {100 * size:.1f} cm across, "
          f"spacing {1000 * scale:.1f} mm)")

    model = build_model(scale, voxel, args.max_correspondences, g)
    print(f"toy descriptor: training PointDSC for {args.train_steps} steps on pairs cut from the target "
          "cloud by random motions ...")
    t_train = time.perf_counter()
    steps = train(model, args.train_steps, tgt, scale, g)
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
        wrapper = TTAWrapper(model, aux_tasks=["correspondence"], steps=args.steps, lr=args.lr, seed=args.seed,
                             norm=args.norm)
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
