"""PointDSC's non-local attention, before and after the in-place rewrite, side by side in one run.

    python benchmarks/bench_nonlocal.py                                   # pointdsc-outdoor-aux, 8 pairs, 2 threads
    python benchmarks/bench_nonlocal.py --model pointdsc-indoor --pairs 8 --threads 1

The previous ``NonLocalBlock.forward`` (kept below as the reference: logits scaled after the N x N product, β
multiplied out of place, einsum) against the library's (1/sqrt(C) on Q, β in place, matmul). Two measurements:
one block on random ``(1, C, K)`` features (K = 2000, C = 64, the shipped heads' size), median of 15 calls each,
interleaved; and a shipped model's whole plain inference on held-out test pairs (seed 2), the two block
implementations alternating pair by pair, with the transforms compared (they must agree). Prints seconds and the
new / old ratio. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch


def reference_forward(self, feat: torch.Tensor, attention: torch.Tensor) -> torch.Tensor:
    """The block as it was before the rewrite (same arithmetic up to rounding)."""
    bs, n = feat.shape[0], feat.shape[-1]
    c = self.num_channels // self.head
    Q = self.projection_q(feat).view(bs, self.head, c, n)
    K = self.projection_k(feat).view(bs, self.head, c, n)
    V = self.projection_v(feat).view(bs, self.head, c, n)
    logits = torch.einsum("bhco,bhci->bhoi", Q, K) / c**0.5
    weight = torch.softmax(attention[:, None, :, :] * logits, dim=-1)
    message = torch.einsum("bhoi,bhci->bhco", weight, V).reshape(bs, -1, n)
    return feat + self.fc_message(message)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="pointdsc-outdoor-aux")
    p.add_argument("--pairs", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    from pcr_tta import pretrained
    from pcr_tta.backbones import pointdsc as P
    from pcr_tta.data.synthetic import SyntheticPairs

    library_forward = P.NonLocalBlock.forward
    gen = torch.Generator().manual_seed(0)
    block = P.NonLocalBlock(64).eval()
    feat, att = torch.randn(1, 64, 2000, generator=gen), torch.rand(1, 2000, 2000, generator=gen)
    old_t, new_t = [], []
    with torch.no_grad():
        assert torch.allclose(reference_forward(block, feat, att), library_forward(block, feat, att), atol=1e-5)
        for _ in range(15):
            t = time.perf_counter(); reference_forward(block, feat, att); old_t.append(time.perf_counter() - t)
            t = time.perf_counter(); library_forward(block, feat, att); new_t.append(time.perf_counter() - t)
    o, n = statistics.median(old_t), statistics.median(new_t)
    print(f"one block, K=2000, C=64, {args.threads} thread(s): before {o * 1e3:.1f} ms, now {n * 1e3:.1f} ms "
          f"({n / o:.2f}x)")

    model = pretrained(args.model)
    pairs = SyntheticPairs(model.recipe.domain.config(), args.pairs, seed=2)
    items = [pairs[i] for i in range(args.pairs)]
    model.register(items[0].source, items[0].target)  # warm-up
    old_t, new_t = [], []
    try:
        for pair in items:
            P.NonLocalBlock.forward = reference_forward
            t = time.perf_counter(); a = model.register(pair.source, pair.target).transform
            old_t.append(time.perf_counter() - t)
            P.NonLocalBlock.forward = library_forward
            t = time.perf_counter(); b = model.register(pair.source, pair.target).transform
            new_t.append(time.perf_counter() - t)
            assert torch.allclose(a, b, atol=1e-4), "the two implementations registered a pair differently"
    finally:
        P.NonLocalBlock.forward = library_forward
    o, n = statistics.mean(old_t), statistics.mean(new_t)
    print(f"{args.model} plain inference, {args.pairs} held-out pairs, {args.threads} thread(s): before {o:.3f} s, "
          f"now {n:.3f} s per pair ({n / o:.2f}x); same transforms")


if __name__ == "__main__":
    main()
