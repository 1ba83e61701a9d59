"""BEV pooling with plain indexed ops, for graph exporters (ONNX).

:func:`~iabev_plugin.ops.bev_pool.bev_pool` builds a sparse CSR matrix from
``voxel_index`` (``torch.sparse_csr_tensor``, a stable sort, ``bincount``
with a data-dependent length) and multiplies through a custom autograd
function; none of that has an ONNX counterpart.  :func:`bev_pool_scatter`
computes the same sum with ops that every exporter knows::

    out[v] = sum_{(p, d): voxel_index[p, d] == v} depth[p, d] * context[p]

    prod  = depth[:, :, None] * context[:, None, :]        (P, D, C)
    index = voxel_index, with -1 sent to a dummy row V      (P, D)
    out   = zeros(V + 1, C).scatter_add(0, index, prod)[:V]

``scatter_add`` exports as ONNX ``ScatterElements(reduction='add')`` (opset
>= 16).  It materialises the (P * D, C) product that ``bev_pool`` avoids, so
it is the export path only (for the demo model: 1056 pixels x 56 bins x 32
channels = 7.6 MB per frame; BEVDepth R50: 151 MB).  It is differentiable
through autograd (``scatter_add``'s backward is a gather), and accumulates in
float32 like ``bev_pool`` (float64 if an input is float64); the sums are the
same up to float rounding (the order of the additions differs).
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ['bev_pool_scatter']


def bev_pool_scatter(depth: Tensor, context: Tensor, voxel_index: Tensor,
                     num_voxels: int) -> Tensor:
    """Sum the lifted frustum features of every BEV voxel (export path).

    Args:
        depth (Tensor): (P, D) depth weights of the P pixels (all cameras and
            samples flattened) over the D depth bins.
        context (Tensor): (P, C) context features of the pixels.
        voxel_index (Tensor): (P, D) int64 flat voxel of frustum point
            ``(p, d)``, -1 outside the grid (batch offsets included, as for
            ``bev_pool``).
        num_voxels (int): V, rows of the output.

    Returns:
        Tensor: (V, C) in the promoted dtype of ``depth`` and ``context``,
        equal to ``bev_pool(depth, context, voxel_index, num_voxels)`` up to
        float rounding.

    Unlike ``bev_pool`` this function checks only shapes (a range check of
    ``voxel_index`` would need its values, i.e. a host sync in a graph);
    values ``>= num_voxels`` land in the dropped dummy row or raise in the
    scatter.
    """
    if depth.dim() != 2 or context.dim() != 2:
        raise ValueError(f'bev_pool_scatter: depth (P, D) and context (P, C) '
                         f'expected, got {tuple(depth.shape)} and '
                         f'{tuple(context.shape)}')
    if context.shape[0] != depth.shape[0] or \
            tuple(voxel_index.shape) != tuple(depth.shape):
        raise ValueError(f'bev_pool_scatter: context (P, C) and voxel_index '
                         f'(P, D) must match depth {tuple(depth.shape)}, got '
                         f'{tuple(context.shape)} and '
                         f'{tuple(voxel_index.shape)}')
    channels = context.shape[1]
    out_dtype = torch.promote_types(depth.dtype, context.dtype)
    compute = torch.float64 if torch.float64 in (depth.dtype, context.dtype) \
        else torch.float32
    prod = depth.to(compute)[:, :, None] * context.to(compute)[:, None, :]
    index = torch.where(voxel_index >= 0, voxel_index,
                        torch.full_like(voxel_index, num_voxels))
    index = index.long().reshape(-1, 1).expand(-1, channels)
    out = prod.new_zeros((num_voxels + 1, channels))
    out = out.scatter_add(0, index, prod.reshape(-1, channels))
    return out[:num_voxels].to(out_dtype)
