"""Sparse D-dimensional convolution in pure PyTorch (no compiled extension), twice differentiable.

This is a small MinkowskiEngine-compatible subset: enough to run FCGF's 3-D ``ResUNetBN2C`` and DGR's / DHVR's
6-D networks on CPU or GPU and to load their published weights. Everything is plain tensor indexing, matmul and ``index_add``, so autograd
(including second-order gradients for MAML-style meta-learning) works out of the box.

Coordinates
    A sparse tensor lives on integer voxel coordinates ``(N, D)`` int64 (any ``D >= 1``; 3 for point clouds,
    6 for DGR's correspondence space and DHVR's Hough space). At *tensor stride* ``s`` the coordinates
    are ``floor(c / s)`` of the stride-1 coordinates ``c`` (MinkowskiEngine stores the same set multiplied by
    ``s``; only the scale differs).

Hashing
    A coordinate set is indexed by linearising each row inside the set's bounding box, first axis fastest
    (``key = c0 + E0 * (c1 + E1 * (c2 + ...))`` for extents ``E``) and sorting the keys; looking up a query coordinate is one
    ``torch.searchsorted``. Queries outside the bounding box are absent by construction.

Kernel maps
    For kernel size ``k`` (odd), flat offset index ``i = a0 + a1*k + a2*k^2 + ...`` (first axis fastest,
    MinkowskiEngine's ``kernel_region`` order; ``k^D`` offsets) with offset ``d = a - (k - 1) / 2`` per axis. A kernel map stores, for every offset, the pairs
    ``(in_index, out_index)``; convolution is cross-correlation: ``out[o] += in[i] @ W[offset]`` for each pair.

    * stride 1 (submanifold): in and out are the same set; ``c_in = c_out + d``.
    * stride ``s`` (downsampling): out coords ``u = unique(floor(c_in / s))``; ``c_in = s * u + d``
      (the kernel is centred on the output site in the finer grid, as in MinkowskiEngine).
    * transposed stride ``s`` (upsampling back onto the finer set that was downsampled): the same pairs with
      in and out swapped, ``c_out = s * u_in + d``.

Caching
    Maps depend only on the coordinates, so :class:`CoordinateCache` computes each one once and every layer of
    the same stride, and every repeated forward pass that is handed the same cache, reuses it. See
    :func:`cached_voxelize` for the implicit cache used when callers simply pass the same points tensor again.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import check_points, check_shape, check_voxel_range

__all__ = [
    "SparseTensor",
    "CoordinateCache",
    "KernelMap",
    "Voxelization",
    "kernel_offsets",
    "unique_coordinates",
    "sparse_conv",
    "voxelize",
    "cached_voxelize",
    "clear_voxelization_cache",
    "VOXELIZATION_CACHE_SIZE",
    "SparseConvolution",
    "SparseConvolutionTranspose",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "SparseBatchNorm",
    "sparse_relu",
    "sparse_cat",
    "swap_kernel_xz",
]

# Linear keys must fit in int64; 2**62 leaves headroom for the arithmetic on them.
_MAX_KEY_SPACE = 2**62
# Kernel maps over a bounding box of at most this many cells use a dense int32 row table (<= 64 MiB).
_DENSE_LOOKUP_CELLS = 2**24

#: Number of point tensors whose voxelisation (and kernel maps) :func:`cached_voxelize` keeps.
VOXELIZATION_CACHE_SIZE = 8


# --------------------------------------------------------------------------------------------- hashing
def _linear_keys(c: Tensor, dims: list[int]) -> Tensor:
    """Row keys of non-negative coordinates ``(N, D)`` inside a box of extents ``dims``, first axis fastest."""
    # Horner form: one multiply-add per axis, the same work as the explicit 3-D formula for D = 3.
    key = c[:, -1]
    for axis in range(c.shape[1] - 2, -1, -1):
        key = c[:, axis] + dims[axis] * key
    return key


def _decode_keys(keys: Tensor, dims: list[int]) -> Tensor:
    """Inverse of :func:`_linear_keys`: ``(N,)`` keys -> ``(N, D)`` coordinates (relative to the box corner)."""
    cols = []
    rest = keys
    for extent in dims[:-1]:
        cols.append(rest % extent)
        rest = rest // extent
    cols.append(rest)
    return torch.stack(cols, dim=1)


class _CoordinateIndex:
    """Sorted linear keys of a unique coordinate set ``(N, D)`` int64, for lookups of arbitrary queries."""

    def __init__(self, coords: Tensor) -> None:
        self.lo = coords.min(dim=0).values
        hi = coords.max(dim=0).values
        self.hi = hi
        self.dims = (hi - self.lo + 1).tolist()
        if math.prod(self.dims) >= _MAX_KEY_SPACE:
            raise ValueError(
                f"coordinate extent {self.dims} voxels is too large to hash in int64; use a larger voxel size"
            )
        self.coords = coords
        keys = self.keys(coords)
        self.sorted_keys, self.order = torch.sort(keys)
        self.n = coords.shape[0]

    def keys(self, coords: Tensor) -> Tensor:
        return _linear_keys(coords - self.lo, self.dims)

    def lookup(self, query: Tensor) -> Tensor:
        """Row index of each query coordinate ``(Q, D)`` in the set, or -1 where absent."""
        inside = ((query >= self.lo) & (query <= self.hi)).all(dim=1)
        keys = self.keys(torch.maximum(torch.minimum(query, self.hi), self.lo))
        pos = torch.searchsorted(self.sorted_keys, keys).clamp_(max=self.n - 1)
        found = inside & (self.sorted_keys[pos] == keys)
        return torch.where(found, self.order[pos], torch.full_like(pos, -1))


def unique_coordinates(coords: Tensor) -> tuple[Tensor, Tensor]:
    """Unique rows of integer coordinates ``(N, D)`` int64 and the inverse map.

    Faster than ``torch.unique(dim=0)`` because rows are linearised to one int64 key first.

    Returns:
        ``(unique (M, D) int64, inverse (N,) int64)`` with ``unique[inverse] == coords``. Rows are sorted by
        their last coordinate first (z, y, x for 3-D), deterministically.
    """
    check_shape(coords, ["N", "D"], "coords")
    if coords.dtype != torch.int64:
        raise TypeError(f"coords must be int64, got {coords.dtype}")
    if coords.shape[0] == 0:
        raise ValueError("coords is empty (0 rows)")
    lo = coords.min(dim=0).values
    # Extents in Python integers: an int64 subtraction would wrap for coordinates spanning more than 2**63 and
    # let a garbage extent through the key-space check (distinct voxels would then share keys).
    dims = [int(h) - int(l) + 1 for h, l in zip(coords.max(dim=0).values.tolist(), lo.tolist())]
    if math.prod(dims) >= _MAX_KEY_SPACE:
        raise ValueError(f"coords span {dims} voxels, too large to hash in int64 (points too far apart for this "
                         "voxel_size); use a larger voxel_size")
    keys = _linear_keys(coords - lo, dims)
    ukeys, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    return _decode_keys(ukeys, dims) + lo, inverse


def _check_kernel_size(kernel_size: int) -> None:
    if not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd integer, got {kernel_size!r}")


def _check_dimension(dimension: int) -> None:
    if not isinstance(dimension, int) or isinstance(dimension, bool) or dimension < 1:
        raise ValueError(f"dimension must be a positive integer, got {dimension!r}")


def kernel_offsets(kernel_size: int, device: torch.device | str | None = None, dimension: int = 3) -> Tensor:
    """Kernel offsets ``(k^D, D)`` int64 in MinkowskiEngine's order, centred.

    Flat index ``i = a0 + a1*k + a2*k^2 + ...`` (first axis fastest; ``ax + ay*k + az*k^2`` in 3-D), offset
    ``a - (k - 1) / 2`` per axis; this is the row order of a ``(k^D, in, out)`` kernel.

    Raises:
        ValueError: ``kernel_size`` is not a positive odd integer (even kernels are not centred), or
            ``dimension`` is not a positive integer.
    """
    _check_kernel_size(kernel_size)
    _check_dimension(dimension)
    r = (kernel_size - 1) // 2
    return _decode_keys(torch.arange(kernel_size**dimension, device=device), [kernel_size] * dimension) - r


# --------------------------------------------------------------------------------------------- kernel maps
@dataclass(frozen=True, eq=False)
class KernelMap:
    """Input/output index pairs of a sparse convolution, one pair list per kernel offset.

    Attributes:
        in_index: per offset, ``(P_k,)`` int64 rows of the input features.
        out_index: per offset, ``(P_k,)`` int64 rows of the output features.
        n_in: number of input sites.
        n_out: number of output sites.
        identity_offset: index of an offset whose pairs are exactly ``(i, i)`` for all sites (the centre of a
            stride-1 map), handled as a plain matmul; ``None`` if there is none.
    """

    in_index: tuple[Tensor, ...]
    out_index: tuple[Tensor, ...]
    n_in: int
    n_out: int
    identity_offset: int | None = None
    _derived: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def kernel_volume(self) -> int:
        return len(self.in_index)

    @property
    def num_pairs(self) -> int:
        return sum(int(i.numel()) for i in self.in_index)

    def transposed(self) -> KernelMap:
        """The same pairs with input and output swapped (the map of the transposed convolution)."""
        return KernelMap(self.out_index, self.in_index, self.n_out, self.n_in, self.identity_offset)

    def _pair_lists(self) -> tuple[list[int], Tensor, Tensor, list[int]]:
        """Non-empty, non-identity offsets with their concatenated in/out indices and per-offset sizes (cached)."""
        lists = self._derived.get("pairs")
        if lists is None:
            ks = [k for k, i in enumerate(self.in_index) if i.numel() and k != self.identity_offset]
            if ks:
                in_all = torch.cat([self.in_index[k] for k in ks])
                out_all = torch.cat([self.out_index[k] for k in ks])
            else:
                in_all = out_all = torch.zeros(0, dtype=torch.int64)
            lists = (ks, in_all, out_all, [int(self.in_index[k].numel()) for k in ks])
            self._derived["pairs"] = lists
        return lists

    def neighbour_table(self) -> Tensor:
        """``(n_out, K)`` int64: the input row feeding each output through each offset, ``n_in`` where none.

        Every output receives at most one input per offset in all maps built here (stride 1, strided and
        transposed), so the table is well defined. Built once per map and kept.
        """
        table = self._derived.get("table")
        if table is None:
            device = self.in_index[0].device if self.in_index else None
            table = torch.full((self.n_out, self.kernel_volume), self.n_in, dtype=torch.int64, device=device)
            for k, (i_idx, o_idx) in enumerate(zip(self.in_index, self.out_index)):
                table[o_idx, k] = i_idx
            self._derived["table"] = table
        return table


# Entries of one (offsets x queries) key block in the sorted-lookup path (bounds its temporaries to ~100 MiB).
_LOOKUP_BLOCK = 1 << 22


def _build_map(in_index: _CoordinateIndex, queries_base: Tensor, offsets: Tensor) -> tuple[tuple, tuple]:
    """Pairs ``(in, out)`` where input site ``queries_base[out] + offset`` exists, for each offset.

    No Python loop over the ``k^D`` offsets. All keys live in the box spanned by the inputs and every query, so
    ``key(c + d) = key(c) + key(d)`` and a query costs one integer add: while that box is small (a 3DMatch
    fragment at 5 cm spans ~10^5 cells) a dense row table over it answers with one gather; otherwise (6-D
    correspondence or Hough spaces, where the box is astronomically large but sparse) one ``searchsorted`` over
    the inputs' sorted keys does, in blocks of offsets to bound memory.
    """
    n_out, kv = queries_base.shape[0], offsets.shape[0]
    device = queries_base.device
    coords = in_index.coords
    lo = torch.minimum(coords.min(0).values, queries_base.min(0).values + offsets.min(0).values)
    hi = torch.maximum(coords.max(0).values, queries_base.max(0).values + offsets.max(0).values)
    dims = (hi - lo + 1).tolist()
    cells = math.prod(dims)
    if cells <= _DENSE_LOOKUP_CELLS:
        # int32 table and keys (cells <= 2**24, rows < 2**31): half the memory to fill, touch and gather, which is
        # what this step costs (the table is written once, then read at random).
        table = torch.full((cells,), -1, dtype=torch.int32, device=device)
        table[_linear_keys(coords - lo, dims)] = torch.arange(coords.shape[0], dtype=torch.int32, device=device)
        # (K, n_out) keys; offsets are relative so lo is subtracted once, from the bases. index_select rather than
        # table[keys]: the same gather, 4x faster on CPU for a 2-D index (5.9 vs 1.3 ms, 125 x 8.6k keys).
        keys = (_linear_keys(offsets, dims).to(torch.int32).unsqueeze(1)
                + _linear_keys(queries_base - lo, dims).to(torch.int32).unsqueeze(0))
        found = table.index_select(0, keys.view(-1)).view(kv, n_out)
    elif cells < _MAX_KEY_SPACE:
        sorted_keys, order = torch.sort(_linear_keys(coords - lo, dims))
        base = _linear_keys(queries_base - lo, dims)
        off = _linear_keys(offsets, dims)
        step = max(1, _LOOKUP_BLOCK // max(n_out, 1))
        blocks = []
        for start in range(0, kv, step):
            keys = off[start : start + step].unsqueeze(1) + base.unsqueeze(0)
            pos = torch.searchsorted(sorted_keys, keys).clamp_(max=sorted_keys.shape[0] - 1).view(-1)
            hit = sorted_keys.index_select(0, pos).view_as(keys) == keys
            blocks.append(torch.where(hit, order.index_select(0, pos).view_as(keys), -1))
        found = torch.cat(blocks)
    else:
        # The padded box no longer fits int64 keys: look every query up explicitly in the inputs' own box.
        step = max(1, _LOOKUP_BLOCK // max(n_out, 1))
        blocks = []
        for start in range(0, kv, step):
            q = (offsets[start : start + step].unsqueeze(1) + queries_base.unsqueeze(0)).reshape(-1, coords.shape[1])
            blocks.append(in_index.lookup(q).reshape(-1, n_out))
        found = torch.cat(blocks)
    # One flat nonzero instead of two boolean-mask selects: row-major, so offset by offset with the output rows
    # ascending within each offset (the same pairs in the same order), and the output row is the flat index
    # modulo n_out.
    ok = found >= 0
    counts = torch.count_nonzero(ok, dim=1).tolist()
    flat = ok.view(-1).nonzero().squeeze(1)
    ins = found.view(-1).index_select(0, flat).to(torch.int64)
    outs = flat.remainder(max(n_out, 1))
    return tuple(ins.split(counts)), tuple(outs.split(counts))


class CoordinateCache:
    """Coordinates at every tensor stride of one cloud, and the kernel maps between them, computed lazily once.

    Keep one instance per cloud and pass it to every forward pass over that cloud (a TTA loop runs several):
    all layers of the same stride, and all passes, then share the maps. The cache holds only integer index
    tensors (no autograd graph), so reusing it across backward passes is safe.

    Args:
        coords: ``(N, D)`` int64 unique stride-1 voxel coordinates (any dimension ``D``).

    Raises:
        ValueError / TypeError: wrong shape or dtype, empty, or duplicate rows.
    """

    def __init__(self, coords: Tensor) -> None:
        check_shape(coords, ["N", "D"], "coords")
        if coords.dtype != torch.int64:
            raise TypeError(f"coords must be int64 voxel coordinates, got {coords.dtype}")
        if coords.shape[0] == 0:
            raise ValueError("coords is empty (0 voxels)")
        uniq, _ = unique_coordinates(coords)
        if uniq.shape[0] != coords.shape[0]:
            raise ValueError(
                f"coords has {coords.shape[0] - uniq.shape[0]} duplicate rows; deduplicate with unique_coordinates"
            )
        self._coords: dict[int, Tensor] = {1: coords}
        self._index: dict[int, _CoordinateIndex] = {}
        self._maps: dict[tuple, KernelMap] = {}
        self._lock = threading.Lock()

    @property
    def device(self) -> torch.device:
        return self._coords[1].device

    @property
    def dimension(self) -> int:
        """Coordinate dimension ``D``."""
        return int(self._coords[1].shape[1])

    def num_maps(self) -> int:
        """How many kernel maps have been built so far (for tests and diagnostics)."""
        return len(self._maps)

    def coords(self, stride: int = 1) -> Tensor:
        """``(N_s, D)`` int64 coordinates at tensor stride ``stride``: ``unique(floor(c / stride))``."""
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        if stride not in self._coords:
            coarse = torch.div(self._coords[1], stride, rounding_mode="floor")
            self._coords[stride], _ = unique_coordinates(coarse)
        return self._coords[stride]

    def _coord_index(self, stride: int) -> _CoordinateIndex:
        if stride not in self._index:
            self._index[stride] = _CoordinateIndex(self.coords(stride))
        return self._index[stride]

    def kernel_map(self, stride: int, kernel_size: int) -> KernelMap:
        """Stride-1 (submanifold) map at tensor stride ``stride``: output sites equal input sites."""
        key = ("sub", stride, kernel_size)
        with self._lock:
            if key not in self._maps:
                offsets = kernel_offsets(kernel_size, self.device, self.dimension)
                c = self.coords(stride)
                ins, outs = _build_map(self._coord_index(stride), c, offsets)
                centre = (kernel_size**self.dimension - 1) // 2
                self._maps[key] = KernelMap(ins, outs, c.shape[0], c.shape[0], identity_offset=centre)
            return self._maps[key]

    def down_map(self, stride: int, kernel_size: int, factor: int = 2) -> KernelMap:
        """Map of a strided convolution from tensor stride ``stride`` to ``stride * factor``."""
        if not isinstance(factor, int) or factor < 2:
            raise ValueError(f"factor must be an integer >= 2, got {factor!r}")
        key = ("down", stride, kernel_size, factor)
        with self._lock:
            if key not in self._maps:
                offsets = kernel_offsets(kernel_size, self.device, self.dimension)
                fine = self.coords(stride)
                coarse = self.coords(stride * factor)
                ins, outs = _build_map(self._coord_index(stride), coarse * factor, offsets)
                self._maps[key] = KernelMap(ins, outs, fine.shape[0], coarse.shape[0])
            return self._maps[key]

    def up_map(self, stride: int, kernel_size: int, factor: int = 2) -> KernelMap:
        """Map of a transposed convolution from tensor stride ``stride * factor`` back to ``stride``."""
        key = ("up", stride, kernel_size, factor)
        if key not in self._maps:
            down = self.down_map(stride, kernel_size, factor)
            with self._lock:
                self._maps.setdefault(key, down.transposed())
        return self._maps[key]


# --------------------------------------------------------------------------------------------- tensor
@dataclass(frozen=True, eq=False)
class SparseTensor:
    """Features on a sparse set of integer voxel coordinates.

    Attributes:
        coords: ``(N, D)`` int64 coordinates at tensor stride ``stride`` (``floor(c / stride)`` of stride-1 ones).
        feats: ``(N, C)`` float features, row ``i`` at ``coords[i]``.
        stride: tensor stride (1, 2, 4, ...).
        cache: the cloud's :class:`CoordinateCache` (shared by every tensor derived from the same cloud).
    """

    coords: Tensor
    feats: Tensor
    stride: int = 1
    cache: CoordinateCache = field(default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        check_shape(self.feats, ["N", "C"], "feats")
        if self.feats.shape[0] != self.coords.shape[0]:
            raise ValueError(f"feats has {self.feats.shape[0]} rows but coords has {self.coords.shape[0]}")
        if self.cache is None:
            if self.stride != 1:
                raise ValueError("a SparseTensor without a cache must have stride 1")
            object.__setattr__(self, "cache", CoordinateCache(self.coords))

    @classmethod
    def from_cache(cls, feats: Tensor, cache: CoordinateCache, stride: int = 1) -> SparseTensor:
        """Wrap features ``(N_s, C)`` on the cached coordinates of tensor stride ``stride``."""
        return cls(cache.coords(stride), feats, stride, cache)

    def with_feats(self, feats: Tensor) -> SparseTensor:
        """Same coordinates, new features (rows must match)."""
        return SparseTensor(self.coords, feats, self.stride, self.cache)


def sparse_relu(x: SparseTensor) -> SparseTensor:
    """ReLU of the features."""
    return x.with_feats(F.relu(x.feats))


def sparse_cat(*xs: SparseTensor) -> SparseTensor:
    """Concatenate features of tensors on the same coordinates (same cache and stride) along channels."""
    if not xs:
        raise ValueError("sparse_cat needs at least one tensor")
    for x in xs[1:]:
        if x.cache is not xs[0].cache or x.stride != xs[0].stride:
            raise ValueError("sparse_cat: tensors must share one CoordinateCache and tensor stride")
    return xs[0].with_feats(torch.cat([x.feats for x in xs], dim=1))


# --------------------------------------------------------------------------------------------- convolution
def sparse_conv(feats: Tensor, kernel: Tensor, kmap: KernelMap, method: str = "auto") -> Tensor:
    """Sparse convolution of ``feats`` ``(n_in, C_in)`` with ``kernel`` ``(K, C_in, C_out)`` along ``kmap``.

    ``out[o] = sum over pairs (i, o) of offset k of feats[i] @ kernel[k]``. Two equivalent evaluations, both
    built from differentiable-to-any-order ops (index_select, matmul, out-of-place index_add):

    * ``"gather"``: gather every output's neighbourhood into an ``(n_out, K * C_in)`` matrix (missing
      neighbours read a zero row) and do one matmul with the ``(K * C_in, C_out)`` kernel;
    * ``"pairs"``: per offset, gather → matmul, then one ``index_add`` of all messages.

    ``"auto"`` picks the one that moves fewer elements (``n_out * K * C_in`` vs ``pairs * (C_in + C_out)``).

    Returns:
        ``(n_out, C_out)`` features.
    """
    if kernel.dim() == 2:
        kernel = kernel.unsqueeze(0)
    if kernel.shape[0] != kmap.kernel_volume:
        raise ValueError(f"kernel has {kernel.shape[0]} offsets but the kernel map has {kmap.kernel_volume}")
    if feats.shape[0] != kmap.n_in:
        raise ValueError(f"feats has {feats.shape[0]} rows but the kernel map expects {kmap.n_in}")
    if feats.shape[1] != kernel.shape[1]:
        raise ValueError(f"feats has {feats.shape[1]} channels but the kernel expects {kernel.shape[1]}")
    if method not in ("auto", "gather", "pairs"):
        raise ValueError(f"method must be 'auto', 'gather' or 'pairs', got {method!r}")
    c_in, c_out = kernel.shape[1], kernel.shape[2]
    if method == "auto":
        dense_cost = kmap.n_out * kmap.kernel_volume * c_in
        method = "gather" if dense_cost <= kmap.num_pairs * (c_in + c_out) else "pairs"
    if method == "gather":
        padded = torch.cat([feats, feats.new_zeros(1, c_in)])
        cols = padded.index_select(0, kmap.neighbour_table().reshape(-1))
        return cols.reshape(kmap.n_out, -1) @ kernel.reshape(-1, c_out)
    # One gather and one index_add for all offsets (their backward is then one scatter and one gather), and
    # unbind instead of kernel[k]: per-offset indexing would make backward materialise K full-size zero grads.
    offsets, in_all, out_all, sizes = kmap._pair_lists()
    weights = kernel.unbind(0)
    if kmap.identity_offset is not None:
        out = feats @ weights[kmap.identity_offset]
    else:
        out = feats.new_zeros(kmap.n_out, c_out)
    if offsets:
        gathered = feats.index_select(0, in_all).split(sizes)
        if torch.is_grad_enabled():
            msgs = torch.cat([chunk @ weights[k] for k, chunk in zip(offsets, gathered)])
            return out.index_add(0, out_all, msgs)
        # Without autograd (inference, and the final registration after TTA) the products go straight into one
        # buffer and the sum is in place: concatenating the messages copied all of them, ~20 % of an encode.
        # The same products and sum, so the same floats.
        msgs = feats.new_empty(in_all.shape[0], c_out)
        start = 0
        for k, chunk in zip(offsets, gathered):
            torch.mm(chunk, weights[k], out=msgs[start : start + chunk.shape[0]])
            start += chunk.shape[0]
        out.index_add_(0, out_all, msgs)
    return out


def _init_kernel(kernel: Tensor, fan_in: int) -> None:
    bound = 1.0 / math.sqrt(fan_in)
    nn.init.uniform_(kernel, -bound, bound)


class _SparseConvBase(nn.Module):
    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, stride: int, bias: bool, dimension: int
    ) -> None:
        super().__init__()
        _check_kernel_size(kernel_size)
        _check_dimension(dimension)
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.dimension = kernel_size, stride, dimension
        volume = kernel_size**dimension
        # MinkowskiEngine stores kernel-size-1 kernels 2-D, so official state dicts load unchanged.
        shape = (volume, in_channels, out_channels) if volume > 1 else (in_channels, out_channels)
        self.kernel = nn.Parameter(torch.empty(shape))
        self.bias = nn.Parameter(torch.empty(1, out_channels)) if bias else None
        # Uniform(+-1/sqrt(fan_in)) for kernel and bias, like MinkowskiEngine; a zero bias would leave voxels whose
        # inputs are all zero with a zero (un-normalisable) output.
        _init_kernel(self.kernel, in_channels * volume)
        if self.bias is not None:
            _init_kernel(self.bias, in_channels * volume)

    @property
    def kernel_volume(self) -> int:
        """Number of kernel offsets ``k^D``."""
        return self.kernel_size**self.dimension

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"bias={self.bias is not None}, dimension={self.dimension}"
        )

    def _check_input(self, x: SparseTensor) -> None:
        if x.coords.shape[1] != self.dimension:
            raise ValueError(
                f"{type(self).__name__} is {self.dimension}-D but the input has {x.coords.shape[1]}-D coordinates"
            )
        if x.feats.shape[1] != self.in_channels:
            raise ValueError(f"input has {x.feats.shape[1]} channels, expected {self.in_channels}")

    def _finish(self, out: Tensor, cache: CoordinateCache, stride: int) -> SparseTensor:
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor.from_cache(out, cache, stride)


class SparseConvolution(_SparseConvBase):
    """Sparse D-dimensional convolution (MinkowskiConvolution equivalent).

    Args:
        in_channels: input feature channels.
        out_channels: output feature channels.
        kernel_size: odd kernel edge ``k``; the parameter ``kernel`` is ``(k^D, in, out)`` (``(in, out)`` for
            ``k == 1``) in MinkowskiEngine's offset order (see the module docstring).
        stride: 1 keeps the coordinates; ``s > 1`` downsamples to ``floor(c / s)``.
        bias: add a learned ``(1, out)`` bias.
        dimension: coordinate dimension ``D`` (3 for point clouds, 6 for DGR / DHVR).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        bias: bool = False,
        dimension: int = 3,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, bias, dimension)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """``(N, in)`` features at tensor stride ``t`` -> ``(N', out)`` at stride ``t * stride``."""
        self._check_input(x)
        if self.stride == 1 and self.kernel_size == 1:
            return self._finish(x.feats @ self.kernel, x.cache, x.stride)
        if self.stride == 1:
            kmap = x.cache.kernel_map(x.stride, self.kernel_size)
        else:
            kmap = x.cache.down_map(x.stride, self.kernel_size, self.stride)
        return self._finish(sparse_conv(x.feats, self.kernel, kmap), x.cache, x.stride * self.stride)


class SparseConvolutionTranspose(_SparseConvBase):
    """Transposed sparse convolution (MinkowskiConvolutionTranspose equivalent) back onto the finer coordinates.

    Output sites are the cloud's existing coordinates at tensor stride ``t / stride`` (the set that was
    downsampled), not every site the kernel could reach, matching MinkowskiEngine's default.

    Args:
        in_channels: input feature channels.
        out_channels: output feature channels.
        kernel_size: odd kernel edge; ``kernel`` is ``(k^D, in, out)``.
        stride: upsampling factor (>= 2); the input tensor stride must be divisible by it.
        bias: add a learned ``(1, out)`` bias.
        dimension: coordinate dimension ``D``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 2,
        bias: bool = False,
        dimension: int = 3,
    ) -> None:
        if not isinstance(stride, int) or stride < 2:
            raise ValueError(f"a transposed convolution needs stride >= 2, got {stride!r}")
        super().__init__(in_channels, out_channels, kernel_size, stride, bias, dimension)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """``(N, in)`` features at tensor stride ``t`` -> ``(N', out)`` at stride ``t / stride``."""
        self._check_input(x)
        if x.stride % self.stride:
            raise ValueError(f"input tensor stride {x.stride} is not divisible by the upsampling stride {self.stride}")
        fine = x.stride // self.stride
        kmap = x.cache.up_map(fine, self.kernel_size, self.stride)
        return self._finish(sparse_conv(x.feats, self.kernel, kmap), x.cache, fine)


class SparseConv3d(SparseConvolution):
    """:class:`SparseConvolution` on 3-D coordinates (``kernel`` ``(k^3, in, out)``)."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, bias: bool = False
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, bias, dimension=3)


class SparseConvTranspose3d(SparseConvolutionTranspose):
    """:class:`SparseConvolutionTranspose` on 3-D coordinates."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 2, bias: bool = False
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, bias, dimension=3)


class SparseBatchNorm(nn.Module):
    """BatchNorm over the active sites (MinkowskiBatchNorm equivalent); the child is named ``bn`` so state-dict
    keys read ``<name>.bn.weight`` etc., like MinkowskiEngine's."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(self.bn(x.feats))


def swap_kernel_xz(kernel: Tensor) -> Tensor:
    """Convert a ``(k^3, in, out)`` kernel between x-fastest (MinkowskiEngine) and z-fastest offset order.

    Z-fastest layouts (``index = ax*k^2 + ay*k + az``, e.g. meshgrid ``'ij'``) differ from MinkowskiEngine's
    only by swapping the x and z axes; the operation is its own inverse. 2-D (kernel size 1) kernels pass through.
    """
    if kernel.dim() == 2:
        return kernel
    check_shape(kernel, ["K", "C_in", "C_out"], "kernel")
    k = round(kernel.shape[0] ** (1.0 / 3.0))
    if k**3 != kernel.shape[0]:
        raise ValueError(f"kernel has {kernel.shape[0]} offsets, which is not a cube k^3")
    cube = kernel.reshape(k, k, k, kernel.shape[1], kernel.shape[2])  # axes (az, ay, ax) for x-fastest
    return cube.permute(2, 1, 0, 3, 4).reshape(kernel.shape).contiguous()


# --------------------------------------------------------------------------------------------- voxelisation
@dataclass(frozen=True, eq=False)
class Voxelization:
    """Points quantised to voxels, with the cloud's coordinate cache.

    Attributes:
        cache: :class:`CoordinateCache` of the unique voxels (stride-1 coordinates ``cache.coords(1)``).
        point_to_voxel: ``(N,)`` int64, the voxel row of each input point.
        voxel_size: metres.
    """

    cache: CoordinateCache
    point_to_voxel: Tensor
    voxel_size: float

    @property
    def coords(self) -> Tensor:
        """``(M, 3)`` int64 unique voxel coordinates ``floor(p / voxel_size)``."""
        return self.cache.coords(1)

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])


def voxelize(points: Tensor, voxel_size: float) -> Voxelization:
    """Quantise points ``(N, 3)`` (metres) to voxels ``floor(p / voxel_size)`` and build a fresh cache.

    Raises:
        ValueError / TypeError: bad points (shape, dtype, NaN, empty), a non-positive voxel size, or coordinates
            more than 2**24 voxels (float32; 2**52 float64) from the origin (voxels would merge).
    """
    check_points(points, "points", min_points=1)
    check_voxel_range(points, voxel_size, "points")
    coords = torch.floor(points.detach() / voxel_size).to(torch.int64)
    uniq, inverse = unique_coordinates(coords)
    return Voxelization(CoordinateCache(uniq), inverse, float(voxel_size))


class _VoxelizationLRU:
    def __init__(self, maxsize: int) -> None:
        self.maxsize = maxsize
        self.entries: OrderedDict[tuple, tuple[Tensor, Voxelization]] = OrderedDict()
        self.lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, points: Tensor, voxel_size: float) -> Voxelization:
        key = (
            points.data_ptr(),
            tuple(points.shape),
            points.dtype,
            str(points.device),
            points._version,
            float(voxel_size),
        )
        with self.lock:
            hit = self.entries.get(key)
            # A freed tensor's address can be reused by a new tensor of the same shape; comparing the stored
            # copy makes the cache return maps only for identical values.
            if hit is not None and torch.equal(hit[0], points.detach()):
                self.entries.move_to_end(key)
                self.hits += 1
                return hit[1]
        vox = voxelize(points, voxel_size)
        with self.lock:
            self.misses += 1
            self.entries[key] = (points.detach().clone(), vox)
            self.entries.move_to_end(key)
            while len(self.entries) > self.maxsize:
                self.entries.popitem(last=False)
        return vox


_LRU = _VoxelizationLRU(VOXELIZATION_CACHE_SIZE)


def cached_voxelize(points: Tensor, voxel_size: float) -> Voxelization:
    """:func:`voxelize` with a small process-wide LRU, for callers that pass the same points tensor repeatedly.

    Rule: an entry is reused when the tensor has the same ``data_ptr``, shape, dtype, device, in-place
    version counter (``tensor._version``) and ``voxel_size`` *and* its values equal the stored copy. Any in-place
    edit, a new tensor (even with equal values), or another voxel size recomputes. At most
    :data:`VOXELIZATION_CACHE_SIZE` clouds are kept (least recently used evicted); entries hold index tensors
    and a copy of the points on their device. For full control keep the returned :class:`Voxelization` (its
    ``cache``) yourself and pass it explicitly.
    """
    check_points(points, "points", min_points=1)
    return _LRU.get(points, voxel_size)


def clear_voxelization_cache() -> None:
    """Drop every entry of the :func:`cached_voxelize` LRU (e.g. to free GPU memory)."""
    with _LRU.lock:
        _LRU.entries.clear()
        _LRU.hits = 0
        _LRU.misses = 0
