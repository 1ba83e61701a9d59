"""LSS frustum geometry and view transformer vs brute-force numpy references.

The references go the *forward* way (a 3D point is projected into the
augmented image with ``img_aug @ cam2img @ inv(cam2bev)``, docs/architecture.md
"Projection"), while the code under test un-projects, so the two share no code.
"""
import math

import numpy as np
import pytest
import torch

from iabev_plugin.models.view_transformers import LSSViewTransformer
from iabev_plugin.models.view_transformers.frustum import (
    feature_pixel_centers, frustum_points, voxel_indices)
from iabev_plugin.structures.depth_bins import DepthBins
from iabev_plugin.structures.geometry import bda_matrix, img_aug_matrix

# A 1600x900-like pinhole camera scaled down to an original image of 96x176.
ORIG_HW = (96, 176)
FINAL_HW = (64, 160)
STRIDE = 16
FX = FY = 110.0
CX, CY = 87.5, 47.5
# cam axes (x right, y down, z forward) -> LiDAR axes (x forward, y left, z up)
CAM_TO_LIDAR_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def cam2img_matrix(fx=FX, fy=FY, cx=CX, cy=CY) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    return m


def cam2lidar_matrix(yaw_deg: float, translation=(1.0, 0.2, 1.6),
                     pitch_deg: float = 3.0) -> np.ndarray:
    """A camera looking along LiDAR yaw ``yaw_deg`` (pitched down a little)."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0],
                   [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0],
                   [-math.sin(pitch), 0, math.cos(pitch)]])
    m = np.eye(4)
    m[:3, :3] = rz @ ry @ CAM_TO_LIDAR_AXES
    m[:3, 3] = translation
    return m


def project(points_bev: np.ndarray, cam2img: np.ndarray, img_aug: np.ndarray,
            cam2bev: np.ndarray) -> np.ndarray:
    """(M, 3) BEV points -> (M, 3) augmented (u', v', d): the documented
    forward chain, in float64."""
    homog = np.concatenate([points_bev, np.ones((len(points_bev), 1))], 1)
    cam = (np.linalg.inv(cam2bev) @ homog.T).T
    q = (cam2img @ cam.T).T
    uvd1 = np.stack([q[:, 0] / q[:, 2], q[:, 1] / q[:, 2], q[:, 2],
                     np.ones(len(q))], 1)
    return (img_aug @ uvd1.T).T[:, :3]


@pytest.fixture(scope='module')
def rig():
    """Two cameras (front, rotated + flipped image; left) and a rotated,
    scaled, flipped BEV frame: every matrix of the chain is non-trivial."""
    cam2img = np.stack([cam2img_matrix(), cam2img_matrix(fx=100.0, cx=90.0)])
    img_aug = np.stack([
        img_aug_matrix((0.95, 0.95), (4, 26), True, 4.0, FINAL_HW),
        img_aug_matrix((0.92, 0.92), (2, 24), False, -3.0, FINAL_HW)])
    bda = bda_matrix(rotate_deg=12.0, scale=1.04, flip_x=True)
    cam2lidar = np.stack([cam2lidar_matrix(0.0), cam2lidar_matrix(60.0)])
    cam2bev = bda[None] @ cam2lidar
    return dict(cam2img=cam2img, img_aug=img_aug, cam2bev=cam2bev)


def _t(x) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float64)


def test_feature_pixel_centers_are_cell_means():
    # Cell j covers pixels j*s .. (j+1)*s - 1 whose centres are at their index.
    centers = feature_pixel_centers((4, 10), STRIDE, dtype=torch.float64)
    u_ref = np.arange(10 * STRIDE).reshape(10, STRIDE).mean(1)
    v_ref = np.arange(4 * STRIDE).reshape(4, STRIDE).mean(1)
    np.testing.assert_allclose(centers[0, :, 0].numpy(), u_ref)
    np.testing.assert_allclose(centers[:, 0, 1].numpy(), v_ref)
    np.testing.assert_allclose(
        DepthBins.of([2.0, 58.0, 4.0]).centers().numpy(), 4.0 + 4.0 * np.arange(14))


def test_frustum_points_project_back_to_their_pixel_and_depth(rig):
    """Every lifted point, projected forward, lands on its feature-cell
    centre at its bin-centre depth (all cells, all bins, both cameras)."""
    h, w = FINAL_HW[0] // STRIDE, FINAL_HW[1] // STRIDE
    pixels = feature_pixel_centers((h, w), STRIDE, dtype=torch.float64)
    depths = DepthBins.of([2.0, 58.0, 4.0]).centers(dtype=torch.float64)
    pts = frustum_points(pixels, depths, _t(rig['cam2img']), _t(rig['img_aug']),
                         _t(rig['cam2bev'])).numpy()
    assert pts.shape == (2, len(depths), h, w, 3)
    for n in range(2):
        uvd = project(pts[n].reshape(-1, 3), rig['cam2img'][n], rig['img_aug'][n],
                      rig['cam2bev'][n]).reshape(len(depths), h, w, 3)
        np.testing.assert_allclose(uvd[..., :2],
                                   np.broadcast_to(pixels.numpy(), uvd[..., :2].shape),
                                   atol=1e-6)
        np.testing.assert_allclose(
            uvd[..., 2], np.broadcast_to(depths.numpy()[:, None, None],
                                         uvd[..., 2].shape), atol=1e-9)


def test_known_point_is_recovered_by_its_frustum_cell(rig):
    """Project known BEV points into the augmented image; the frustum point
    of the feature cell and depth bin containing the projection lies within
    the cell's extent (half a bin along the ray, half a cell across) of the
    point, and ``voxel_indices`` of the point is the brute-force BEV cell."""
    depth_bins = [2.0, 58.0, 4.0]
    h, w = FINAL_HW[0] // STRIDE, FINAL_HW[1] // STRIDE
    pixels = feature_pixel_centers((h, w), STRIDE, dtype=torch.float64)
    depths = DepthBins.of(depth_bins).centers(dtype=torch.float64)
    pts = frustum_points(pixels, depths, _t(rig['cam2img']), _t(rig['img_aug']),
                         _t(rig['cam2bev'])).numpy()
    rng = np.random.default_rng(0)
    checked = 0
    for n in range(2):
        # Points in front of camera n: along its optical axis in BEV, spread.
        axis = rig['cam2bev'][n][:3, 2]
        origin = rig['cam2bev'][n][:3, 3]
        cand = origin + rng.uniform(5, 50, (400, 1)) * axis \
            + rng.normal(0, 3, (400, 3))
        uvd = project(cand, rig['cam2img'][n], rig['img_aug'][n], rig['cam2bev'][n])
        col = np.floor((uvd[:, 0] + 0.5) / STRIDE).astype(int)
        row = np.floor((uvd[:, 1] + 0.5) / STRIDE).astype(int)
        k = np.floor((uvd[:, 2] - depth_bins[0]) / depth_bins[2]).astype(int)
        keep = (col >= 0) & (col < w) & (row >= 0) & (row < h) \
            & (k >= 0) & (k < len(depths))
        for p, (i, j, kk), d in zip(cand[keep], np.stack([row, col, k], 1)[keep],
                                    uvd[keep, 2]):
            lifted = pts[n, kk, i, j]
            # Half a bin along depth, half a cell diagonal across (in metres
            # at depth d through the smallest effective focal length).
            f_eff = min(FX, 100.0) * 0.92
            bound = depth_bins[2] / 2 * 1.2 + d * STRIDE * math.sqrt(2) / 2 / f_eff \
                * 1.2 * 1.04
            assert np.linalg.norm(lifted - p) <= bound
            checked += 1
    assert checked > 100
    # voxel_indices against floor((x - min) / cell) on the same points.
    bev_x, bev_y, bev_z = [-51.2, 51.2, 3.2], [-51.2, 51.2, 3.2], [-5.0, 3.0, 8.0]
    flat = pts.reshape(-1, 3)
    idx = voxel_indices(torch.from_numpy(flat), bev_x, bev_y, bev_z).numpy()
    ix = np.floor((flat[:, 0] + 51.2) / 3.2).astype(int)
    iy = np.floor((flat[:, 1] + 51.2) / 3.2).astype(int)
    inside = (ix >= 0) & (ix < 32) & (iy >= 0) & (iy < 32) \
        & (flat[:, 2] >= -5) & (flat[:, 2] < 3)
    np.testing.assert_array_equal(idx, np.where(inside, iy * 32 + ix, -1))
    assert 0 < inside.sum() < len(flat)  # both cases occur


def _tiny_case(seed: int):
    """B=2 samples x N=2 cameras, 3x4 feature grid, 5 bins, 6 channels,
    an 8 x 8 BEV of 4 m cells."""
    rng = np.random.default_rng(seed)
    bev = dict(x=[-16.0, 16.0, 4.0], y=[-16.0, 16.0, 4.0], z=[-5.0, 3.0, 8.0])
    depth_bins = [2.0, 22.0, 4.0]
    feat_hw, stride = (3, 4), 8
    final_hw = (feat_hw[0] * stride, feat_hw[1] * stride)
    batch, cams = 2, 2
    cam2img = np.stack([cam2img_matrix(fx=20.0, fy=20.0, cx=15.5, cy=11.5)]
                       * (batch * cams)).reshape(batch, cams, 4, 4)
    img_aug = np.stack([img_aug_matrix((1.0, 1.0), (0, 0), bool(rng.random() < .5),
                                       rng.uniform(-5, 5), final_hw)
                        for _ in range(batch * cams)]).reshape(batch, cams, 4, 4)
    cam2bev = np.stack([
        bda_matrix(rng.uniform(-20, 20), rng.uniform(0.95, 1.05),
                   bool(rng.random() < .5)) @ cam2lidar_matrix(
                       yaw + rng.uniform(-10, 10), (rng.normal(), rng.normal(), 1.5))
        for _ in range(batch) for yaw in (0.0, 180.0)]).reshape(batch, cams, 4, 4)
    num_d = 5
    depth = torch.from_numpy(rng.random((batch * cams, num_d) + feat_hw)).softmax(1)
    context = torch.from_numpy(rng.normal(size=(batch * cams, 6) + feat_hw))
    return dict(bev=bev, depth_bins=depth_bins, stride=stride, cam2img=cam2img,
                img_aug=img_aug, cam2bev=cam2bev, depth=depth, context=context)


def _brute_force_cells(case) -> np.ndarray:
    """Loop over (sample, camera, bin, pixel): un-project with explicit
    inverses and bin into the grid; (B, N, D, H, W) cell ``(iy, ix)`` flat
    index ``iy * X + ix``, -1 outside."""
    bev, bins, s = case['bev'], case['depth_bins'], case['stride']
    batch, cams = case['cam2img'].shape[:2]
    num_d, h, w = case['depth'].shape[1:]
    nx = int(round((bev['x'][1] - bev['x'][0]) / bev['x'][2]))
    ny = int(round((bev['y'][1] - bev['y'][0]) / bev['y'][2]))
    cells = np.full((batch, cams, num_d, h, w), -1)
    margins = []
    for b in range(batch):
        for n in range(cams):
            img_inv = np.linalg.inv(case['img_aug'][b, n])
            k_inv = np.linalg.inv(case['cam2img'][b, n])
            for k in range(num_d):
                for i in range(h):
                    for j in range(w):
                        u, v = (j + 0.5) * s - 0.5, (i + 0.5) * s - 0.5
                        d = bins[0] + (k + 0.5) * bins[2]
                        u0, v0, d0, _ = img_inv @ [u, v, d, 1.0]
                        cam = k_inv @ [u0 * d0, v0 * d0, d0, 1.0]
                        x, y, z = (case['cam2bev'][b, n] @ cam)[:3]
                        fx = (x - bev['x'][0]) / bev['x'][2]
                        fy = (y - bev['y'][0]) / bev['y'][2]
                        margins += [abs(fx - round(fx)), abs(fy - round(fy))]
                        ix, iy = math.floor(fx), math.floor(fy)
                        if 0 <= ix < nx and 0 <= iy < ny and \
                                bev['z'][0] <= z < bev['z'][1]:
                            cells[b, n, k, i, j] = iy * nx + ix
    # No point sits on a cell border (float32 vs float64 flooring agree).
    assert min(margins) > 1e-4
    return cells


def _brute_force_splat(case, cells: np.ndarray, num_cells: int) -> np.ndarray:
    """(B, C, num_cells) sum of depth * context of the points of every cell."""
    depth, context = case['depth'].numpy(), case['context'].numpy()
    batch, cams, num_d, h, w = cells.shape
    out = np.zeros((batch, context.shape[1], num_cells))
    for b, n, k, i, j in np.ndindex(*cells.shape):
        if cells[b, n, k, i, j] >= 0:
            out[b, :, cells[b, n, k, i, j]] += depth[b * cams + n, k, i, j] \
                * context[b * cams + n, :, i, j]
    return out


def test_view_transformer_matches_brute_force_splat():
    case = _tiny_case(seed=3)
    vt = LSSViewTransformer(bev=case['bev'], depth_bins=case['depth_bins'],
                            feat_stride=case['stride'])
    out = vt(case['depth'], case['context'], _t(case['cam2img']),
             _t(case['img_aug']), _t(case['cam2bev']))
    ref = _brute_force_splat(case, _brute_force_cells(case), 64)
    assert out.shape == (2, 6, 8, 8)
    # Enough mass lands in the grid for the comparison to mean something,
    # in both samples (the batch offset of the flat index is exercised).
    assert all(np.count_nonzero(ref[b, 0]) >= 8 for b in range(2))
    np.testing.assert_allclose(out.reshape(2, 6, 64).numpy(), ref,
                               rtol=1e-9, atol=1e-9)


def test_view_transformer_gradients_flow_to_depth_and_context():
    """out is bilinear in (depth, context): for L = sum(out * W),
    dL/ddepth[p, k] = <W[cell(p, k)], context[p]> and
    dL/dcontext[p] = sum_k depth[p, k] W[cell(p, k)] (0 outside the grid)."""
    case = _tiny_case(seed=3)
    vt = LSSViewTransformer(bev=case['bev'], depth_bins=case['depth_bins'],
                            feat_stride=case['stride'])
    depth = case['depth'].clone().requires_grad_(True)
    context = case['context'].clone().requires_grad_(True)
    geo = (_t(case['cam2img']), _t(case['img_aug']), _t(case['cam2bev']))
    weights = torch.randn(2, 6, 8, 8, dtype=torch.float64,
                          generator=torch.Generator().manual_seed(0))
    (vt(depth, context, *geo) * weights).sum().backward()

    cells = _brute_force_cells(case)                       # (B, N, D, H, W)
    w_np = weights.reshape(2, 6, 64).numpy()
    d_np, c_np = case['depth'].numpy(), case['context'].numpy()
    grad_d = np.zeros_like(d_np)
    grad_c = np.zeros_like(c_np)
    cams = cells.shape[1]
    for b, n, k, i, j in np.ndindex(*cells.shape):
        cell = cells[b, n, k, i, j]
        if cell >= 0:
            img = b * cams + n
            grad_d[img, k, i, j] = w_np[b, :, cell] @ c_np[img, :, i, j]
            grad_c[img, :, i, j] += d_np[img, k, i, j] * w_np[b, :, cell]
    outside = cells.reshape(d_np.shape) < 0
    assert outside.any() and (~outside).any()
    np.testing.assert_allclose(depth.grad.numpy(), grad_d, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(context.grad.numpy(), grad_c, rtol=1e-9, atol=1e-12)
    assert np.all(depth.grad.numpy()[outside] == 0)
    assert np.count_nonzero(grad_c) > 0


def test_view_transformer_rejects_wrong_shapes():
    case = _tiny_case(seed=3)
    vt = LSSViewTransformer(bev=case['bev'], depth_bins=case['depth_bins'],
                            feat_stride=case['stride'])
    geo = (_t(case['cam2img']), _t(case['img_aug']), _t(case['cam2bev']))
    with pytest.raises(ValueError, match='depth has shape'):
        vt(case['depth'][:, :4], case['context'], *geo)
    with pytest.raises(ValueError, match='context has shape'):
        vt(case['depth'], case['context'][:, :, :2], *geo)
