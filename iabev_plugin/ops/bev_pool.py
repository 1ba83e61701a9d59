"""BEV pooling (the "splat" of Lift-Splat-Shoot) as a sparse matrix product.

For P image pixels (all cameras, flattened), D depth bins and C context
channels, the LSS lift places ``depth[p, d] * context[p]`` at the frustum
point ``(p, d)``; the splat sums the points of every BEV voxel::

    out[v] = sum_{(p, d): voxel_index[p, d] == v} depth[p, d] * context[p]

That is ``out = S @ context`` with the sparse ``S`` of shape
``(num_voxels, P)``, ``S[v, p] = sum_{d: voxel_index[p, d] == v} depth[p, d]``.
The backward pass is two more sparse products::

    grad_context = S^T @ grad_out
    grad_depth[p, d] = <grad_out[voxel_index[p, d]], context[p]>

(the second is a sampled dense-dense product on the sparsity pattern of
``S^T``).  None of the three ever forms the ``(P * D, C)`` product that the
LSS "cumsum trick" and a plain ``index_add_`` materialise.

Structure of ``S``.  Its non-zeros are the distinct (pixel, voxel) pairs of
``voxel_index``.  A camera ray crosses a convex BEV cell in one contiguous
range of depth bins, so for real frustum geometry the pairs are the *runs* of
consecutive valid bins with one voxel: they come out of ``voxel_index``
pixel-major (the CSR form of ``S^T``) with no sort.  The CSR form of ``S``
(voxel-major, for the forward pass) needs one stable sort by voxel.  Inputs
where a pixel reaches a voxel in separate runs (random indices) are detected
and coalesced with ``torch.unique``, so every non-zero is one distinct pair on
every path.  Everything that depends on ``voxel_index`` only is a
:class:`BEVPoolPlan`; build one with :meth:`BEVPoolPlan.build` (or get one
from a :class:`BEVPoolPlanCache`) and pass ``plan=`` to reuse it while the
camera geometry does not change.

Backends: ``'sparse'`` uses ``torch.sparse`` CSR products (MKL on CPU,
cuSPARSE on CUDA); ``'scatter'`` uses chunked ``index_add_`` / gathers that
work on any device, with memory bounded by :data:`SCATTER_CHUNK_BYTES`.
``'auto'`` picks ``'sparse'`` on CPU and CUDA, ``'scatter'`` elsewhere.
"""
from __future__ import annotations

import hashlib
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import Hashable, Optional, Tuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ['bev_pool', 'BEVPoolPlan', 'BEVPoolPlanCache', 'geometry_key',
           'BACKENDS']

BACKENDS = ('auto', 'sparse', 'scatter')
# Device types whose torch.sparse CSR @ dense and sampled_addmm kernels exist.
_SPARSE_DEVICE_TYPES = ('cpu', 'cuda')
# Working-set bound of one chunk of the 'scatter' backend (two (rows, C)
# buffers), small enough to stay in cache and far below the (P*D, C) product.
SCATTER_CHUNK_BYTES = 4 << 20
_INT32_MAX = 2 ** 31 - 1
# torch warns once per process that sparse CSR is "beta"; the kernels used
# here (CSR @ dense, sampled_addmm) are long-standing, so the note is noise.
_CSR_BETA_WARNING = 'Sparse CSR tensor support is in beta state'


# --------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------
def _check_voxel_index(voxel_index: Tensor, num_voxels: int) -> None:
    if not isinstance(voxel_index, Tensor):
        raise ValueError(
            f'voxel_index must be a tensor of shape (P, D), got '
            f'{type(voxel_index).__name__}')
    if voxel_index.dim() != 2:
        raise ValueError(
            f'voxel_index must have shape (P, D), got '
            f'{tuple(voxel_index.shape)}')
    if voxel_index.dtype not in (torch.int64, torch.int32):
        raise ValueError(
            f'voxel_index must be an int64 (or int32) tensor, got '
            f'{voxel_index.dtype}')
    if isinstance(num_voxels, bool) or not isinstance(num_voxels, int) \
            or num_voxels < 0:
        raise ValueError(
            f'num_voxels must be a non-negative int, got {num_voxels!r}')
    if voxel_index.numel():
        lo, hi = torch.aminmax(voxel_index)
        lo, hi = int(lo), int(hi)
        if lo < -1 or hi >= num_voxels:
            raise ValueError(
                f'voxel_index values must lie in [-1, num_voxels) = '
                f'[-1, {num_voxels}), got [{lo}, {hi}]')


def _check_features(depth: Tensor, context: Tensor) -> None:
    for name, t in (('depth', depth), ('context', context)):
        if not isinstance(t, Tensor):
            raise ValueError(
                f'{name} must be a tensor, got {type(t).__name__}')
        if not t.is_floating_point():
            raise ValueError(
                f'{name} must be a floating-point tensor (float16, bfloat16, '
                f'float32 or float64), got {t.dtype}')
    if depth.dim() != 2:
        raise ValueError(
            f'depth must have shape (P, D), got {tuple(depth.shape)}')
    if context.dim() != 2 or context.shape[0] != depth.shape[0]:
        raise ValueError(
            f'context must have shape (P, C) = ({depth.shape[0]}, C) with the '
            f'P of depth {tuple(depth.shape)}, got {tuple(context.shape)}')
    if context.device != depth.device:
        raise ValueError(
            f'depth and context must be on one device, got {depth.device} '
            f'and {context.device}')


def _compute_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """float64 if any input is float64, else float32 (half types are
    accumulated in float32: no fp16 sparse kernels, and fp16 sums over
    hundreds of points lose too much)."""
    return torch.float64 if torch.float64 in dtypes else torch.float32


def _resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise ValueError(f'backend must be one of {BACKENDS}, got {backend!r}')
    if backend == 'auto':
        return 'sparse' if device.type in _SPARSE_DEVICE_TYPES else 'scatter'
    return backend


# --------------------------------------------------------------------------
# plan
# --------------------------------------------------------------------------
@dataclass(eq=False)
class BEVPoolPlan:
    """Everything :func:`bev_pool` derives from ``voxel_index`` alone.

    With K valid entries (``voxel_index >= 0``) and R non-zeros of ``S``
    (distinct (pixel, voxel) pairs, R <= K <= P * D).  Index tensors are
    int32 when every index fits, else int64.

    Attributes:
        num_points (int): P.
        num_bins (int): D.
        num_voxels (int): V, rows of the output.
        entry_index (Tensor): (K,) flat index ``p * D + d`` of each valid
            entry, pixel-major.
        entry_nz (Tensor): (K,) non-zero (pair) of each valid entry.
        has_duplicates (bool): K > R (some pair holds several bins).
        pix_crow (Tensor): (P + 1,) CSR row pointers of ``S^T`` (the
            non-zeros of pixel p are ``pix_crow[p]:pix_crow[p + 1]``).
        pix_col (Tensor): (R,) voxel of each non-zero, pixel-major.
        pix_row (Tensor): (R,) pixel of each non-zero, pixel-major.
        vox_crow (Tensor): (V + 1,) CSR row pointers of ``S``.
        vox_col (Tensor): (R,) pixel of each voxel-major slot (ascending
            within a voxel).
        vox_order (Tensor): (R,) pixel-major non-zero of each voxel-major
            slot.
    """

    num_points: int
    num_bins: int
    num_voxels: int
    entry_index: Tensor
    entry_nz: Tensor
    has_duplicates: bool
    pix_crow: Tensor
    pix_col: Tensor
    pix_row: Tensor
    vox_crow: Tensor
    vox_col: Tensor
    vox_order: Tensor

    @classmethod
    def build(cls, voxel_index: Tensor, num_voxels: int) -> 'BEVPoolPlan':
        """Plan for ``voxel_index`` (P, D) int64 with -1 = outside the grid,
        on the device of ``voxel_index``."""
        _check_voxel_index(voxel_index, num_voxels)
        num_points, num_bins = voxel_index.shape
        device = voxel_index.device
        index_dtype = (torch.int32 if max(num_points * num_bins + 1,
                                          num_voxels + 1) <= _INT32_MAX
                       else torch.int64)
        vi = voxel_index
        valid = vi >= 0
        starts = valid.clone()
        starts[:, 1:] &= vi[:, 1:] != vi[:, :-1]
        entry_index = valid.view(-1).nonzero().squeeze(1).to(index_dtype)
        del valid
        run_pos = starts.view(-1).nonzero().squeeze(1)
        # Runs are contiguous among the valid entries (pixel-major), so the
        # run of an entry is the running count of run starts.
        entry_nz = starts.view(-1)[entry_index].cumsum(0, dtype=index_dtype)
        entry_nz -= 1
        del starts
        pix_col = vi.view(-1)[run_pos].to(index_dtype)
        pix_row = torch.div(run_pos, num_bins,
                            rounding_mode='floor').to(index_dtype)
        del run_pos
        # Stable sort keeps the pixels of one voxel ascending (sorted CSR).
        vox_voxel, vox_order = torch.sort(pix_col, stable=True)
        vox_col = pix_row[vox_order]
        # Sorted by (voxel, pixel): a pair split over several runs shows up
        # as equal neighbours.  Off CPU the vendor kernels get the canonical
        # form (unique pairs, sorted columns) in any case.
        split_pairs = device.type != 'cpu' or bool(
            ((vox_voxel[1:] == vox_voxel[:-1])
             & (vox_col[1:] == vox_col[:-1])).any())
        del vox_voxel
        if split_pairs:
            pair = pix_row.long() * num_voxels + pix_col.long()
            pair, inverse = torch.unique(pair, sorted=True,
                                         return_inverse=True)
            entry_nz = inverse.to(index_dtype)[entry_nz.long()]
            pix_row = torch.div(pair, num_voxels,
                                rounding_mode='floor').to(index_dtype)
            pix_col = (pair % num_voxels).to(index_dtype)
            del pair, inverse
            _, vox_order = torch.sort(pix_col, stable=True)
            vox_col = pix_row[vox_order]
        nnz = pix_col.numel()
        has_duplicates = nnz < entry_index.numel()
        pix_crow = torch.zeros(num_points + 1, dtype=index_dtype,
                               device=device)
        vox_crow = torch.zeros(num_voxels + 1, dtype=index_dtype,
                               device=device)
        if nnz:
            torch.cumsum(torch.bincount(pix_row, minlength=num_points), 0,
                         out=pix_crow[1:])
            torch.cumsum(torch.bincount(pix_col, minlength=num_voxels), 0,
                         out=vox_crow[1:])
        return cls(num_points=num_points, num_bins=num_bins,
                   num_voxels=num_voxels,
                   entry_index=entry_index,
                   entry_nz=entry_nz, has_duplicates=has_duplicates,
                   pix_crow=pix_crow, pix_col=pix_col, pix_row=pix_row,
                   vox_crow=vox_crow, vox_col=vox_col,
                   vox_order=vox_order.to(index_dtype))

    @property
    def nnz(self) -> int:
        """R, the number of non-zeros of ``S`` (distinct (pixel, voxel)
        pairs)."""
        return self.pix_col.numel()

    @property
    def num_valid(self) -> int:
        """K, the number of entries with ``voxel_index >= 0``."""
        return self.entry_index.numel()

    @property
    def device(self) -> torch.device:
        return self.pix_crow.device

    @property
    def nbytes(self) -> int:
        """Memory held by the plan's tensors."""
        return sum(t.numel() * t.element_size() for t in self._tensors())

    def _tensors(self) -> Tuple[Tensor, ...]:
        return (self.entry_index, self.entry_nz, self.pix_crow, self.pix_col,
                self.pix_row, self.vox_crow, self.vox_col, self.vox_order)

    def to(self, device) -> 'BEVPoolPlan':
        """The same plan with its tensors on ``device``."""
        (entry_index, entry_nz, pix_crow, pix_col, pix_row, vox_crow,
         vox_col, vox_order) = (t.to(device) for t in self._tensors())
        return BEVPoolPlan(
            num_points=self.num_points, num_bins=self.num_bins,
            num_voxels=self.num_voxels, entry_index=entry_index,
            entry_nz=entry_nz, has_duplicates=self.has_duplicates,
            pix_crow=pix_crow, pix_col=pix_col, pix_row=pix_row,
            vox_crow=vox_crow, vox_col=vox_col, vox_order=vox_order)

    def matches(self, voxel_index: Tensor, num_voxels: int) -> bool:
        """Whether this plan was built from exactly ``voxel_index`` (full
        content comparison; costs about one pass over ``voxel_index``)."""
        if (tuple(voxel_index.shape) != (self.num_points, self.num_bins)
                or num_voxels != self.num_voxels):
            return False
        return torch.equal(self.to_voxel_index().to(voxel_index.device),
                           voxel_index.long())

    def to_voxel_index(self) -> Tensor:
        """Rebuild the (P, D) int64 ``voxel_index`` the plan encodes."""
        out = torch.full((self.num_points * self.num_bins,), -1,
                         dtype=torch.int64, device=self.device)
        out[self.entry_index.long()] = self.pix_col.long()[
            self.entry_nz.long()]
        return out.view(self.num_points, self.num_bins)

    # -- sparse matrices ---------------------------------------------------
    def _csr(self, crow: Tensor, col: Tensor, values: Tensor,
             shape: Tuple[int, int]) -> Tensor:
        with warnings.catch_warnings():
            warnings.filterwarnings('ignore', message=_CSR_BETA_WARNING)
            return torch.sparse_csr_tensor(crow, col, values, shape,
                                           check_invariants=False)

    def voxel_matrix(self, nz_weight: Tensor) -> Tensor:
        """``S`` (V, P) in CSR from the (R,) pixel-major non-zero values."""
        return self._csr(self.vox_crow, self.vox_col,
                         nz_weight[self.vox_order],
                         (self.num_voxels, self.num_points))

    def pixel_matrix(self, nz_weight: Tensor) -> Tensor:
        """``S^T`` (P, V) in CSR from the (R,) pixel-major non-zero values."""
        return self._csr(self.pix_crow, self.pix_col, nz_weight,
                         (self.num_points, self.num_voxels))

    def nz_weight(self, depth: Tensor) -> Tensor:
        """(R,) sum of ``depth`` (P, D) over the bins of each non-zero."""
        valid_depth = depth.reshape(-1)[self.entry_index]
        if not self.has_duplicates:
            return valid_depth
        return valid_depth.new_zeros(self.nnz).index_add_(
            0, self.entry_nz, valid_depth)

    def scatter_nz(self, nz_values: Tensor) -> Tensor:
        """(P, D) tensor with ``nz_values[n]`` at every entry of non-zero n
        and 0 at invalid entries."""
        out = nz_values.new_zeros(self.num_points * self.num_bins)
        if self.num_valid:
            out[self.entry_index] = nz_values[self.entry_nz]
        return out.view(self.num_points, self.num_bins)


# --------------------------------------------------------------------------
# kernels (compute dtype, no autograd)
# --------------------------------------------------------------------------
def _chunk_rows(channels: int, element_size: int) -> int:
    return max(1, SCATTER_CHUNK_BYTES // (2 * max(channels, 1) * element_size))


def _sparse_mm_into(out: Tensor, sparse: Tensor, dense: Tensor) -> Tensor:
    """``out = sparse @ dense`` written in place: ``torch.sparse.mm``
    allocates a second output-sized buffer on CPU (5 MB at the R50 shape)."""
    return torch.addmm(out, sparse, dense, beta=0.0, out=out)


def _pool_forward(plan: BEVPoolPlan, nz_weight: Tensor, context: Tensor,
                  backend: str) -> Tensor:
    """(V, C) = S @ context."""
    num_channels = context.shape[1]
    if plan.nnz == 0 or num_channels == 0:
        return context.new_zeros(plan.num_voxels, num_channels)
    out = context.new_zeros(plan.num_voxels, num_channels)
    if backend == 'sparse':
        return _sparse_mm_into(out, plan.voxel_matrix(nz_weight), context)
    step = _chunk_rows(num_channels, context.element_size())
    for i in range(0, plan.nnz, step):
        rows = plan.pix_row[i:i + step]
        out.index_add_(0, plan.pix_col[i:i + step],
                       context[rows] * nz_weight[i:i + step, None])
    return out


def _grad_context(plan: BEVPoolPlan, nz_weight: Tensor, grad_out: Tensor,
                  backend: str) -> Tensor:
    """(P, C) = S^T @ grad_out."""
    num_channels = grad_out.shape[1]
    if plan.nnz == 0 or num_channels == 0:
        return grad_out.new_zeros(plan.num_points, num_channels)
    out = grad_out.new_zeros(plan.num_points, num_channels)
    if backend == 'sparse':
        return _sparse_mm_into(out, plan.pixel_matrix(nz_weight), grad_out)
    step = _chunk_rows(num_channels, grad_out.element_size())
    for i in range(0, plan.nnz, step):
        out.index_add_(0, plan.pix_row[i:i + step],
                       grad_out[plan.pix_col[i:i + step]]
                       * nz_weight[i:i + step, None])
    return out


def _grad_nz_weight(plan: BEVPoolPlan, context: Tensor, grad_out: Tensor,
                     backend: str) -> Tensor:
    """(R,) <grad_out[voxel of n], context[pixel of n]> per non-zero n."""
    if plan.nnz == 0:
        return context.new_zeros(0)
    if context.shape[1] == 0:
        return context.new_zeros(plan.nnz)
    if backend == 'sparse':
        # Only the sparsity pattern of S^T matters (beta=0 ignores values).
        pattern = plan.pixel_matrix(context.new_zeros(plan.nnz))
        return torch.sparse.sampled_addmm(pattern, context, grad_out.t(),
                                          beta=0.0).values()
    out = context.new_empty(plan.nnz)
    step = _chunk_rows(context.shape[1], context.element_size())
    for i in range(0, plan.nnz, step):
        out[i:i + step] = (grad_out[plan.pix_col[i:i + step]]
                           * context[plan.pix_row[i:i + step]]).sum(1)
    return out


class _BEVPoolFunction(torch.autograd.Function):
    """Autograd wrapper; inputs already cast to the compute dtype."""

    @staticmethod
    def forward(ctx, depth: Tensor, context: Tensor, plan: BEVPoolPlan,
                backend: str) -> Tensor:
        nz_weight = plan.nz_weight(depth)
        out = _pool_forward(plan, nz_weight, context, backend)
        ctx.plan = plan
        ctx.backend = backend
        ctx.save_for_backward(nz_weight, context)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        nz_weight, context = ctx.saved_tensors
        plan, backend = ctx.plan, ctx.backend
        grad_out = grad_out.contiguous()
        grad_depth = grad_context = None
        if ctx.needs_input_grad[0]:
            grad_depth = plan.scatter_nz(
                _grad_nz_weight(plan, context, grad_out, backend))
        if ctx.needs_input_grad[1]:
            grad_context = _grad_context(plan, nz_weight, grad_out, backend)
        return grad_depth, grad_context, None, None


# --------------------------------------------------------------------------
# public op
# --------------------------------------------------------------------------
def bev_pool(depth: Tensor,
             context: Tensor,
             voxel_index: Optional[Tensor] = None,
             num_voxels: Optional[int] = None,
             *,
             plan: Optional[BEVPoolPlan] = None,
             backend: str = 'auto') -> Tensor:
    """Sum the lifted frustum features of every BEV voxel.

    ``out[v] = sum over (p, d) with voxel_index[p, d] == v of
    depth[p, d] * context[p]``, differentiable in ``depth`` and ``context``.

    Args:
        depth (Tensor): (P, D) depth weights of the P pixels (all cameras and
            samples flattened) over the D depth bins.
        context (Tensor): (P, C) context features of the pixels.
        voxel_index (Tensor, optional): (P, D) int64 flat voxel of frustum
            point (p, d), -1 outside the grid.  For a batch, offset sample b
            by ``b * voxels_per_sample``.  May be omitted when ``plan`` is
            given.
        num_voxels (int, optional): V, rows of the output (taken from
            ``plan`` if omitted).
        plan (BEVPoolPlan, optional): precomputed structure of
            ``voxel_index`` (:meth:`BEVPoolPlan.build`); reused as is, so it
            must come from the same ``voxel_index`` (only shapes are
            checked; :meth:`BEVPoolPlan.matches` checks content).
        backend (str): 'auto', 'sparse' or 'scatter' (see module doc).

    Returns:
        Tensor: (V, C) in the promoted dtype of ``depth`` and ``context``;
        accumulated in float32 (float64 if an input is float64).
    """
    _check_features(depth, context)
    num_points, num_bins = depth.shape
    if plan is None:
        if voxel_index is None or num_voxels is None:
            raise ValueError(
                'bev_pool needs voxel_index (P, D) and num_voxels, or plan')
        if not isinstance(voxel_index, Tensor):
            raise ValueError(
                f'voxel_index must be a tensor of shape (P, D), got '
                f'{type(voxel_index).__name__}')
        if tuple(voxel_index.shape) != (num_points, num_bins):
            raise ValueError(
                f'voxel_index must have shape (P, D) = '
                f'({num_points}, {num_bins}) like depth, got '
                f'{tuple(voxel_index.shape)}')
        if voxel_index.device != depth.device:
            raise ValueError(
                f'voxel_index must be on the device of depth '
                f'({depth.device}), got {voxel_index.device}')
        plan = BEVPoolPlan.build(voxel_index, num_voxels)
    else:
        if (plan.num_points, plan.num_bins) != (num_points, num_bins):
            raise ValueError(
                f'plan was built for depth of shape (P, D) = '
                f'({plan.num_points}, {plan.num_bins}), got depth '
                f'{tuple(depth.shape)}')
        if voxel_index is not None and \
                tuple(voxel_index.shape) != (num_points, num_bins):
            raise ValueError(
                f'voxel_index must have shape (P, D) = '
                f'({num_points}, {num_bins}) like depth and plan, got '
                f'{tuple(voxel_index.shape)}')
        if num_voxels is not None and num_voxels != plan.num_voxels:
            raise ValueError(
                f'num_voxels={num_voxels} differs from the plan '
                f'({plan.num_voxels})')
        if plan.device != depth.device:
            raise ValueError(
                f'plan is on {plan.device}, inputs on {depth.device}; use '
                f'plan.to(device)')
    backend = _resolve_backend(backend, depth.device)
    out_dtype = torch.promote_types(depth.dtype, context.dtype)
    compute_dtype = _compute_dtype(depth.dtype, context.dtype)
    out = _BEVPoolFunction.apply(depth.to(compute_dtype),
                                 context.to(compute_dtype).contiguous(),
                                 plan, backend)
    return out.to(out_dtype)


# --------------------------------------------------------------------------
# plan cache
# --------------------------------------------------------------------------
def geometry_key(*tensors: Tensor) -> str:
    """Content hash of small tensors (e.g. the camera matrices that define
    ``voxel_index``), usable as the ``key`` of :meth:`BEVPoolPlanCache.get`."""
    digest = hashlib.blake2b(digest_size=16)
    for t in tensors:
        t = t.detach().cpu().contiguous()
        digest.update(f'{t.dtype}{tuple(t.shape)}'.encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


class BEVPoolPlanCache:
    """LRU cache of :class:`BEVPoolPlan` for static camera geometry.

    No model uses it: in training the voxel index changes every sample
    (augmentation, ego motion); it exists for fixed-calibration inference and
    export, where frame T's voxel index is the same every frame, so its plan
    is built once (the "cached plan" timing of the README).

    ``get(voxel_index, num_voxels)`` looks a plan up by a cheap fingerprint
    of ``voxel_index`` and confirms a hit by an exact comparison, so it is
    always correct (cost ~ one pass over ``voxel_index`` instead of a plan
    build).  ``get(..., key=geometry_key(cam2img, cam2lidar, ...))`` trusts
    the caller's key instead (no pass over ``voxel_index`` at all): use it
    only when the key determines ``voxel_index``.  A fingerprinted entry
    keeps a copy of its ``voxel_index`` (P * D * 8 bytes) for the check.

    Args:
        max_size (int): plans kept; the least recently used is dropped.
    """

    def __init__(self, max_size: int = 8) -> None:
        if max_size < 1:
            raise ValueError(f'max_size must be >= 1, got {max_size}')
        self.max_size = max_size
        # key -> (voxel_index kept for the exact check or None, plan)
        self._plans: OrderedDict = OrderedDict()
        self._weights: dict = {}
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._plans)

    def clear(self) -> None:
        self._plans.clear()

    def _fingerprint(self, voxel_index: Tensor) -> int:
        # Weighted sum with fixed odd pseudo-random weights (wrapping int64):
        # one fused pass; a collision only costs a rebuild (checked in get).
        flat = voxel_index.reshape(-1).long()
        wkey = (flat.numel(), str(flat.device))
        weights = self._weights.get(wkey)
        if weights is None:
            gen = torch.Generator().manual_seed(flat.numel())
            weights = (torch.randint(-2 ** 62, 2 ** 62, (flat.numel(),),
                                     generator=gen, dtype=torch.int64)
                       | 1).to(flat.device)
            self._weights = {wkey: weights}
        if not flat.numel():
            return 0
        if flat.device.type == 'cpu':        # fused, no temporary
            return int(torch.dot(flat, weights))
        return int((flat * weights).sum())   # integer dot is CPU-only

    def get(self, voxel_index: Tensor, num_voxels: int,
            key: Optional[Hashable] = None) -> BEVPoolPlan:
        """Plan of ``voxel_index`` (P, D), built (and its values checked)
        on a miss."""
        if not isinstance(voxel_index, Tensor) or voxel_index.dim() != 2:
            raise ValueError(
                f'voxel_index must be a (P, D) tensor, got '
                f'{getattr(voxel_index, "shape", type(voxel_index).__name__)}')
        head = (tuple(voxel_index.shape), num_voxels, voxel_index.dtype,
                str(voxel_index.device))
        verify = key is None
        full_key = head + ((('fingerprint', self._fingerprint(voxel_index))
                            if verify else ('key', key)),)
        entry = self._plans.get(full_key)
        if entry is not None:
            stored, plan = entry
            if stored is None or torch.equal(stored, voxel_index):
                self._plans.move_to_end(full_key)
                self.hits += 1
                return plan
        self.misses += 1
        plan = BEVPoolPlan.build(voxel_index, num_voxels)
        self._plans[full_key] = (voxel_index.clone() if verify else None, plan)
        self._plans.move_to_end(full_key)
        while len(self._plans) > self.max_size:
            self._plans.popitem(last=False)
        return plan
