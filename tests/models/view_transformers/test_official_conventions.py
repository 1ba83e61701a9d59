"""``LSSViewTransformer(conventions='bevdepth_official')`` against an
independent re-implementation, written here, of BEVDepth's own lift:
``create_frustum`` / ``get_geometry`` / the voxel index of
``bevdepth/layers/backbones/base_lss_fpn.py:404-459, 524-525`` and the
``ida_mat`` of ``bevdepth/datasets/nusc_det_dataset.py:49-77`` built from the
augmentation parameters (our side gets our own ``img_aug_matrix`` of the same
parameters, so the half-pixel conversion between the two is tested too)."""
import math

import numpy as np
import pytest
import torch

from iabev_plugin.models.view_transformers import LSSViewTransformer
from iabev_plugin.models.view_transformers.frustum import voxel_indices
from iabev_plugin.models.view_transformers.official import (
    official_ida, official_voxel_indices)
from iabev_plugin.structures.geometry import bda_matrix, img_aug_matrix

ORIG_W, ORIG_H = 1600, 900
STRIDE = 16
D_BOUND = (2.0, 58.0, 0.5)
X_BOUND = (-51.2, 51.2, 0.8)
Y_BOUND = (-51.2, 51.2, 0.8)
Z_BOUND = (-5.0, 3.0, 8.0)
BEV = dict(x=list(X_BOUND), y=list(Y_BOUND), z=list(Z_BOUND))


# ---------------------------------------------------- the official lift --
def ref_ida(resize, crop, flip, rotate_deg):
    """BEVDepth's post-homography of resize, crop, flip, rotation."""
    rot = torch.eye(2) * resize
    tran = -torch.tensor(crop[:2], dtype=torch.float32)
    if flip:
        a = torch.tensor([[-1.0, 0.0], [0.0, 1.0]])
        rot = a @ rot
        tran = a @ tran + torch.tensor([crop[2] - crop[0], 0.0])
    h = rotate_deg / 180 * math.pi
    a = torch.tensor([[math.cos(h), math.sin(h)], [-math.sin(h), math.cos(h)]])
    centre = torch.tensor([crop[2] - crop[0], crop[3] - crop[1]],
                          dtype=torch.float32) / 2
    rot = a @ rot
    tran = a @ tran + (a @ -centre + centre)
    ida = torch.zeros(4, 4)
    ida[2, 2] = ida[3, 3] = 1
    ida[:2, :2] = rot
    ida[:2, 3] = tran
    return ida


def ref_frustum(final_hw):
    f_h, f_w = final_hw[0] // STRIDE, final_hw[1] // STRIDE
    d = torch.arange(*D_BOUND, dtype=torch.float).view(-1, 1, 1).expand(-1, f_h, f_w)
    num_d = d.shape[0]
    xs = torch.linspace(0, final_hw[1] - 1, f_w).view(1, 1, f_w).expand(num_d, f_h, f_w)
    ys = torch.linspace(0, final_hw[0] - 1, f_h).view(1, f_h, 1).expand(num_d, f_h, f_w)
    return torch.stack((xs, ys, d, torch.ones_like(d)), -1)


def ref_geometry(frustum, sensor2ego, intrin, ida, bda):
    """(B, N, 4, 4) sensor2ego / intrin / ida, (B, 4, 4) bda -> (B, N, D, H, W, 3)."""
    b, n = sensor2ego.shape[:2]
    pts = ida.view(b, n, 1, 1, 1, 4, 4).inverse().matmul(frustum.unsqueeze(-1))
    pts = torch.cat((pts[..., :2, :] * pts[..., 2:3, :], pts[..., 2:, :]), -2)
    combine = sensor2ego.matmul(torch.inverse(intrin))
    pts = combine.view(b, n, 1, 1, 1, 4, 4).matmul(pts)
    pts = (bda.view(b, 1, 1, 1, 1, 4, 4) @ pts).squeeze(-1)
    return pts[..., :3]


def ref_voxels(geom):
    size = torch.Tensor([r[2] for r in (X_BOUND, Y_BOUND, Z_BOUND)])
    coord = torch.Tensor([r[0] + r[2] / 2.0 for r in (X_BOUND, Y_BOUND, Z_BOUND)])
    num = torch.LongTensor([(r[1] - r[0]) / r[2] for r in (X_BOUND, Y_BOUND, Z_BOUND)])
    scaled = (geom - (coord - size / 2.0)) / size
    xyz = scaled.int().long()
    inside = ((xyz >= 0) & (xyz < num)).all(-1)
    flat = torch.where(inside, xyz[..., 1] * num[0] + xyz[..., 0],
                       torch.full_like(xyz[..., 0], -1))
    return flat, scaled


# ------------------------------------------------------------- the rig --
def _rot_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0],
                     [0, 0, 1]])


CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def sensor2ego_matrix(yaw_deg, translation):
    m = np.eye(4)
    m[:3, :3] = _rot_z(yaw_deg) @ CAM_AXES
    m[:3, 3] = translation
    return m


def intrin_matrix(f, cx, cy):
    m = np.eye(4)
    m[:3, :3] = [[f, 0, cx], [0, f, cy], [0, 0, 1]]
    return m


def _aug_case(final_hw, resize, crop_w, flip, rotate):
    new_w, new_h = int(ORIG_W * resize), int(ORIG_H * resize)
    crop_h = new_h - final_hw[0]
    crop = (crop_w, crop_h, crop_w + final_hw[1], crop_h + final_hw[0])
    ours = img_aug_matrix((new_w / ORIG_W, new_h / ORIG_H), (crop_w, crop_h),
                          flip, rotate, final_hw)
    return ours, ref_ida(resize, crop, flip, rotate)


# (final size, [(resize, crop_w, flip, rotate) per camera], bda)
CASES = [
    # test time at 256x704 and 512x1408 (resize max(fH/H, fW/W), no bda)
    ((256, 704), [(0.44, 0, False, 0.0), (0.44, 0, False, 0.0)], bda_matrix()),
    ((512, 1408), [(0.88, 0, False, 0.0), (0.88, 0, False, 0.0)], bda_matrix()),
    # training-like augmentation with integer resized sizes
    ((256, 704), [(0.5, 37, True, 3.7), (0.48, 10, False, -5.1)],
     bda_matrix(rotate_deg=-17.0, scale=1.03, flip_x=True, flip_y=True)),
]


@pytest.mark.parametrize('final_hw,augs,bda', CASES)
def test_official_lift_matches_the_reimplementation(final_hw, augs, bda):
    s2e = np.stack([sensor2ego_matrix(0.0, (1.70, 0.01, 1.51)),
                    sensor2ego_matrix(-55.0, (1.55, -0.49, 1.50))])
    intrin = np.stack([intrin_matrix(1266.4, 816.3, 491.5),
                       intrin_matrix(1260.8, 807.9, 495.3)])
    ours_aug, ref_aug = zip(*[_aug_case(final_hw, *a) for a in augs])
    t32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)[None]  # noqa: E731
    # the official matrices, from the official formulas
    ref_geom = ref_geometry(ref_frustum(final_hw), t32(s2e), t32(intrin),
                            torch.stack(ref_aug)[None], t32(bda))
    ref_idx, scaled = ref_voxels(ref_geom)
    # ours: our img_aug convention, cam2bev = bda @ sensor2ego
    vt = LSSViewTransformer(BEV, D_BOUND, STRIDE, conventions='bevdepth_official')
    feat_hw = (final_hw[0] // STRIDE, final_hw[1] // STRIDE)
    cam2bev = t32(bda[None] @ s2e)
    idx = vt.voxel_index(feat_hw, t32(intrin), t32(np.stack(ours_aug)), cam2bev)
    assert idx.shape == ref_idx.shape == (1, 2, 112, *feat_hw)
    # the half-pixel conversion recovers the official ida
    torch.testing.assert_close(official_ida(t32(np.stack(ours_aug))[0]),
                               torch.stack(ref_aug), atol=2e-4, rtol=1e-6)
    differ = idx != ref_idx
    # float32 rounding may move a point that sits on a cell edge
    frac = scaled - scaled.round()
    on_edge = (frac.abs() < 1e-4).any(-1)
    assert (differ & ~on_edge).sum() == 0
    assert differ.float().mean() < 1e-4
    assert (ref_idx >= 0).float().mean() > 0.2   # the grid is really hit

    # our own conventions land elsewhere (bin centres, cell centres, floor)
    own = LSSViewTransformer(BEV, D_BOUND, STRIDE).voxel_index(
        feat_hw, t32(intrin), t32(np.stack(ours_aug)), cam2bev)
    assert (own != ref_idx).float().mean() > 0.05


def test_truncation_keeps_points_up_to_one_cell_below_the_grid():
    pts = torch.tensor([[-51.5, 0.1, 0.0],     # x below the minimum
                        [0.1, -51.9, 0.0],     # y below the minimum
                        [0.1, 0.1, -9.0],      # z below -5 but above -13
                        [0.1, 0.1, -13.5],     # beyond one z cell
                        [-52.1, 0.1, 0.0],     # beyond one x cell
                        [51.1, 51.1, 2.9]])
    official = official_voxel_indices(pts, X_BOUND, Y_BOUND, Z_BOUND)
    ours = voxel_indices(pts, X_BOUND, Y_BOUND, Z_BOUND)
    ref, _ = ref_voxels(pts)
    assert official.tolist() == ref.tolist()
    assert official.tolist() == [64 * 128 + 0, 0 * 128 + 64, 64 * 128 + 64,
                                 -1, -1, 127 * 128 + 127]
    assert ours.tolist() == [-1, -1, -1, -1, -1, 127 * 128 + 127]


def test_official_view_transformer_splats_and_rejects_bad_names():
    vt = LSSViewTransformer(BEV, D_BOUND, STRIDE, conventions='bevdepth_official')
    h, w = 16, 44
    depth = torch.softmax(torch.randn(2, 112, h, w), 1)
    context = torch.randn(2, 8, h, w)
    cam2img = torch.as_tensor(np.stack([intrin_matrix(1266.4, 816.3, 491.5)] * 2),
                              dtype=torch.float32)[None]
    img_aug, _ = _aug_case((256, 704), 0.44, 0, False, 0.0)
    img_aug = torch.as_tensor(np.stack([img_aug] * 2), dtype=torch.float32)[None]
    cam2bev = torch.as_tensor(np.stack([sensor2ego_matrix(0.0, (1.7, 0, 1.5)),
                                        sensor2ego_matrix(180.0, (0, 0, 1.5))]),
                              dtype=torch.float32)[None]
    bev = vt(depth, context, cam2img, img_aug, cam2bev)
    assert bev.shape == (1, 8, 128, 128)
    assert torch.isfinite(bev).all() and bev.abs().sum() > 0
    with pytest.raises(ValueError, match='conventions'):
        LSSViewTransformer(BEV, D_BOUND, STRIDE, conventions='bevdepth')
