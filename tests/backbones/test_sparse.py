"""Specification of the pure-PyTorch sparse convolution: it must equal dense conv3d at the active sites."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from pcr_tta.backbones.sparse import (
    CoordinateCache,
    SparseBatchNorm,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    cached_voxelize,
    clear_voxelization_cache,
    kernel_offsets,
    sparse_cat,
    sparse_conv,
    sparse_relu,
    swap_kernel_xz,
    unique_coordinates,
    voxelize,
)


# ----------------------------------------------------------------------------------------------- helpers
@pytest.fixture(autouse=True)
def seeded_init():
    """Module initialisation uses torch's global generator: fork and seed it so each test is deterministic."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        yield


def random_coords(n: int, extent: int, seed: int, offset: int = -5) -> torch.Tensor:
    """``n`` unique integer coordinates in a cube, including negative ones (floor division must be right)."""
    g = torch.Generator().manual_seed(seed)
    flat = torch.randperm(extent**3, generator=g)[:n]
    c = torch.stack([flat % extent, (flat // extent) % extent, flat // extent**2], dim=1)
    return c + offset


def dense_weight(kernel: torch.Tensor, k: int, transposed: bool = False) -> torch.Tensor:
    """Rearrange a ``(k^3, in, out)`` x-fastest kernel into conv3d's ``(out, in, kx, ky, kz)`` layout."""
    cube = kernel.reshape(k, k, k, kernel.shape[1], kernel.shape[2])  # (az, ay, ax, in, out)
    return cube.permute(3, 4, 2, 1, 0) if transposed else cube.permute(4, 3, 2, 1, 0)


def to_dense(coords: torch.Tensor, feats: torch.Tensor, size: tuple[int, int, int]) -> torch.Tensor:
    grid = feats.new_zeros(1, feats.shape[1], *size)
    grid[0, :, coords[:, 0], coords[:, 1], coords[:, 2]] = feats.T
    return grid


def at_sites(grid: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    return grid[0, :, coords[:, 0], coords[:, 1], coords[:, 2]].T


def even_shift(coords: torch.Tensor) -> torch.Tensor:
    """A shift by an even vector making all coordinates non-negative (keeps floor(c / 2) consistent)."""
    lo = coords.min(dim=0).values
    return 2 * torch.div(-lo + 1, 2, rounding_mode="floor").clamp(min=0)


# ----------------------------------------------------------------------------------------------- hashing
class TestUniqueCoordinates:
    def test_matches_torch_unique(self):
        g = torch.Generator().manual_seed(0)
        c = torch.randint(-4, 4, (300, 3), generator=g)
        u, inv = unique_coordinates(c)
        ref = torch.unique(c, dim=0)
        assert u.shape == ref.shape
        assert torch.equal(u[inv], c)
        assert {tuple(r) for r in u.tolist()} == {tuple(r) for r in ref.tolist()}

    def test_rejects_float_and_empty(self):
        with pytest.raises(TypeError, match="int64"):
            unique_coordinates(torch.zeros(3, 3))
        with pytest.raises(ValueError, match="empty"):
            unique_coordinates(torch.zeros(0, 3, dtype=torch.int64))
        with pytest.raises(ValueError, match="shape"):
            unique_coordinates(torch.zeros(3, dtype=torch.int64))  # rows of D coordinates, any D


class TestKernelOffsets:
    def test_x_fastest_centred(self):
        off = kernel_offsets(3)
        assert off.shape == (27, 3)
        assert off[0].tolist() == [-1, -1, -1]
        assert off[1].tolist() == [0, -1, -1]  # x varies fastest
        assert off[3].tolist() == [-1, 0, -1]
        assert off[9].tolist() == [-1, -1, 0]
        assert off[13].tolist() == [0, 0, 0]

    @pytest.mark.parametrize("bad", [0, 2, -3, 1.0])
    def test_rejects_even_or_nonpositive(self, bad):
        with pytest.raises(ValueError, match="odd"):
            kernel_offsets(bad)


# ----------------------------------------------------------------------------------------------- cache
class TestCoordinateCache:
    def test_strided_coords_are_floor(self):
        c = torch.tensor([[-1, 0, 0], [0, 0, 0], [1, 1, 1], [3, -3, 2]])
        cache = CoordinateCache(c)
        got = {tuple(r) for r in cache.coords(2).tolist()}
        assert got == {(-1, 0, 0), (0, 0, 0), (1, -2, 1)}

    def test_maps_built_once(self):
        cache = CoordinateCache(random_coords(50, 6, 0))
        a = cache.kernel_map(1, 3)
        b = cache.kernel_map(1, 3)
        assert a is b
        assert cache.num_maps() == 1
        up = cache.up_map(1, 3)
        assert up.in_index is cache.down_map(1, 3).out_index  # the transposed map reuses the down map's pairs
        assert cache.up_map(1, 3) is up

    def test_rejects_duplicates_and_dtype(self):
        with pytest.raises(ValueError, match="duplicate"):
            CoordinateCache(torch.zeros(2, 3, dtype=torch.int64))
        with pytest.raises(TypeError, match="int64"):
            CoordinateCache(torch.zeros(2, 3))

    def test_rejects_bad_stride(self):
        cache = CoordinateCache(random_coords(5, 3, 0))
        with pytest.raises(ValueError, match="stride"):
            cache.coords(0)


# ----------------------------------------------------------------------------------------------- conv
class TestSparseConvAgainstDense:
    """Every case uses a random (asymmetric) kernel, so an axis-order or sign mistake fails."""

    @pytest.mark.parametrize("k", [1, 3, 5])
    def test_submanifold_forward_and_grad(self, k):
        coords = random_coords(120, 8, seed=k)
        g = torch.Generator().manual_seed(10 + k)
        feats = torch.randn(120, 4, generator=g, dtype=torch.float64, requires_grad=True)
        conv = SparseConv3d(4, 5, kernel_size=k).double()
        x = SparseTensor(coords, feats)
        out = conv(x)
        assert out.stride == 1 and torch.equal(out.coords, coords)

        c = coords + even_shift(coords)
        size = tuple((c.max(dim=0).values + 1).tolist())
        dense_in = to_dense(c, feats, size)
        w = conv.kernel if k > 1 else conv.kernel.unsqueeze(0)
        dense_out = F.conv3d(dense_in, dense_weight(w, k), padding=k // 2)
        ref = at_sites(dense_out, c)
        torch.testing.assert_close(out.feats, ref)

        up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
        gs = torch.autograd.grad((out.feats * up).sum(), (feats, conv.kernel))
        gd = torch.autograd.grad((ref * up).sum(), (feats, conv.kernel))
        torch.testing.assert_close(gs[0], gd[0])
        torch.testing.assert_close(gs[1], gd[1])

    def test_strided_forward_and_grad(self):
        coords = random_coords(150, 9, seed=3)
        g = torch.Generator().manual_seed(4)
        feats = torch.randn(150, 3, generator=g, dtype=torch.float64, requires_grad=True)
        conv = SparseConv3d(3, 4, kernel_size=3, stride=2).double()
        out = conv(SparseTensor(coords, feats))
        assert out.stride == 2
        assert torch.equal(out.coords, CoordinateCache(coords).coords(2))

        shift = even_shift(coords)
        c = coords + shift
        size = tuple((c.max(dim=0).values + 1).tolist())
        dense_out = F.conv3d(to_dense(c, feats, size), dense_weight(conv.kernel, 3), stride=2, padding=1)
        ref = at_sites(dense_out, out.coords + shift // 2)
        torch.testing.assert_close(out.feats, ref)

        up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
        gs = torch.autograd.grad((out.feats * up).sum(), (feats, conv.kernel))
        gd = torch.autograd.grad((ref * up).sum(), (feats, conv.kernel))
        for a, b in zip(gs, gd):
            torch.testing.assert_close(a, b)

    def test_transposed_forward_and_grad(self):
        coords = random_coords(150, 9, seed=5)
        cache = CoordinateCache(coords)
        coarse = cache.coords(2)
        g = torch.Generator().manual_seed(6)
        feats = torch.randn(coarse.shape[0], 3, generator=g, dtype=torch.float64, requires_grad=True)
        conv = SparseConvTranspose3d(3, 4, kernel_size=3, stride=2).double()
        out = conv(SparseTensor.from_cache(feats, cache, stride=2))
        assert out.stride == 1 and torch.equal(out.coords, coords)

        shift = even_shift(coords)
        cc = coarse + shift // 2
        size = tuple((cc.max(dim=0).values + 1).tolist())
        dense_out = F.conv_transpose3d(
            to_dense(cc, feats, size), dense_weight(conv.kernel, 3, transposed=True), stride=2, padding=1,
            output_padding=1,
        )
        ref = at_sites(dense_out, coords + shift)
        torch.testing.assert_close(out.feats, ref)

        up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
        gs = torch.autograd.grad((out.feats * up).sum(), (feats, conv.kernel))
        gd = torch.autograd.grad((ref * up).sum(), (feats, conv.kernel))
        for a, b in zip(gs, gd):
            torch.testing.assert_close(a, b)

    def test_single_voxel_impulse_locates_offset_order(self):
        # One input voxel at the origin; the output at (+1, 0, 0) reads the input through offset (-1, 0, 0),
        # i.e. flat index 12 (ax=0, ay=1, az=1) under cross-correlation with x fastest.
        coords = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 0, 1]])
        kernel = torch.zeros(27, 1, 1)
        kernel[12, 0, 0] = 7.0  # offset (-1, 0, 0)
        kernel[4, 0, 0] = 5.0  # offset (0, 0, -1): index 1 + 1*3 + 0*9
        feats = torch.tensor([[1.0], [0.0], [0.0]])
        cache = CoordinateCache(coords)
        out = sparse_conv(feats, kernel, cache.kernel_map(1, 3))
        assert out[:, 0].tolist() == [0.0, 7.0, 5.0]


class TestSparseConvMethods:
    @pytest.mark.parametrize("which", ["sub", "down", "up"])
    def test_gather_equals_pairs(self, which):
        cache = CoordinateCache(random_coords(80, 6, seed=7))
        kmap = {"sub": cache.kernel_map(1, 3), "down": cache.down_map(1, 3), "up": cache.up_map(1, 3)}[which]
        g = torch.Generator().manual_seed(8)
        feats = torch.randn(kmap.n_in, 3, generator=g, dtype=torch.float64)
        kernel = torch.randn(27, 3, 2, generator=g, dtype=torch.float64)
        a = sparse_conv(feats, kernel, kmap, method="gather")
        b = sparse_conv(feats, kernel, kmap, method="pairs")
        assert a.shape == (kmap.n_out, 2)
        torch.testing.assert_close(a, b)

    @pytest.mark.parametrize("which", ["sub", "down", "up"])
    def test_pairs_without_autograd_gives_the_same_floats(self, which):
        """Inference writes the messages into one buffer and sums in place; training concatenates them (so the
        graph exists). Both are the same products and the same sum: bit-identical outputs."""
        cache = CoordinateCache(random_coords(300, 9, seed=5))
        kmap = {"sub": cache.kernel_map(1, 3), "down": cache.down_map(1, 3), "up": cache.up_map(1, 3)}[which]
        g = torch.Generator().manual_seed(6)
        feats = torch.randn(kmap.n_in, 16, generator=g)
        kernel = torch.randn(27, 16, 8, generator=g)
        with torch.no_grad():
            fast = sparse_conv(feats, kernel, kmap, method="pairs")
        traced = sparse_conv(feats.requires_grad_(), kernel, kmap, method="pairs")
        assert traced.requires_grad and not fast.requires_grad
        assert torch.equal(fast, traced.detach())

    def test_unknown_method(self):
        cache = CoordinateCache(random_coords(5, 3, 0))
        with pytest.raises(ValueError, match="method"):
            sparse_conv(torch.randn(5, 1), torch.randn(27, 1, 1), cache.kernel_map(1, 3), method="dense")

    def test_neighbour_table_marks_missing_with_n_in(self):
        coords = torch.tensor([[0, 0, 0], [1, 0, 0]])
        table = CoordinateCache(coords).kernel_map(1, 3).neighbour_table()
        assert table.shape == (2, 27)
        assert table[0, 13] == 0 and table[0, 14] == 1 and table[1, 12] == 0  # centre, +x, -x
        assert int((table < 2).sum()) == 4


class TestSparseConvGradcheck:
    def _case(self, seed):
        coords = random_coords(14, 4, seed=seed)
        cache = CoordinateCache(coords)
        g = torch.Generator().manual_seed(seed)
        feats = torch.randn(14, 2, generator=g, dtype=torch.float64, requires_grad=True)
        kernel = torch.randn(27, 2, 2, generator=g, dtype=torch.float64, requires_grad=True)
        return cache, feats, kernel

    def test_gradcheck_and_gradgradcheck_submanifold(self):
        cache, feats, kernel = self._case(0)
        kmap = cache.kernel_map(1, 3)

        def fn(f, w):  # tanh makes the second-order terms non-trivial
            return torch.tanh(sparse_conv(f, w, kmap, "gather")) + torch.tanh(sparse_conv(f, w, kmap, "pairs"))

        assert torch.autograd.gradcheck(fn, (feats, kernel))
        assert torch.autograd.gradgradcheck(fn, (feats, kernel))

    @pytest.mark.parametrize("method", ["gather", "pairs"])
    def test_gradgradcheck_down_and_up(self, method):
        cache, feats, kernel = self._case(1)
        down, up = cache.down_map(1, 3), cache.up_map(1, 3)

        def fn(f, w):
            return torch.tanh(sparse_conv(torch.tanh(sparse_conv(f, w, down, method)), w, up, method))

        assert torch.autograd.gradcheck(fn, (feats, kernel))
        assert torch.autograd.gradgradcheck(fn, (feats, kernel))


class TestSparseConvModules:
    def test_state_dict_layout(self):
        assert SparseConv3d(2, 3, kernel_size=3).kernel.shape == (27, 2, 3)
        k1 = SparseConv3d(2, 3, kernel_size=1, bias=True)
        assert k1.kernel.shape == (2, 3) and k1.bias.shape == (1, 3)
        assert set(SparseConv3d(2, 3).state_dict()) == {"kernel"}
        assert set(SparseBatchNorm(4).state_dict()) == {
            "bn.weight", "bn.bias", "bn.running_mean", "bn.running_var", "bn.num_batches_tracked",
        }

    def test_channel_mismatch_raises(self):
        x = SparseTensor(random_coords(10, 3, 0), torch.randn(10, 2))
        with pytest.raises(ValueError, match="channels"):
            SparseConv3d(3, 4)(x)
        with pytest.raises(ValueError, match="channels"):
            SparseConv3d(3, 4, kernel_size=1)(x)

    def test_transposed_needs_divisible_stride(self):
        x = SparseTensor(random_coords(10, 3, 0), torch.randn(10, 2))
        with pytest.raises(ValueError, match="divisible"):
            SparseConvTranspose3d(2, 2)(x)
        with pytest.raises(ValueError, match="stride"):
            SparseConvTranspose3d(2, 2, stride=1)

    def test_feats_rows_must_match(self):
        with pytest.raises(ValueError, match="rows"):
            SparseTensor(random_coords(10, 3, 0), torch.randn(9, 2))

    def test_float32_runs(self):
        x = SparseTensor(random_coords(30, 4, 0), torch.randn(30, 2))
        y = SparseConv3d(2, 3, stride=2)(x)
        assert y.feats.dtype == torch.float32 and y.stride == 2


class TestSparseBatchNorm:
    def test_normalises_active_sites(self):
        feats = 3.0 + 2.0 * torch.randn(40, 3, generator=torch.Generator().manual_seed(0))
        x = SparseTensor(random_coords(40, 4, 0), feats)
        y = SparseBatchNorm(3)(x)
        torch.testing.assert_close(y.feats.mean(0), torch.zeros(3), atol=1e-5, rtol=0)
        assert y.cache is x.cache


class TestReluCat:
    def test_relu_and_cat(self):
        x = SparseTensor(random_coords(10, 3, 0), torch.randn(10, 2))
        y = sparse_cat(sparse_relu(x), x)
        assert y.feats.shape == (10, 4) and bool((y.feats[:, :2] >= 0).all())

    def test_cat_rejects_other_cache(self):
        c = random_coords(10, 3, 0)
        with pytest.raises(ValueError, match="CoordinateCache"):
            sparse_cat(SparseTensor(c, torch.randn(10, 2)), SparseTensor(c, torch.randn(10, 2)))


class TestSwapKernelXZ:
    def test_matches_z_fastest_enumeration(self):
        k = 3
        off = kernel_offsets(k)
        g = torch.Generator().manual_seed(0)
        z_fastest = torch.randn(27, 2, 2, generator=g)
        # z-fastest index of the offset that x-fastest index i denotes:
        a = off + 1
        zf_index = a[:, 0] * 9 + a[:, 1] * 3 + a[:, 2]
        torch.testing.assert_close(swap_kernel_xz(z_fastest), z_fastest[zf_index])
        torch.testing.assert_close(swap_kernel_xz(swap_kernel_xz(z_fastest)), z_fastest)

    def test_rejects_non_cube(self):
        with pytest.raises(ValueError, match="cube"):
            swap_kernel_xz(torch.zeros(26, 1, 1))


class TestVoxelize:
    def test_floor_and_inverse(self):
        p = torch.tensor([[0.01, 0.02, 0.03], [0.04, 0.01, 0.0], [-0.01, 0.0, 0.0], [0.06, 0.0, 0.0]])
        v = voxelize(p, 0.05)
        assert v.num_voxels == 3
        assert torch.equal(v.coords[v.point_to_voxel], torch.floor(p / 0.05).long())

    def test_bad_input(self):
        with pytest.raises(ValueError, match="voxel_size"):
            voxelize(torch.zeros(3, 3), 0.0)
        with pytest.raises(ValueError, match="NaN"):
            voxelize(torch.tensor([[float("nan"), 0.0, 0.0]]), 0.1)


class TestCachedVoxelize:
    def test_same_tensor_hits_and_inplace_edit_misses(self):
        clear_voxelization_cache()
        p = torch.randn(100, 3, generator=torch.Generator().manual_seed(0))
        a = cached_voxelize(p, 0.1)
        assert cached_voxelize(p, 0.1) is a
        assert cached_voxelize(p, 0.2) is not a
        p.add_(1.0)  # bumps tensor._version
        b = cached_voxelize(p, 0.1)
        assert b is not a
        assert torch.equal(b.coords, voxelize(p, 0.1).coords)

    def test_equal_values_in_new_tensor_recompute(self):
        clear_voxelization_cache()
        p = torch.randn(50, 3, generator=torch.Generator().manual_seed(1))
        a = cached_voxelize(p, 0.1)
        assert cached_voxelize(p.clone(), 0.1) is not a

    def test_bounded(self):
        from pcr_tta.backbones import sparse

        clear_voxelization_cache()
        g = torch.Generator().manual_seed(2)
        clouds = [torch.randn(10, 3, generator=g) for _ in range(sparse.VOXELIZATION_CACHE_SIZE + 3)]
        for c in clouds:
            cached_voxelize(c, 0.1)
        assert len(sparse._LRU.entries) == sparse.VOXELIZATION_CACHE_SIZE


@pytest.mark.parametrize("kernel_size", [1, 3, 7])
def test_dense_table_and_sorted_lookup_build_identical_maps(monkeypatch, kernel_size):
    """The dense-table fast path of kernel-map construction gives exactly the pairs of the sorted-key lookup."""
    import pcr_tta.backbones.sparse as sparse

    g = torch.Generator().manual_seed(3)
    coords = torch.unique(torch.randint(-20, 20, (600, 3), generator=g), dim=0)

    def maps():
        cache = sparse.CoordinateCache(coords)
        return [cache.kernel_map(1, kernel_size), cache.down_map(1, 3), cache.kernel_map(2, kernel_size)]

    fast = maps()
    monkeypatch.setattr(sparse, "_DENSE_LOOKUP_CELLS", 0)
    slow = maps()
    for a, b in zip(fast, slow):
        assert a.num_pairs == b.num_pairs > 0
        for ia, ib, oa, ob in zip(a.in_index, b.in_index, a.out_index, b.out_index):
            assert torch.equal(ia, ib) and torch.equal(oa, ob)


@pytest.mark.parametrize("dense", [True, False])
def test_kernel_map_pairs_are_every_neighbour_in_output_order(monkeypatch, dense):
    """Per offset ``d``: int64 pairs ``(i, o)`` with ``c_in[i] = c_out[o] + d``, every such pair once, outputs
    ascending (the order the "pairs" convolution accumulates in), on both lookup paths."""
    import pcr_tta.backbones.sparse as sparse

    if not dense:
        monkeypatch.setattr(sparse, "_DENSE_LOOKUP_CELLS", 0)
    g = torch.Generator().manual_seed(4)
    coords = torch.unique(torch.randint(-6, 6, (300, 3), generator=g), dim=0)
    kmap = sparse.CoordinateCache(coords).kernel_map(1, 3)
    index = {tuple(c): row for row, c in enumerate(coords.tolist())}
    for d, ins, outs in zip(kernel_offsets(3).tolist(), kmap.in_index, kmap.out_index):
        assert ins.dtype == outs.dtype == torch.int64
        expected = [(index[n], o) for o, c in enumerate(coords.tolist())
                    if (n := tuple(a + b for a, b in zip(c, d))) in index]
        assert list(zip(ins.tolist(), outs.tolist())) == expected
