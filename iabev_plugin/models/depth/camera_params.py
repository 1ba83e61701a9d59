"""The 27-number camera descriptor that makes BEVDepth's DepthNet camera-aware.

BEVDepth (``get_mlp_input``) feeds every camera's intrinsics, image
augmentation, camera-to-BEV-frame extrinsics and BEV augmentation to an MLP
whose output gates the depth and context features.  Here the numbers come from
the camera geometry bundle (docs/architecture.md); the frame BEVDepth calls
"sensor2ego" is our LiDAR frame (the BEV frame before ``bda``), so the
extrinsics are ``cam2lidar``.

Layout of the last dimension (``MLP_INPUT_DIM`` = 27), ``[r, c]`` = row r,
column c of the 4x4 matrix:

====  ===========================================================
0-3   cam2img  fx=[0,0], fy=[1,1], cx=[0,2], cy=[1,2]
4-9   img_aug  [0,0] [0,1] [0,3] [1,0] [1,1] [1,3]  (2x2 linear part + shift)
10-14 bda      [0,0] [0,1] [1,0] [1,1] [2,2]
15-26 cam2lidar rows 0..2 (rotation row + translation), row-major 3x4
====  ===========================================================
"""
from __future__ import annotations

import torch

MLP_INPUT_DIM = 27
INTRINSIC_ENTRIES = ((0, 0), (1, 1), (0, 2), (1, 2))
IMG_AUG_ENTRIES = ((0, 0), (0, 1), (0, 3), (1, 0), (1, 1), (1, 3))
BDA_ENTRIES = ((0, 0), (0, 1), (1, 0), (1, 1), (2, 2))


def _check(name: str, t: torch.Tensor, ndim: int) -> None:
    if not torch.is_tensor(t) or t.dim() != ndim or t.shape[-2:] != (4, 4):
        shape = tuple(t.shape) if torch.is_tensor(t) else type(t).__name__
        expected = '(B, N, 4, 4)' if ndim == 4 else '(B, 4, 4)'
        raise ValueError(f'{name}: expected a tensor {expected}, got {shape}')


def _entries(mat: torch.Tensor, entries) -> torch.Tensor:
    return torch.stack([mat[..., r, c] for r, c in entries], dim=-1)


def build_mlp_input(cam2img: torch.Tensor, img_aug: torch.Tensor,
                    cam2lidar: torch.Tensor, bda: torch.Tensor) -> torch.Tensor:
    """Camera descriptor of every camera (layout in the module docstring).

    Args:
        cam2img: (B, N, 4, 4) camera -> original image pixels.
        img_aug: (B, N, 4, 4) original -> augmented pixels.
        cam2lidar: (B, N, 4, 4) camera -> LiDAR frame (BEV frame before bda).
        bda: (B, 4, 4) BEV augmentation.

    Returns:
        (B, N, 27), dtype of ``cam2img``.
    """
    _check('cam2img', cam2img, 4)
    _check('img_aug', img_aug, 4)
    _check('cam2lidar', cam2lidar, 4)
    _check('bda', bda, 3)
    b, n = cam2img.shape[:2]
    for name, t in (('img_aug', img_aug), ('cam2lidar', cam2lidar)):
        if t.shape[:2] != (b, n):
            raise ValueError(f'{name}: expected (B={b}, N={n}, 4, 4) like '
                             f'cam2img, got {tuple(t.shape)}')
    if bda.shape[0] != b:
        raise ValueError(f'bda: expected (B={b}, 4, 4), got {tuple(bda.shape)}')
    bda = bda[:, None].expand(b, n, 4, 4)
    return torch.cat([
        _entries(cam2img, INTRINSIC_ENTRIES),
        _entries(img_aug, IMG_AUG_ENTRIES),
        _entries(bda, BDA_ENTRIES),
        cam2lidar[..., :3, :4].reshape(b, n, 12),
    ], dim=-1)
