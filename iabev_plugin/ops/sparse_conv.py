"""Submanifold sparse 3D convolution in pure PyTorch (optional spconv backend).

A sparse 3D tensor is a set of N *active sites* with integer coordinates
``(b, z, y, x)`` in a grid of ``batch_size x (Z, Y, X)`` cells and features
``(N, C)``.  A *submanifold* convolution (Graham et al., "Submanifold sparse
convolutional networks") computes outputs only at the active sites and reads
only active inputs::

    out[i] = bias + sum_k W[k] @ in[j]     over kernel offsets k whose
             neighbour j = site(coords[i] + (k - centre) * dilation) is active

which equals ``F.conv3d(dense, W, padding=centre * dilation)`` of the densified
volume (zeros at inactive sites) read back at the active sites (a
cross-correlation, like every torch conv; the weight has conv3d's layout
``(C_out, C_in, KZ, KY, KX)``).

Algorithm (``backend='torch'``): a :class:`Rulebook` lists, for every kernel
offset, the (input site, output site) pairs.  Neighbours are found by
coordinate hashing without a hash table: every site gets the linear key
``((b * Z + z) * Y + y) * X + x``; the keys are sorted once and the key of
``coords + offset`` is looked up with ``torch.searchsorted``.  The convolution
is then gather-GEMM-scatter per offset (``index_select`` -> ``@ W[k]`` ->
``index_add_``) inside a custom autograd function that saves only the input
features and the weight and recomputes the gathers in backward, so autograd
memory is O(N * C) and never O(K * N * C).

Sites that form full *columns* along z (every active ``(b, y, x)`` has all
``z in [0, Z)``, the layout of a cost volume over depth hypotheses) get a
:class:`ColumnRulebook`: it stores the 2D (pixel) neighbour pairs only and
expands them along z per offset on the fly, so the rulebook costs O(P) for P
columns instead of O(K * P * Z).

``backend='dense'`` runs the same layer as a dense ``conv3d`` on the
densified volume (a reference); ``backend='spconv'`` uses
``spconv.pytorch.SubMConv3d`` (spconv 2.x; optional, ``pip install spconv``
for the CPU build, ``spconv-cu1xx`` for CUDA) with this module's weight, so
the three give the same numbers for the same parameters.  spconv's CPU build
(2.3.8) has a forward pass only: its backward queries the CUDA stream, so on
the CPU it is usable under ``torch.no_grad()`` and refused otherwise.
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ['SparseSites', 'Rulebook', 'ColumnRulebook', 'SubMConv3d',
           'submanifold_conv3d', 'SPARSE_CONV_BACKENDS', 'spconv_available']

SPARSE_CONV_BACKENDS = ('torch', 'dense', 'spconv')
_NUM_SPATIAL = 3

Triple = Tuple[int, int, int]


def _triple(value: Union[int, Sequence[int]], name: str) -> Triple:
    if isinstance(value, int):
        return (value,) * _NUM_SPATIAL
    value = tuple(int(v) for v in value)
    if len(value) != _NUM_SPATIAL:
        raise ValueError(f'{name}: expected an int or 3 ints, got {value}')
    return value  # type: ignore[return-value]


def spconv_available() -> bool:
    """Whether ``spconv.pytorch`` (spconv 2.x) can be imported."""
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        return False
    return True


def _import_spconv():
    try:
        import spconv.pytorch as spconv_pt
    except ImportError as exc:
        raise ImportError(
            "SubMConv3d(backend='spconv') needs spconv 2.x, which is not "
            "installed: `pip install spconv` (CPU build, tested with 2.3.8) "
            "or `pip install spconv-cu120` (CUDA); or use backend='torch' "
            f'(pure PyTorch, same numbers). Import error: {exc}') from exc
    return spconv_pt


def _kernel_offsets(kernel_size: Triple, dilation: Triple,
                    device) -> Tensor:
    """(K, 3) int64 offsets ``(k - centre) * dilation`` in conv3d's weight
    order (kz slowest, kx fastest)."""
    axes = [(torch.arange(k, device=device) - k // 2) * d
            for k, d in zip(kernel_size, dilation)]
    grid = torch.meshgrid(*axes, indexing='ij')
    return torch.stack([g.reshape(-1) for g in grid], -1)


def _lookup(sorted_keys: Tensor, order: Tensor, query: Tensor,
            valid: Tensor) -> Tuple[Tensor, Tensor]:
    """Positions of ``query`` keys among the sorted site keys.

    Returns (found (Q,) bool, site (Q,) int64 index of the site, garbage
    where not found)."""
    if sorted_keys.numel() == 0:
        return torch.zeros_like(valid), torch.zeros_like(query)
    pos = torch.searchsorted(sorted_keys, query)
    pos.clamp_(max=len(sorted_keys) - 1)
    found = valid & (sorted_keys[pos] == query)
    return found, order[pos]


class Rulebook:
    """Neighbour pairs of a submanifold convolution, CSR by kernel offset.

    ``pairs(k)`` gives ``(in_index, out_index)`` (M_k,) int64 for kernel offset
    ``k`` (conv3d weight order): output site ``out_index[m]`` reads input site
    ``in_index[m]``.  The centre offset is the identity and is not stored
    (``k == center``; :func:`submanifold_conv3d` handles it as one GEMM).
    """

    def __init__(self, num_sites: int, kernel_size: Triple, dilation: Triple,
                 in_index: Tensor, out_index: Tensor, ptr: Sequence[int]):
        self.num_sites = int(num_sites)
        self.kernel_size = kernel_size
        self.dilation = dilation
        self.num_offsets = math.prod(kernel_size)
        self.center = self.num_offsets // 2
        self.in_index = in_index
        self.out_index = out_index
        self.ptr = tuple(int(p) for p in ptr)

    def pairs(self, k: int) -> Tuple[Tensor, Tensor]:
        s, e = self.ptr[k], self.ptr[k + 1]
        return self.in_index[s:e], self.out_index[s:e]

    def num_pairs(self, k: int) -> int:
        return self.ptr[k + 1] - self.ptr[k]

    @property
    def nbytes(self) -> int:
        return (self.in_index.numel() * self.in_index.element_size()
                + self.out_index.numel() * self.out_index.element_size())

    @classmethod
    def build(cls, coords: Tensor, spatial_shape: Triple, batch_size: int,
              kernel_size: Triple, dilation: Triple) -> 'Rulebook':
        """Pairs of arbitrary active sites by sort + searchsorted."""
        n = coords.shape[0]
        device = coords.device
        dims = torch.tensor(spatial_shape, device=device)
        keys = _linear_key(coords, spatial_shape)
        sorted_keys, order = torch.sort(keys)
        site = torch.arange(n, device=device)
        ins: List[Tensor] = []
        outs: List[Tensor] = []
        ptr = [0]
        offsets = _kernel_offsets(kernel_size, dilation, device)
        center = len(offsets) // 2
        for k, off in enumerate(offsets):
            if k != center and n:
                nb = coords[:, 1:] + off
                valid = ((nb >= 0) & (nb < dims)).all(1)
                query = _linear_key(torch.cat([coords[:, :1], nb], 1),
                                    spatial_shape)
                found, src = _lookup(sorted_keys, order, query, valid)
                ins.append(src[found])
                outs.append(site[found])
                ptr.append(ptr[-1] + len(ins[-1]))
            else:
                ptr.append(ptr[-1])
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        return cls(n, kernel_size, dilation,
                   torch.cat(ins) if ins else empty,
                   torch.cat(outs) if outs else empty, ptr)


class ColumnRulebook(Rulebook):
    """Rulebook of sites that form full columns along z.

    Site ``p * Z + z`` is column ``p`` (at ``(b, y, x) = columns[p]``) at depth
    index ``z``.  Only the 2D neighbour pairs of the columns are stored, one
    list per ``(ky, kx)``; ``pairs(k)`` expands them along z for the offset's
    ``dz`` (outputs at ``z`` with ``0 <= z + dz < Z``).
    """

    def __init__(self, num_columns: int, depth: int, kernel_size: Triple,
                 dilation: Triple, col_in: Tensor, col_out: Tensor,
                 col_ptr: Sequence[int]):
        self.num_columns = int(num_columns)
        self.depth = int(depth)
        super().__init__(num_columns * depth, kernel_size, dilation,
                         col_in, col_out, col_ptr)
        self._k2d = kernel_size[1] * kernel_size[2]

    def _dz(self, k: int) -> int:
        kz = k // self._k2d
        return (kz - self.kernel_size[0] // 2) * self.dilation[0]

    def pairs(self, k: int) -> Tuple[Tensor, Tensor]:
        k2 = k % self._k2d
        s, e = self.ptr[k2], self.ptr[k2 + 1]
        col_in, col_out = self.in_index[s:e], self.out_index[s:e]
        dz = self._dz(k)
        z = torch.arange(max(0, -dz), min(self.depth, self.depth - dz),
                         device=col_in.device)
        out_index = (col_out[:, None] * self.depth + z).reshape(-1)
        in_index = (col_in[:, None] * self.depth + (z + dz)).reshape(-1)
        return in_index, out_index

    def num_pairs(self, k: int) -> int:
        k2 = k % self._k2d
        dz = self._dz(k)
        return (self.ptr[k2 + 1] - self.ptr[k2]) * max(0, self.depth - abs(dz))

    @classmethod
    def build_columns(cls, columns: Tensor, depth: int,
                      spatial_hw: Tuple[int, int], kernel_size: Triple,
                      dilation: Triple) -> 'ColumnRulebook':
        """Pairs from the (P, 3) ``(b, y, x)`` columns (2D hashing), all
        ``K2 = KY * KX`` offsets in one lookup: pairs of offset ``k`` in
        increasing output column order."""
        p = columns.shape[0]
        device = columns.device
        h, w = spatial_hw
        dims = torch.tensor(spatial_hw, device=device)
        keys = (columns[:, 0] * h + columns[:, 1]) * w + columns[:, 2]
        sorted_keys, order = torch.sort(keys)
        offsets = _kernel_offsets((1,) + kernel_size[1:], (1,) + dilation[1:],
                                  device)[:, 1:]                 # (K2, 2)
        nb = columns[None, :, 1:] + offsets[:, None]             # (K2, P, 2)
        valid = ((nb >= 0) & (nb < dims)).all(-1)                # (K2, P)
        query = (columns[None, :, 0] * h + nb[..., 0]) * w + nb[..., 1]
        found, src = _lookup(sorted_keys, order, query.reshape(-1),
                             valid.reshape(-1))
        k, col_out = found.view(len(offsets), p).nonzero(as_tuple=True)
        col_in = src.view(len(offsets), p)[k, col_out]
        counts = torch.bincount(k, minlength=len(offsets))
        ptr = [0] + torch.cumsum(counts, 0).tolist()
        return cls(p, depth, kernel_size, dilation, col_in, col_out, ptr)


def _linear_key(coords: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    z, y, x = spatial_shape
    return ((coords[:, 0] * z + coords[:, 1]) * y + coords[:, 2]) * x \
        + coords[:, 3]


class SparseSites:
    """Active sites of a batch of sparse 3D grids (coordinates + caches).

    Args:
        coords: (N, 4) int64 ``(b, z, y, x)``, unique, inside the grid
            (None only from :meth:`from_columns`).
        spatial_shape: ``(Z, Y, X)``.
        batch_size: number of grids B (``0 <= b < B``).
        validate: check range and uniqueness (syncs with the device).

    Build with :meth:`from_columns` for full columns along z (cost volumes);
    rulebooks, dense indices and spconv tensors are built once per
    (kernel, dilation) and shared by every layer that uses these sites.
    """

    def __init__(self, coords: Optional[Tensor], spatial_shape: Sequence[int],
                 batch_size: int, validate: bool = True):
        if coords is not None and (coords.dim() != 2 or coords.shape[1] != 4):
            raise ValueError(f'SparseSites.coords: expected (N, 4) (b, z, y, '
                             f'x), got {tuple(coords.shape)}')
        self._coords = None if coords is None else coords.long()
        self.spatial_shape: Triple = _triple(spatial_shape, 'spatial_shape')
        self.batch_size = int(batch_size)
        self._columns: Optional[Tensor] = None
        self._cache: Dict[tuple, object] = {}
        if validate and coords is not None and len(coords):
            self._validate(self._coords)

    def _validate(self, coords: Tensor) -> None:
        hi = torch.tensor((self.batch_size,) + self.spatial_shape,
                          device=coords.device)
        if bool(((coords < 0) | (coords >= hi)).any()):
            raise ValueError(f'SparseSites.coords: expected 0 <= (b, z, y, x) '
                             f'< {tuple(hi.tolist())}')
        keys = _linear_key(coords, self.spatial_shape)
        if len(torch.unique(keys)) != len(keys):
            raise ValueError('SparseSites.coords: duplicate sites')

    @property
    def coords(self) -> Tensor:
        """(N, 4) int64 ``(b, z, y, x)`` (built on first use for column
        sites, whose pure-PyTorch convolution never needs it)."""
        if self._coords is None:
            cols, depth = self._columns, self.spatial_shape[0]
            p = cols.shape[0]
            z = torch.arange(depth, device=cols.device)
            self._coords = torch.stack([
                cols[:, 0, None].expand(p, depth), z.expand(p, depth),
                cols[:, 1, None].expand(p, depth),
                cols[:, 2, None].expand(p, depth)], -1).reshape(-1, 4)
        return self._coords

    @classmethod
    def from_columns(cls, columns: Tensor, depth: int,
                     spatial_hw: Sequence[int], batch_size: int,
                     validate: bool = True) -> 'SparseSites':
        """Sites ``p * depth + z`` = column ``p`` (``(b, y, x) =
        columns[p]``, (P, 3) int64, unique) at ``z in [0, depth)``."""
        if columns.dim() != 2 or columns.shape[1] != 3:
            raise ValueError(f'SparseSites.from_columns: columns expected '
                             f'(P, 3) (b, y, x), got {tuple(columns.shape)}')
        columns = columns.long()
        sites = cls(None, (depth,) + tuple(spatial_hw), batch_size)
        sites._columns = columns
        if validate and len(columns):
            hi = torch.tensor((batch_size,) + tuple(spatial_hw),
                              device=columns.device)
            if bool(((columns < 0) | (columns >= hi)).any()):
                raise ValueError(f'SparseSites.from_columns: expected 0 <= '
                                 f'(b, y, x) < {tuple(hi.tolist())}')
            keys = (columns[:, 0] * spatial_hw[0] + columns[:, 1]) \
                * spatial_hw[1] + columns[:, 2]
            if len(torch.unique(keys)) != len(keys):
                raise ValueError('SparseSites.from_columns: duplicate columns')
        return sites

    @property
    def num_sites(self) -> int:
        if self._coords is None:
            return self._columns.shape[0] * self.spatial_shape[0]
        return self._coords.shape[0]

    def rulebook(self, kernel_size: Triple, dilation: Triple) -> Rulebook:
        key = ('rulebook', kernel_size, dilation)
        if key not in self._cache:
            if self._columns is not None:
                self._cache[key] = ColumnRulebook.build_columns(
                    self._columns, self.spatial_shape[0],
                    self.spatial_shape[1:], kernel_size, dilation)
            else:
                self._cache[key] = Rulebook.build(
                    self.coords, self.spatial_shape, self.batch_size,
                    kernel_size, dilation)
        return self._cache[key]  # type: ignore[return-value]

    def dense_index(self) -> Tensor:
        """(N,) flat index of every site into ``(B, Z, Y, X)``."""
        key = ('dense_index',)
        if key not in self._cache:
            self._cache[key] = _linear_key(self.coords, self.spatial_shape)
        return self._cache[key]  # type: ignore[return-value]

    def densify(self, features: Tensor) -> Tensor:
        """(N, C) -> (B, C, Z, Y, X), zeros at inactive cells."""
        c = features.shape[1]
        flat = features.new_zeros(
            (self.batch_size * math.prod(self.spatial_shape), c))
        flat = flat.index_copy(0, self.dense_index(), features)
        return flat.view(self.batch_size, *self.spatial_shape, c).permute(
            0, 4, 1, 2, 3)

    def gather_dense(self, volume: Tensor) -> Tensor:
        """(B, C, Z, Y, X) -> (N, C) at the active sites."""
        c = volume.shape[1]
        flat = volume.permute(0, 2, 3, 4, 1).reshape(-1, c)
        return flat.index_select(0, self.dense_index())

    def spconv_tensor(self, features: Tensor):
        """A ``spconv.pytorch.SparseConvTensor`` over these sites whose
        ``indice_dict`` persists, so layers with one ``indice_key`` share
        their rulebook."""
        spconv_pt = _import_spconv()
        key = ('spconv_indices',)
        if key not in self._cache:
            self._cache[key] = (self.coords.int().contiguous(), {})
        indices, indice_dict = self._cache[key]  # type: ignore[misc]
        tensor = spconv_pt.SparseConvTensor(
            features, indices, list(self.spatial_shape), self.batch_size)
        tensor.indice_dict = indice_dict
        return tensor


def _subm_forward(features: Tensor, weight: Tensor,
                  rulebook: Rulebook) -> Tensor:
    w = weight.flatten(2).permute(2, 1, 0)              # (K, C_in, C_out)
    out = features.new_zeros((features.shape[0], weight.shape[0]))
    for k in range(rulebook.num_offsets):
        if k == rulebook.center:
            out.addmm_(features, w[k])
            continue
        if rulebook.num_pairs(k) == 0:
            continue
        src, dst = rulebook.pairs(k)
        out.index_add_(0, dst, features.index_select(0, src) @ w[k])
    return out


def _column_layout(rb: 'ColumnRulebook', weight: Tensor):
    """Weight per 2D offset for the column path: (K2, C_in, KZ * C_out),
    ``w2[k2][:, kz * C_out + o] = weight[o, :, kz, ky, kx]``, and the z
    shifts ``dz`` of the kz slices."""
    c_out, c_in, kz = weight.shape[:3]
    w2 = weight.permute(3, 4, 1, 2, 0).reshape(-1, c_in, kz * c_out)
    dzs = [(i - kz // 2) * rb.dilation[0] for i in range(kz)]
    return w2, dzs


def _column_forward(features: Tensor, weight: Tensor,
                    rb: 'ColumnRulebook') -> Tensor:
    """Submanifold conv of column sites, one gather-GEMM-scatter per 2D
    offset (9 for a 3x3x3 kernel instead of 26 per-site offsets).

    Column rows ``(Z * C)`` are gathered whole; the GEMM computes all kz
    slices of the kernel at once into ``A`` (P, Z, KZ, C_out), and the z
    shifts are applied once at the end::

        out[p, z] = sum_kz A[p, z + dz_kz, kz]   (0 <= z + dz_kz < Z)

    features (N, C_in), ``N = P * Z`` (site ``p * Z + z``) -> (N, C_out).
    """
    p, z, c_in = rb.num_columns, rb.depth, features.shape[1]
    c_out, kz = weight.shape[0], weight.shape[2]
    w2, dzs = _column_layout(rb, weight)
    acc = features.new_zeros((p, z * kz * c_out))
    for k2 in range(len(w2)):
        s, e = rb.ptr[k2], rb.ptr[k2 + 1]
        if k2 == len(w2) // 2:                  # (0, 0): every column itself
            acc.view(p * z, kz * c_out).addmm_(features, w2[k2])
            continue
        if s == e:
            continue
        col_in, col_out = rb.in_index[s:e], rb.out_index[s:e]
        x = features.view(p, z * c_in).index_select(0, col_in)
        acc.index_add_(0, col_out,
                       (x.view(-1, c_in) @ w2[k2]).view(e - s, -1))
    acc = acc.view(p, z, kz, c_out)
    out = features.new_zeros((p, z, c_out))
    for i, dz in enumerate(dzs):
        if abs(dz) < z:
            out[:, max(0, -dz):z - max(0, dz)] += \
                acc[:, max(0, dz):z - max(0, -dz), i]
    return out.view(p * z, c_out)


def _column_backward(features: Tensor, weight: Tensor, rb: 'ColumnRulebook',
                     grad_out: Tensor, need_x: bool, need_w: bool):
    """Gradients of :func:`_column_forward`: the z shifts of ``grad_out``
    give ``grad_A`` (P, Z, KZ, C_out), then per 2D offset
    ``grad_w2[k2] = x_k2^T @ grad_A[out]`` and
    ``grad_x[in] += grad_A[out] @ w2[k2]^T``."""
    p, z, c_in = rb.num_columns, rb.depth, features.shape[1]
    c_out, kz = weight.shape[0], weight.shape[2]
    w2, dzs = _column_layout(rb, weight)
    g_out = grad_out.view(p, z, c_out)
    g_acc = grad_out.new_zeros((p, z, kz, c_out))
    for i, dz in enumerate(dzs):
        if abs(dz) < z:
            g_acc[:, max(0, dz):z - max(0, -dz), i] = \
                g_out[:, max(0, -dz):z - max(0, dz)]
    g_acc = g_acc.view(p, z * kz * c_out)
    grad_x = torch.zeros_like(features) if need_x else None
    grad_w2 = torch.zeros_like(w2) if need_w else None
    for k2 in range(len(w2)):
        s, e = rb.ptr[k2], rb.ptr[k2 + 1]
        if k2 == len(w2) // 2:                  # (0, 0): every column itself
            g = g_acc.view(p * z, kz * c_out)
            if need_w:
                grad_w2[k2] = features.t() @ g
            if need_x:
                grad_x.addmm_(g, w2[k2].t())
            continue
        if s == e:
            continue
        col_in, col_out = rb.in_index[s:e], rb.out_index[s:e]
        g = g_acc.index_select(0, col_out).view(-1, kz * c_out)
        if need_w:
            x = features.view(p, z * c_in).index_select(0, col_in)
            grad_w2[k2] = x.view(-1, c_in).t() @ g
        if need_x:
            grad_x.view(p, z * c_in).index_add_(
                0, col_in, (g @ w2[k2].t()).view(e - s, z * c_in))
    if need_w:
        ky, kx = weight.shape[3:]
        grad_w2 = grad_w2.view(ky, kx, c_in, kz, c_out).permute(
            4, 2, 3, 0, 1).contiguous()
    return grad_x, grad_w2


class _SubMConvFunction(torch.autograd.Function):
    """out = sum_k scatter(gather(features, in_k) @ W_k, out_k); the backward
    recomputes the gathers instead of saving K gathered copies."""

    @staticmethod
    def forward(ctx, features: Tensor, weight: Tensor,
                rulebook: Rulebook) -> Tensor:
        # the GEMMs run in the inputs' dtype even inside torch.autocast
        with torch.autocast(features.device.type, enabled=False):
            if isinstance(rulebook, ColumnRulebook):
                out = _column_forward(features, weight, rulebook)
            else:
                out = _subm_forward(features, weight, rulebook)
        ctx.save_for_backward(features, weight)
        ctx.rulebook = rulebook
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        with torch.autocast(grad_out.device.type, enabled=False):
            return _SubMConvFunction._backward(ctx, grad_out)

    @staticmethod
    def _backward(ctx, grad_out: Tensor):
        features, weight = ctx.saved_tensors
        rulebook: Rulebook = ctx.rulebook
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if isinstance(rulebook, ColumnRulebook):
            return _column_backward(features, weight, rulebook,
                                    grad_out.contiguous(), need_x,
                                    need_w) + (None,)
        w = weight.flatten(2).permute(2, 1, 0)
        grad_out = grad_out.contiguous()
        grad_x = torch.zeros_like(features) if need_x else None
        grad_w = torch.zeros_like(w) if need_w else None
        for k in range(rulebook.num_offsets):
            if k == rulebook.center:
                if need_w:
                    grad_w[k] = features.t() @ grad_out
                if need_x:
                    grad_x.addmm_(grad_out, w[k].t())
                continue
            if rulebook.num_pairs(k) == 0:
                continue
            src, dst = rulebook.pairs(k)
            g = grad_out.index_select(0, dst)
            if need_w:
                grad_w[k] = features.index_select(0, src).t() @ g
            if need_x:
                grad_x.index_add_(0, src, g @ w[k].t())
        if need_w:
            grad_w = grad_w.permute(2, 1, 0).reshape(weight.shape)
        return grad_x, grad_w, None


def submanifold_conv3d(features: Tensor, sites: SparseSites, weight: Tensor,
                       bias: Optional[Tensor] = None, dilation: int = 1,
                       backend: str = 'torch') -> Tensor:
    """Submanifold 3D convolution of the features of ``sites``.

    Args:
        features: (N, C_in) features of the N active sites.
        sites: their :class:`SparseSites`.
        weight: (C_out, C_in, KZ, KY, KX), odd kernel sizes (conv3d layout).
        bias: optional (C_out,).
        dilation: int or 3 ints.
        backend: ``'torch'`` (rulebook gather-GEMM-scatter), ``'dense'``
            (conv3d of the densified volume) or ``'spconv'``.

    Returns:
        (N, C_out) output features at the same sites.
    """
    if features.dim() != 2 or features.shape[0] != sites.num_sites:
        raise ValueError(f'submanifold_conv3d: features expected '
                         f'({sites.num_sites}, C_in), got '
                         f'{tuple(features.shape)}')
    if weight.dim() != 5 or weight.shape[1] != features.shape[1]:
        raise ValueError(f'submanifold_conv3d: weight expected (C_out, '
                         f'{features.shape[1]}, KZ, KY, KX), got '
                         f'{tuple(weight.shape)}')
    kernel_size: Triple = tuple(weight.shape[2:])  # type: ignore[assignment]
    if any(k % 2 == 0 for k in kernel_size):
        raise ValueError(f'submanifold_conv3d: kernel sizes must be odd, got '
                         f'{kernel_size}')
    dil = _triple(dilation, 'dilation')
    if backend == 'torch':
        # one dtype for the GEMMs (under autocast the features arrive in
        # bfloat16 while the weight stays float32): the wider of the two
        dtype = torch.promote_types(features.dtype, weight.dtype)
        features, weight = features.to(dtype), weight.to(dtype)
        out = _SubMConvFunction.apply(features, weight,
                                      sites.rulebook(kernel_size, dil))
    elif backend == 'dense':
        padding = tuple(k // 2 * d for k, d in zip(kernel_size, dil))
        volume = F.conv3d(sites.densify(features), weight, None,
                          padding=padding, dilation=dil)
        out = sites.gather_dense(volume)
    elif backend == 'spconv':
        out = _spconv_forward(features, sites, weight, dil)
    else:
        raise ValueError(f'submanifold_conv3d: backend must be one of '
                         f'{SPARSE_CONV_BACKENDS}, got {backend!r}')
    if bias is not None:
        out = out + bias
    return out


# spconv modules are stateless apart from their parameters; one per shape.
_SPCONV_MODULES: Dict[tuple, nn.Module] = {}


def _spconv_forward(features: Tensor, sites: SparseSites, weight: Tensor,
                    dilation: Triple) -> Tensor:
    spconv_pt = _import_spconv()
    if features.device.type != 'cuda' and torch.is_grad_enabled() and (
            features.requires_grad or weight.requires_grad):
        # spconv 2.3.x's backward asks torch.cuda for the current stream even
        # for CPU tensors, which fails on a CPU-only torch: refuse up front.
        raise RuntimeError(
            "SubMConv3d(backend='spconv'): spconv has no CPU backward (its "
            'backward needs CUDA); train on a CUDA device, run the CPU '
            "forward under torch.no_grad(), or use backend='torch'")
    c_out, c_in = weight.shape[:2]
    kernel_size = tuple(weight.shape[2:])
    key = (c_in, c_out, kernel_size, dilation)
    if key not in _SPCONV_MODULES:
        _SPCONV_MODULES[key] = spconv_pt.SubMConv3d(
            c_in, c_out, kernel_size, dilation=dilation, bias=False,
            indice_key=f'iabev_subm_{kernel_size}_{dilation}')
    module = _SPCONV_MODULES[key]
    # spconv 2.x stores weights as (C_out, KZ, KY, KX, C_in); run its forward
    # with ours so that gradients reach this module's parameter.
    spconv_weight = weight.permute(0, 2, 3, 4, 1).contiguous()
    tensor = sites.spconv_tensor(features.contiguous())
    out = torch.func.functional_call(module, {'weight': spconv_weight},
                                     (tensor,))
    return out.features


class SubMConv3d(nn.Module):
    """Submanifold sparse 3D convolution layer.

    ``forward(features (N, C_in), sites: SparseSites) -> (N, C_out)``; the
    weight has ``nn.Conv3d``'s layout and initialisation, so a dense
    ``nn.Conv3d`` with the same state dict computes the same outputs on the
    densified volume.

    Args:
        in_channels, out_channels: C_in, C_out.
        kernel_size: odd int or 3 odd ints (z, y, x).
        dilation: int or 3 ints.
        bias: add a learnable bias.
        backend: ``'torch'`` | ``'dense'`` | ``'spconv'`` (see
            :func:`submanifold_conv3d`).  ``'spconv'`` raises ImportError at
            construction when spconv is missing.
    """

    def __init__(self, in_channels: int, out_channels: int,
                 kernel_size: Union[int, Sequence[int]] = 3,
                 dilation: Union[int, Sequence[int]] = 1, bias: bool = True,
                 backend: str = 'torch'):
        super().__init__()
        if backend not in SPARSE_CONV_BACKENDS:
            raise ValueError(f'SubMConv3d.backend: expected one of '
                             f'{SPARSE_CONV_BACKENDS}, got {backend!r}')
        if backend == 'spconv':
            _import_spconv()
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = _triple(kernel_size, 'kernel_size')
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f'SubMConv3d.kernel_size: must be odd, got '
                             f'{self.kernel_size}')
        self.dilation = _triple(dilation, 'dilation')
        self.backend = backend
        self.weight = nn.Parameter(
            torch.empty(out_channels, in_channels, *self.kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Conv3d's default initialisation
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.in_channels * math.prod(self.kernel_size)
            bound = 1 / math.sqrt(fan_in) if fan_in else 0
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, features: Tensor, sites: SparseSites) -> Tensor:
        return submanifold_conv3d(features, sites, self.weight, self.bias,
                                  self.dilation, self.backend)

    def extra_repr(self) -> str:
        return (f'{self.in_channels}, {self.out_channels}, kernel_size='
                f'{self.kernel_size}, dilation={self.dilation}, '
                f'backend={self.backend!r}')
