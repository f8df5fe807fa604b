"""N-dimensional sparse convolution against a slow reference written from MinkowskiEngine's definitions.

The reference works in MinkowskiEngine's own coordinate convention (a tensor at stride ``t`` holds coordinates that
are multiples of ``t``), keeps sites in a Python dict and loops over kernel offsets explicitly:

* kernel index ``i`` decodes first axis fastest, offset ``a - (k - 1) / 2`` per axis (``kernel_region``);
* a convolution from tensor stride ``t`` reads input ``u + d * t`` for output ``u`` (the kernel region is scaled by
  the input tensor stride); a strided one outputs ``floor(c / (t s)) * (t s)``;
* a transposed convolution from ``T`` back to ``T / s`` is the strided map from ``T / s`` to ``T`` with input and
  output swapped: ``out[v] += in[u] @ W[i]`` whenever ``v = u + d_i * T / s``.

The library represents the same sets scaled by ``1 / t``; the tests compare through that scaling, so any axis-order,
stride or transposition mistake changes the numbers.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from pcr_tta.backbones.sparse import (
    CoordinateCache,
    SparseConvolution,
    SparseConvolutionTranspose,
    SparseTensor,
    kernel_offsets,
    sparse_conv,
    unique_coordinates,
)


def offset_of(index: int, k: int, dim: int) -> tuple[int, ...]:
    """MinkowskiEngine's hyper-cube offset of flat kernel index ``index`` (first axis fastest)."""
    out = []
    for _ in range(dim):
        out.append(index % k - k // 2)
        index //= k
    return tuple(out)


def floor_to(c: tuple[int, ...], s: int) -> tuple[int, ...]:
    return tuple((x // s) * s for x in c)


def ref_conv(sites, feats, kernel, k, t_in, out_sites):
    """Reference ``out[u] = sum_i feats[u + d_i * t_in] @ kernel[i]`` over dict ``sites`` -> row."""
    dim = len(next(iter(sites)))
    out = torch.zeros(len(out_sites), kernel.shape[2], dtype=feats.dtype)
    for row, u in enumerate(out_sites):
        for i in range(k**dim):
            d = offset_of(i, k, dim)
            v = tuple(a + b * t_in for a, b in zip(u, d))
            if v in sites:
                out[row] += feats[sites[v]] @ kernel[i]
    return out


def ref_conv_transpose(coarse_sites, feats, kernel, k, t_fine, fine_list):
    """Reference transposed convolution onto ``fine_list`` (ME coordinates at stride ``t_fine``)."""
    dim = len(fine_list[0])
    fine = {c: r for r, c in enumerate(fine_list)}
    out = torch.zeros(len(fine_list), kernel.shape[2], dtype=feats.dtype)
    for u, row in coarse_sites.items():
        for i in range(k**dim):
            d = offset_of(i, k, dim)
            v = tuple(a + b * t_fine for a, b in zip(u, d))
            if v in fine:
                out[fine[v]] += feats[row] @ kernel[i]
    return out


def clustered_coords(n: int, dim: int, seed: int, spread: int = 3) -> torch.Tensor:
    """``n`` unique integer sites in ``dim`` dimensions, clustered so neighbourhoods are populated, with negative
    values (floor division must round down)."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.randint(-6, 6, (4, dim), generator=g)
    c = centres[torch.randint(0, 4, (3 * n,), generator=g)] + torch.randint(-spread, spread + 1, (3 * n, dim), generator=g)
    u, _ = unique_coordinates(c)
    return u[torch.randperm(u.shape[0], generator=g)[:n]]


def me_sites(cache: CoordinateCache, stride: int) -> list[tuple[int, ...]]:
    """Library rows at ``stride`` as MinkowskiEngine coordinates (scaled back by the stride)."""
    return [tuple(r) for r in (cache.coords(stride) * stride).tolist()]


def as_dict(sites: list[tuple[int, ...]]) -> dict[tuple[int, ...], int]:
    return {c: r for r, c in enumerate(sites)}


# ----------------------------------------------------------------------------------------------- offsets
@pytest.mark.parametrize("dim", [1, 2, 4, 6])
def test_kernel_offsets_first_axis_fastest(dim):
    off = kernel_offsets(3, dimension=dim)
    assert off.shape == (3**dim, dim)
    for i in sorted({0, 1, min(3, 3**dim - 1), 3**dim // 2, 3**dim - 1}):
        assert tuple(off[i].tolist()) == offset_of(i, 3, dim)
    assert torch.equal(kernel_offsets(3, dimension=3), kernel_offsets(3))


def test_kernel_offsets_reject_bad_dimension():
    with pytest.raises(ValueError, match="dimension"):
        kernel_offsets(3, dimension=0)


# ----------------------------------------------------------------------------------------------- forward
@pytest.mark.parametrize("dim,k,n,spread", [(4, 3, 60, 2), (4, 5, 40, 2), (6, 3, 40, 1)])
def test_submanifold_conv_matches_reference(dim, k, n, spread):
    coords = clustered_coords(n, dim, seed=dim * 10 + k, spread=spread)
    g = torch.Generator().manual_seed(1)
    cache = CoordinateCache(coords)
    conv = SparseConvolution(2, 3, kernel_size=k, dimension=dim).double()
    assert conv.kernel.shape == (k**dim, 2, 3)
    feats = torch.randn(coords.shape[0], 2, generator=g, dtype=torch.float64)
    got = conv(SparseTensor.from_cache(feats, cache)).feats
    sites = me_sites(cache, 1)
    want = ref_conv(as_dict(sites), feats, conv.kernel.detach(), k, 1, sites)
    assert (got - want).abs().max().item() < 1e-12
    assert cache.kernel_map(1, k).num_pairs > coords.shape[0]  # neighbourhoods are populated, not only centres


@pytest.mark.parametrize("dim", [4, 6])
def test_strided_and_transposed_chain_matches_reference(dim):
    """stride 1 -> down (s=2) -> submanifold at stride 2 -> down to 4 -> transposed to 2 -> transposed to 1."""
    coords = clustered_coords(50, dim, seed=dim, spread=1 if dim == 6 else 2)
    g = torch.Generator().manual_seed(2)
    cache = CoordinateCache(coords)
    torch.manual_seed(0)
    down1 = SparseConvolution(2, 3, 3, stride=2, dimension=dim).double()
    sub2 = SparseConvolution(3, 3, 3, dimension=dim, bias=True).double()
    down2 = SparseConvolution(3, 2, 3, stride=2, dimension=dim).double()
    up2 = SparseConvolutionTranspose(2, 3, 3, stride=2, dimension=dim).double()
    up1 = SparseConvolutionTranspose(3, 2, 3, stride=2, dimension=dim).double()
    x = SparseTensor.from_cache(torch.randn(coords.shape[0], 2, generator=g, dtype=torch.float64), cache)

    s1, s2, s4 = me_sites(cache, 1), me_sites(cache, 2), me_sites(cache, 4)
    # The strided sets are MinkowskiEngine's floor(c / s) * s of the finer set.
    assert set(s2) == {floor_to(c, 2) for c in s1}
    assert set(s4) == {floor_to(c, 4) for c in s2}

    y1 = down1(x)
    want1 = ref_conv(as_dict(s1), x.feats, down1.kernel.detach(), 3, 1, s2)
    y2 = sub2(y1)
    want2 = ref_conv(as_dict(s2), want1, sub2.kernel.detach(), 3, 2, s2) + sub2.bias.detach()
    y3 = down2(y2)
    want3 = ref_conv(as_dict(s2), want2, down2.kernel.detach(), 3, 2, s4)
    y4 = up2(y3)
    want4 = ref_conv_transpose(as_dict(s4), want3, up2.kernel.detach(), 3, 2, s2)
    y5 = up1(y4)
    want5 = ref_conv_transpose(as_dict(s2), want4, up1.kernel.detach(), 3, 1, s1)
    assert (y1.stride, y3.stride, y4.stride, y5.stride) == (2, 4, 2, 1)
    for got, want in [(y1, want1), (y2, want2), (y3, want3), (y4, want4), (y5, want5)]:
        assert got.feats.shape == want.shape
        assert (got.feats - want).abs().max().item() < 1e-12
    assert want5.abs().max() > 0  # the chain carried signal back to the fine sites


@pytest.mark.parametrize("dim", [4, 6])
def test_gather_and_pairs_agree(dim):
    coords = clustered_coords(40, dim, seed=3)
    cache = CoordinateCache(coords)
    g = torch.Generator().manual_seed(3)
    feats = torch.randn(coords.shape[0], 2, generator=g, dtype=torch.float64)
    kernel = torch.randn(3**dim, 2, 2, generator=g, dtype=torch.float64)
    for kmap in (cache.kernel_map(1, 3), cache.down_map(1, 3), cache.up_map(1, 3)):
        f = feats if kmap.n_in == coords.shape[0] else torch.randn(kmap.n_in, 2, generator=g, dtype=torch.float64)
        a = sparse_conv(f, kernel, kmap, method="gather")
        b = sparse_conv(f, kernel, kmap, method="pairs")
        assert (a - b).abs().max().item() < 1e-12


def test_dense_box_and_sorted_lookup_agree_in_6d(monkeypatch):
    import pcr_tta.backbones.sparse as sp

    coords = clustered_coords(60, 6, seed=5, spread=1)
    dense = CoordinateCache(coords).kernel_map(1, 3)
    monkeypatch.setattr(sp, "_DENSE_LOOKUP_CELLS", 0)
    monkeypatch.setattr(sp, "_LOOKUP_BLOCK", 1000)  # several offset blocks
    looked_up = CoordinateCache(coords).kernel_map(1, 3)
    assert dense.num_pairs > coords.shape[0]
    for a, b in zip(dense.in_index, looked_up.in_index):
        assert torch.equal(a, b)
    for a, b in zip(dense.out_index, looked_up.out_index):
        assert torch.equal(a, b)


def test_box_at_the_int64_limit_falls_back_to_explicit_lookup():
    """Sites whose own box fits int64 keys but whose kernel-padded box does not still get exact maps."""
    top = 2**62 - 2
    coords = torch.tensor([[0], [1], [top - 1], [top]])
    kmap = CoordinateCache(coords).kernel_map(1, 3)
    pairs = {(int(i), int(o), k) for k in range(3) for i, o in zip(kmap.in_index[k], kmap.out_index[k])}
    # offset -1 (k=0): out 1 <- in 0, out 3 <- in 2; offset +1 (k=2): out 0 <- in 1, out 2 <- in 3
    assert pairs == {(0, 1, 0), (2, 3, 0), (0, 0, 1), (1, 1, 1), (2, 2, 1), (3, 3, 1), (1, 0, 2), (3, 2, 2)}


def test_far_apart_6d_sites_use_sparse_keys():
    """A 6-D box far beyond the dense table (here ~10^18 cells) still builds exact maps."""
    base = clustered_coords(30, 6, seed=6)
    far = base + torch.tensor([900, -900, 500, -500, 800, 0])
    coords = torch.cat([base, far])
    cache = CoordinateCache(coords)
    g = torch.Generator().manual_seed(6)
    feats = torch.randn(coords.shape[0], 1, generator=g, dtype=torch.float64)
    conv = SparseConvolution(1, 2, 3, dimension=6).double()
    got = conv(SparseTensor.from_cache(feats, cache)).feats
    sites = me_sites(cache, 1)
    want = ref_conv(as_dict(sites), feats, conv.kernel.detach(), 3, 1, sites)
    assert (got - want).abs().max().item() < 1e-12


def test_dimension_mismatch_is_a_clear_error():
    cache = CoordinateCache(clustered_coords(10, 4, seed=7))
    x = SparseTensor.from_cache(torch.ones(cache.coords(1).shape[0], 1), cache)
    with pytest.raises(ValueError, match="6-D but the input has 4-D"):
        SparseConvolution(1, 1, 3, dimension=6)(x)


def test_kernel_layout_and_state_dict_names_in_6d():
    conv = SparseConvolution(1, 32, 3, dimension=6)
    assert conv.kernel.shape == (729, 1, 32) and conv.bias is None
    one = SparseConvolution(4, 1, 1, dimension=6, bias=True)
    assert one.kernel.shape == (4, 1) and one.bias.shape == (1, 1)
    assert sorted(one.state_dict()) == ["bias", "kernel"]


# ----------------------------------------------------------------------------------------------- gradients
def test_gradgradcheck_6d_strided_and_transposed():
    """Second-order gradients through a 6-D down / transposed-up pair, w.r.t. features and both kernels."""
    coords = clustered_coords(14, 6, seed=8, spread=1)
    cache = CoordinateCache(coords)
    g = torch.Generator().manual_seed(8)
    feats = torch.randn(coords.shape[0], 1, generator=g, dtype=torch.float64, requires_grad=True)
    # Only offsets that carry pairs influence the output; restricting the checked kernel rows to them keeps the
    # numerical Jacobians small while every used row is still checked.
    down_map = cache.down_map(1, 3)
    used = torch.tensor([i for i, idx in enumerate(down_map.in_index) if idx.numel()])
    assert 1 < used.numel() < 729
    w_down = torch.randn(used.numel(), 1, 1, generator=g, dtype=torch.float64, requires_grad=True)
    w_up = torch.randn(used.numel(), 1, 1, generator=g, dtype=torch.float64, requires_grad=True)

    def full(w: torch.Tensor) -> torch.Tensor:
        return torch.zeros(729, 1, 1, dtype=torch.float64).index_copy(0, used, w)

    def f(x, wd, wu):
        coarse = sparse_conv(x, full(wd), down_map)
        return sparse_conv(torch.tanh(coarse), full(wu), cache.up_map(1, 3))

    assert torch.autograd.gradcheck(f, (feats, w_down, w_up))
    assert torch.autograd.gradgradcheck(f, (feats, w_down, w_up), fast_mode=True)


def test_gradgradcheck_4d_submanifold_all_offsets():
    coords = torch.tensor(list(itertools.product(range(2), repeat=4)))  # a full 2^4 block: every offset used
    cache = CoordinateCache(coords)
    g = torch.Generator().manual_seed(9)
    feats = torch.randn(16, 1, generator=g, dtype=torch.float64, requires_grad=True)
    kernel = torch.randn(81, 1, 1, generator=g, dtype=torch.float64, requires_grad=True)
    kmap = cache.kernel_map(1, 3)

    def f(x, w):
        return sparse_conv(torch.tanh(sparse_conv(x, w, kmap)), w, kmap)

    assert torch.autograd.gradgradcheck(f, (feats, kernel), fast_mode=True)
