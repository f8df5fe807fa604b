"""Speed of the pure-PyTorch sparse convolution and of FCGF's ResUNetBN2C on it.

Usage::

    python benchmarks/bench_sparse_conv.py [--device cpu|cuda] [--threads N] [--repeat R] [--quick]

Prints two tables:

1. one 3x3x3 sparse convolution 32 -> 32 channels at ~20k voxels (forward, forward + backward), on several
   occupancy patterns, side by side with ``torch.nn.functional.conv3d`` on the dense bounding grid where that
   grid is small enough (<= ``--max-dense`` cells), and the dense / sparse time ratio;
2. kernel-map construction: 3-D maps of kernel 3 and 7 on a real fragment, and 6-D maps (kernel 3, 729
   offsets; stride 1 and the stride-2 down map) on DGR-style correspondence coordinates ``[src voxel | tgt voxel]``,
   with one 6-D sparse convolution 32 -> 32 channels on them;
3. the full ResUNetBN2C encoder (official widths, conv1 kernel 7) at 5k and 20k points: first call (voxelisation
   and kernel maps built), cached inference, cached forward + backward.

A real 3DMatch fragment from ``../shared/data`` is used when present, synthetic clouds otherwise.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pcr_tta.backbones.fcgf import FCGFConfig, FCGFEncoder
from pcr_tta.backbones.sparse import (
    CoordinateCache,
    SparseConv3d,
    SparseConvolution,
    SparseTensor,
    unique_coordinates,
)
from pcr_tta.data.preprocessing import voxel_downsample

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def best_of(fn, repeat: int, device: torch.device) -> float:
    """Minimum wall time in milliseconds over ``repeat`` calls (after one warm-up)."""
    fn()
    sync(device)
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return 1e3 * min(times)


def real_fragment() -> torch.Tensor | None:
    path = DATA / "pairs" / "3dmatch_redkitchen"
    files = sorted(path.glob("*/source.npy")) if path.is_dir() else []
    return torch.from_numpy(np.load(files[0])).float() if files else None


def occupancy_cases(gen: torch.Generator, n: int, fragment: torch.Tensor | None) -> list[tuple[str, torch.Tensor]]:
    cases = []
    side = 32
    flat = torch.randperm(side**3, generator=gen)[:n]
    grid = torch.stack([flat % side, (flat // side) % side, flat // side**2], 1)
    cases.append((f"random {n} of {side}^3 grid", grid))
    # A sphere shell: the surface-like occupancy of real scans.
    d = torch.randn(4 * n, 3, generator=gen)
    shell = torch.floor(d / d.norm(dim=1, keepdim=True) * 40.0).long()
    shell = unique_coordinates(shell)[0]
    cases.append(("sphere shell r=40 voxels", shell[torch.randperm(shell.shape[0], generator=gen)[:n]]))
    if fragment is not None:
        for voxel in (0.05, 0.025):
            c, _ = unique_coordinates(torch.floor(fragment / voxel).long())
            if c.shape[0] >= n:
                perm = torch.randperm(c.shape[0], generator=gen)[:n]
                cases.append((f"3DMatch fragment @{voxel * 100:g} cm, {n} random voxels", c[perm]))
                break
            cases.append((f"3DMatch fragment @{voxel * 100:g} cm (all voxels)", c))
    return cases


def bench_single_conv(args, device: torch.device) -> None:
    gen = torch.Generator().manual_seed(0)
    print(f"\n## One 3x3x3 sparse conv, {args.channels} -> {args.channels} channels ({device}, "
          f"{torch.get_num_threads()} threads, best of {args.repeat})\n")
    print("| occupancy | voxels | grid cells | pairs/voxel | maps ms | sparse fwd ms | sparse f+b ms | "
          "dense fwd ms | dense f+b ms | dense/sparse fwd | dense/sparse f+b |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    c = args.channels
    for name, coords in occupancy_cases(gen, args.voxels, real_fragment()):
        coords = (coords - coords.min(dim=0).values).to(device)
        n = coords.shape[0]
        extent = (coords.max(dim=0).values + 1).tolist()
        cells = int(np.prod(extent))
        feats = torch.randn(n, c, generator=gen).to(device).requires_grad_(True)
        conv = SparseConv3d(c, c, 3).to(device)

        start = time.perf_counter()
        cache = CoordinateCache(coords)
        kmap = cache.kernel_map(1, 3)
        kmap.neighbour_table()
        sync(device)
        maps_ms = 1e3 * (time.perf_counter() - start)
        x = SparseTensor.from_cache(feats, cache)

        def sparse_fwd():
            with torch.no_grad():
                conv(x)

        def sparse_fb():
            conv(x).feats.sum().backward()

        s_f = best_of(sparse_fwd, args.repeat, device)
        s_fb = best_of(sparse_fb, args.repeat, device)
        d_f = d_fb = float("nan")
        if cells <= args.max_dense:
            dense = torch.zeros(1, c, *extent, device=device)
            dense[0, :, coords[:, 0], coords[:, 1], coords[:, 2]] = feats.detach().T
            dense.requires_grad_(True)
            weight = torch.randn(c, c, 3, 3, 3, generator=gen).to(device).requires_grad_(True)

            def dense_fwd():
                with torch.no_grad():
                    F.conv3d(dense, weight, padding=1)

            def dense_fb():
                F.conv3d(dense, weight, padding=1).sum().backward()

            d_f = best_of(dense_fwd, args.repeat, device)
            d_fb = best_of(dense_fb, args.repeat, device)
        fmt = lambda v: "-" if v != v else f"{v:.1f}"  # noqa: E731
        ratio = lambda a, b: "-" if a != a else f"{a / b:.2f}x"  # noqa: E731
        print(f"| {name} | {n} | {cells} ({'x'.join(map(str, extent))}) | {kmap.num_pairs / n:.1f} | "
              f"{maps_ms:.1f} | {s_f:.1f} | {s_fb:.1f} | {fmt(d_f)} | {fmt(d_fb)} | {ratio(d_f, s_f)} | "
              f"{ratio(d_fb, s_fb)} |")


def correspondence_coords(n: int, gen: torch.Generator, fragment: torch.Tensor | None, voxel: float) -> torch.Tensor:
    """DGR's 6-D inlier-network input: ``[floor(src / v) | floor(tgt / v)]`` of ``n`` one-way matches, 30% of them
    true (target = source under a small motion), the rest random target voxels."""
    src = encoder_points(n, gen, fragment, voxel)[2]
    n = src.shape[0]
    c_src = torch.floor(src / voxel).long()
    moved = src + torch.tensor([0.05, -0.02, 0.03])
    c_tgt = torch.floor(moved / voxel).long()
    wrong = torch.rand(n, generator=gen) > 0.3
    c_tgt[wrong] = c_tgt[torch.randperm(n, generator=gen)[: int(wrong.sum())]]
    return unique_coordinates(torch.cat([c_src, c_tgt], dim=1))[0]


def bench_maps(args, device: torch.device) -> None:
    gen = torch.Generator().manual_seed(2)
    fragment = real_fragment()
    print(f"\n## Kernel maps ({device}, {torch.get_num_threads()} threads, best of {args.repeat})\n")
    print("| coordinates | sites | kernel | offsets | map | pairs/site | build ms | conv 32->32 fwd ms | f+b ms |")
    print("|---|---|---|---|---|---|---|---|---|")
    cases = []
    for n in args.map_points:
        name, voxel, pts = encoder_points(n, gen, fragment, args.voxel)
        coords = unique_coordinates(torch.floor(pts / voxel).long())[0].to(device)
        cases += [(f"3-D {name}", coords, 3, 3), (f"3-D {name}", coords, 7, 3)]
        cases.append(("6-D correspondences", correspondence_coords(n, gen, fragment, args.voxel).to(device), 3, 6))
    for name, coords, k, dim in cases:
        for kind in ("stride 1", "down 1->2") if dim == 6 else ("stride 1",):

            def build():
                cache = CoordinateCache(coords)
                return cache.kernel_map(1, k) if kind == "stride 1" else cache.down_map(1, k)

            build_ms = best_of(build, args.repeat, device)
            kmap = build()
            conv_f = conv_fb = float("nan")
            if dim == 6 and kind == "stride 1":
                cache = CoordinateCache(coords)
                cache.kernel_map(1, k)
                conv = SparseConvolution(32, 32, k, dimension=dim).to(device)
                x = SparseTensor.from_cache(
                    torch.randn(coords.shape[0], 32, generator=gen).to(device).requires_grad_(True), cache)

                def fwd():
                    with torch.no_grad():
                        conv(x)

                def fb():
                    conv(x).feats.sum().backward()

                conv_f, conv_fb = best_of(fwd, args.repeat, device), best_of(fb, args.repeat, device)
            fmt = lambda v: "-" if v != v else f"{v:.1f}"  # noqa: E731
            print(f"| {name} | {coords.shape[0]} | {k} | {k ** dim} | {kind} | {kmap.num_pairs / kmap.n_out:.1f} | "
                  f"{build_ms:.1f} | {fmt(conv_f)} | {fmt(conv_fb)} |")


def encoder_points(
    n: int, gen: torch.Generator, fragment: torch.Tensor | None, voxel: float
) -> tuple[str, float, torch.Tensor]:
    """``n`` voxel-downsampled points (one per voxel, as a model's preprocess() leaves them) and the voxel size."""
    if fragment is not None:
        for v in (voxel, 0.8 * voxel, 0.6 * voxel):
            down = voxel_downsample(fragment, v)
            if down.shape[0] >= n:
                return f"3DMatch fragment @{v * 100:g} cm", v, down[torch.randperm(down.shape[0], generator=gen)[:n]]
    pts = torch.rand(4 * n, 3, generator=gen) * torch.tensor([3.0, 3.0, 0.1])
    down = voxel_downsample(pts, voxel)
    return "synthetic 3x3x0.1 m slab", voxel, down[torch.randperm(down.shape[0], generator=gen)[:n]]


def bench_encoder(args, device: torch.device) -> None:
    gen = torch.Generator().manual_seed(1)
    fragment = real_fragment()
    print(f"\n## ResUNetBN2C encoder (official widths, conv1 kernel 7, 32-dim out; {device}, "
          f"{torch.get_num_threads()} threads, best of {args.repeat})\n")
    print("| cloud | points | first call ms (maps + fwd) | cached inference ms | cached train fwd+bwd ms |")
    print("|---|---|---|---|---|")
    for n in args.encoder_points:
        name, voxel, pts = encoder_points(n, gen, fragment, args.voxel)
        pts = pts.to(device)
        enc = FCGFEncoder(FCGFConfig(voxel_size=voxel)).to(device)
        enc.eval()
        start = time.perf_counter()
        with torch.no_grad():
            enc(pts)
        sync(device)
        first = 1e3 * (time.perf_counter() - start)

        def infer():
            with torch.no_grad():
                enc(pts)

        inf = best_of(infer, args.repeat, device)
        enc.train()

        def train():
            enc(pts).pow(2).sum().backward()

        tr = best_of(train, args.repeat, device)
        print(f"| {name} | {pts.shape[0]} | {first:.0f} | {inf:.0f} | {tr:.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--voxels", type=int, default=20000)
    parser.add_argument("--channels", type=int, default=32)
    parser.add_argument("--voxel", type=float, default=0.025, help="encoder voxel size, metres")
    parser.add_argument("--encoder-points", type=int, nargs="+", default=[5000, 20000])
    parser.add_argument("--map-points", type=int, nargs="+", default=[5000, 12800])
    parser.add_argument("--max-dense", type=int, default=600_000, help="largest dense grid (cells) to run conv3d on")
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        args.voxels, args.encoder_points, args.repeat, args.max_dense = 2000, [1000], 1, 50_000
        args.map_points = [1000]
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))
    bench_single_conv(args, device)
    bench_maps(args, device)
    bench_encoder(args, device)


if __name__ == "__main__":
    main()
