"""Register a real pair with the native DGR-style model, with and without test-time adaptation.

Usage::

    python examples/register_dgr.py [--pair PATH_TO_PAIR_DIR] [--voxel 0.05] [--out register_dgr.png]

``--pair`` is a pair folder (``source.*``, ``target.*`` and ``T_gt.npy``/``T_gt.txt``, see
:class:`pcr_tta.data.FolderPairs`); a missing or unreadable one is an error (one line, exit status 2). Without
``--pair`` the example uses ``../shared/data/pairs/3dmatch_redkitchen/bin1_to_bin0`` when that folder exists, else
a generated pair, and says which. Use ``--voxel 0.3`` for outdoor LiDAR. No pretrained DGR/FCGF weights ship with pcr-tta, so
this example uses FPFH descriptors (:class:`~pcr_tta.backbones.dgr.FPFHEncoder`) and first TRAINS the inlier
network briefly (< 30 s) on pairs generated from the target cloud by random rigid motions. Prints RE (degrees), TE
(metres) and wall time for plain registration and for TTA, and writes a before/after PNG (top-down view).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

import pcr_tta
from pcr_tta.backbones.dgr import DGRConfig, DGRInlierNet, DGRModel, FPFHEncoder
from pcr_tta.data.folder import FolderPairs
from pcr_tta.geometry import apply_transform, random_transform
from pcr_tta.io import PointCloudFormatError
from pcr_tta.metrics import rotation_error, translation_error
from pcr_tta.protocol import inlier_labels

DEFAULT_PAIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs" / "3dmatch_redkitchen" / "bin1_to_bin0"


class PairError(Exception):
    """The ``--pair`` folder cannot be used; the message is one line naming the folder and the problem."""


def read_pair(pair_dir: Path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]:
    """One pair folder -> ``(source (N, 3) float32, target (M, 3) float32, T_target_source (4, 4) float64, name)``.

    Raises:
        PairError: missing folder, no ``source.*``/``target.*``, several pairs, no ground truth, or a corrupt file.
    """
    try:
        pairs = FolderPairs(pair_dir)
        if len(pairs) != 1:
            raise PairError(f"--pair {pair_dir}: holds {len(pairs)} pair folders; pass one of them")
        pair = pairs[0]
    except (FileNotFoundError, PointCloudFormatError) as err:
        message = _one_line(err)
        if message.startswith(f"{pair_dir}: "):  # the reader names the folder already
            message = message[len(f"{pair_dir}: "):]
        raise PairError(f"--pair {pair_dir}: {message}") from err
    if pair.T_target_source is None:
        raise PairError(f"--pair {pair_dir}: no T_gt.npy or T_gt.txt (the example scores against the ground truth)")
    return pair.source, pair.target, pair.T_target_source, str(Path(pair_dir).resolve())


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


def load_pair(pair_dir: Path | None, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]:
    """``--pair`` if given (it must be a valid pair folder), else the shared 3DMatch pair if present, else generated.

    Returns ``(source (N, 3) float32, target (M, 3) float32, T_target_source (4, 4) float64, description)``.

    Raises:
        PairError: ``pair_dir`` is given but unusable (see :func:`read_pair`).
    """
    if pair_dir is not None:
        return read_pair(pair_dir)
    if DEFAULT_PAIR.is_dir():
        return read_pair(DEFAULT_PAIR)
    print(f"no --pair and no shared data at {DEFAULT_PAIR}: using a generated pair", file=sys.stderr)
    # Generated: a noisy box-like room corner, moved by a random motion.
    pts = []
    for axis in range(3):
        plane = torch.rand(6000, 3, generator=generator) * 3.0
        plane[:, axis] = 0.02 * torch.randn(6000, generator=generator)
        pts.append(plane)
    pts.append(torch.rand(3000, 3, generator=generator) * torch.tensor([0.5, 0.5, 1.0]) + 1.0)
    src = torch.cat(pts)
    T = random_transform(generator, max_angle_deg=30.0, max_translation=0.5, dtype=torch.float64)
    tgt = apply_transform(T.float(), src) + 0.005 * torch.randn(src.shape, generator=generator)
    return src, tgt, T, "generated room corner"


def report(name: str, result, T_gt: torch.Tensor, seconds: float) -> None:
    T = result.transform.detach().double()
    print(f"{name:>12}: RE {float(rotation_error(T, T_gt)):7.3f} deg   TE {float(translation_error(T, T_gt)):7.4f} m   "
          f"time {seconds:6.2f} s   solver {result.extras.get('solver', '?')}")


def save_png(path: Path, src: torch.Tensor, tgt: torch.Tensor, transforms: dict[str, torch.Tensor], title: str) -> None:
    """Top-down (x-y) scatter of the target and of the source moved by each transform."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = torch.Generator().manual_seed(0)
    s = src[torch.randperm(src.shape[0], generator=g)[:4000]]
    t = tgt[torch.randperm(tgt.shape[0], generator=g)[:4000]]
    fig, axes = plt.subplots(1, len(transforms), figsize=(5 * len(transforms), 5))
    for ax, (name, T) in zip(np.atleast_1d(axes), transforms.items()):
        moved = apply_transform(T.detach().float(), s)
        ax.scatter(t[:, 0], t[:, 1], s=0.5, c="tab:blue", label="target")
        ax.scatter(moved[:, 0], moved[:, 1], s=0.5, c="tab:orange", label="source (moved)")
        ax.set_title(name)
        ax.set_aspect("equal")
        ax.legend(loc="upper right", markerscale=10)
    fig.suptitle(title)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    print(f"wrote {path}")


def train_inlier_net(model: DGRModel, cloud: torch.Tensor, generator: torch.Generator, steps: int = 60) -> None:
    """Brief supervised training of the inlier net on pairs generated from ``cloud`` (features cached)."""
    print(f"training the inlier network on generated pairs (no pretrained weights; {steps} steps) ...")
    start = time.perf_counter()
    base = model.preprocess(cloud)
    cache = []
    with torch.no_grad():
        for _ in range(3):
            T = random_transform(generator, max_angle_deg=30.0, max_translation=0.5)
            keep = torch.rand(base.shape[0], generator=generator) < 0.8  # partial overlap
            src = base[keep]
            tgt = apply_transform(T, base) + 0.005 * torch.randn(base.shape, generator=generator)
            corr = model.match(model.encode(src), model.encode(tgt))
            corr = corr[torch.randperm(corr.shape[0], generator=generator)[:2500]]  # cheaper steps
            cache.append((src, tgt, corr, inlier_labels(src, tgt, corr, T, model.inlier_threshold)))
    opt = torch.optim.Adam(model.inlier_net.parameters(), lr=3e-3)
    model.train()
    step = 0
    while step < steps:  # a step budget, not a time budget, so the result is the same on every machine
        src, tgt, corr, labels = cache[step % len(cache)]
        logits = model.reject(src, tgt, corr)
        pos_weight = ((labels.numel() - labels.sum()) / labels.sum().clamp_min(1)).clamp(max=20)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels, pos_weight=pos_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
    model.eval()
    print(f"  {step} steps in {time.perf_counter() - start:.1f} s, last BCE {float(loss.detach()):.3f}")


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and np.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer > 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def output_png(text: str) -> Path:
    """argparse type: a ``.png`` path whose folder exists (checked before minutes of work, not after)."""
    path = Path(text)
    if path.suffix.lower() != ".png":
        raise argparse.ArgumentTypeError(f"must end in .png, got {text!r}")
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"folder {str(path.parent)!r} does not exist")
    return path


def fail(message: str) -> int:
    """Print a one-line error to stderr and return the exit status for a bad input."""
    print(f"error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", type=Path, default=None,
                        help="pair folder (source.*, target.*, T_gt.npy|txt); default: the shared 3DMatch pair")
    parser.add_argument("--voxel", type=positive_float, default=0.05, help="voxel size in metres (0.3 for LiDAR)")
    parser.add_argument("--out", type=output_png, default=Path("register_dgr.png"))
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
    config = DGRConfig(min_weight_sum=50.0, ransac_max_iteration=20_000)  # a 5 cm indoor pair has ~5k points
    with torch.random.fork_rng():  # deterministic initialisation without seeding the caller's global RNG
        torch.manual_seed(0)
        model = DGRModel(FPFHEncoder(args.voxel), DGRInlierNet(), voxel_size=args.voxel, config=config)
    train_inlier_net(model, tgt, g)

    t0 = time.perf_counter()
    with torch.no_grad():
        plain = model(src, tgt)
    report("no TTA", plain, T_gt, time.perf_counter() - t0)
    transforms = {"no TTA": plain.transform}

    try:
        from pcr_tta import TTAWrapper
    except ImportError as exc:
        print(f"TTA skipped: pcr_tta.TTAWrapper is not available in this installation ({exc})")
    else:
        wrapper = TTAWrapper(model, aux_tasks=["correspondence"], steps=5, lr=1e-3)
        t0 = time.perf_counter()
        adapted = wrapper(src, tgt)
        report("TTA", adapted, T_gt, time.perf_counter() - t0)
        transforms["TTA (5 steps)"] = adapted.transform
    transforms["ground truth"] = T_gt
    save_png(args.out, src, tgt, transforms, f"DGR-style registration: {what}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
