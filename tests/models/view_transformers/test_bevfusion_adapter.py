"""BEVFusionViewTransform on tensors (BEVFusion itself needs compiled ops).

The conversions are checked against references that share no code with the
adapter: BEVFusion's own un-projection written out in float64 numpy (bin
*starts*, ``linspace`` pixels, post-rotation / translation, camera2lidar,
then the LiDAR augmentation), and the opposite way, a projection of the
lifted points with ``lidar2image`` (which the adapter never reads) and the
image augmentation.  The splat is checked against a per-point numpy
accumulation into BEVFusion's ``(B, Z*C, X, Y)`` layout.
"""
import math

import numpy as np
import pytest
import torch
import torch.nn as nn
from mmengine.model import BaseModule
from mmengine.structures import InstanceData

from iabev_plugin.models.losses.depth_loss import num_depth_bins
from iabev_plugin.models.view_transformers import (BEVFusionViewTransform,
                                                   bevfusion_geometry,
                                                   dbound_to_depth_bins)
from iabev_plugin.models.view_transformers.frustum import (
    feature_pixel_centers)
from iabev_plugin.structures.depth_bins import DepthBins

B, N = 2, 3
IMAGE_HW, FEAT_HW = (32, 64), (4, 8)
STRIDE = 8
C_IN, C_OUT = 6, 3
DBOUND = [2.0, 30.0, 2.0]                      # 14 depths 2, 4, ..., 28
NUM_D = 14
XBOUND = [-24.3, 24.3, 0.9]                    # 54 cells
YBOUND = [-21.6, 21.6, 1.2]                    # 36 cells
ZBOUND = [-3.0, 5.0, 4.0]                      # 2 height slices
FOCAL = 40.0
ORIG_WH = (160.0, 90.0)                        # original image (u, v) extent
CAM_YAWS = (0.0, 100.0, -115.0)


@pytest.fixture(scope='module', autouse=True)
def one_thread(suite_threads):
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(threads)


# ------------------------------------------------------------ the matrices --
def rig(seed=0):
    """BEVFusion-style float64 matrices of B samples x N cameras."""
    rng = np.random.default_rng(seed)
    intrins = np.zeros((B, N, 4, 4))
    cam2lidar = np.zeros((B, N, 4, 4))
    img_aug = np.zeros((B, N, 4, 4))
    lidar_aug = np.zeros((B, 4, 4))
    # camera (x right, y down, z forward) -> LiDAR (x forward, y left, z up)
    axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    for b in range(B):
        for n, yaw_deg in enumerate(CAM_YAWS):
            k = np.eye(4)
            k[0, 0] = FOCAL * (1 + 0.05 * rng.standard_normal())
            k[1, 1] = k[0, 0] * (1 + 0.01 * rng.standard_normal())
            k[0, 2] = (ORIG_WH[0] - 1) / 2 + rng.uniform(-2, 2)
            k[1, 2] = (ORIG_WH[1] - 1) / 2 + rng.uniform(-2, 2)
            intrins[b, n] = k
            yaw = math.radians(yaw_deg + rng.uniform(-3, 3))
            pitch = math.radians(rng.uniform(-4, 4))
            rz = np.array([[math.cos(yaw), -math.sin(yaw), 0],
                           [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
            ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0],
                           [-math.sin(pitch), 0, math.cos(pitch)]])
            m = np.eye(4)
            m[:3, :3] = rz @ ry @ axes
            m[:3, 3] = [rng.uniform(-1, 1.5), rng.uniform(-0.5, 0.5), 1.6]
            cam2lidar[b, n] = m
            # resize, crop, (flip), rotate: an affine map of (u, v)
            scale = IMAGE_HW[1] / ORIG_WH[0] * rng.uniform(1.0, 1.2)
            theta = math.radians(rng.uniform(-5.4, 5.4))
            flip = -1.0 if (b + n) % 2 else 1.0
            rot = np.array([[math.cos(theta), -math.sin(theta)],
                            [math.sin(theta), math.cos(theta)]])
            lin = rot @ np.diag([flip * scale, scale])
            centre_orig = np.array([(ORIG_WH[0] - 1) / 2, (ORIG_WH[1] - 1) / 2])
            centre_img = np.array([(IMAGE_HW[1] - 1) / 2, (IMAGE_HW[0] - 1) / 2])
            shift = centre_img - lin @ centre_orig + rng.uniform(-3, 3, 2)
            a = np.eye(4)
            a[:2, :2], a[:2, 3] = lin, shift
            img_aug[b, n] = a
        ang = math.radians(rng.uniform(-30, 30))
        s = rng.uniform(0.95, 1.05)
        aug = np.eye(4)
        aug[:3, :3] = s * np.array([[math.cos(ang), -math.sin(ang), 0],
                                    [math.sin(ang), math.cos(ang), 0],
                                    [0, 0, 1]])
        if b == 1:
            aug[1, :3] *= -1                            # a y flip
        aug[:3, 3] = rng.uniform(-0.5, 0.5, 3)
        lidar_aug[b] = aug
    lidar2image = intrins @ np.linalg.inv(cam2lidar)
    return dict(lidar2image=lidar2image, camera_intrinsics=intrins,
                camera2lidar=cam2lidar, img_aug_matrix=img_aug,
                lidar_aug_matrix=lidar_aug)


def as_torch(mats):
    return {k: torch.tensor(v, dtype=torch.float32) for k, v in mats.items()}


def bevfusion_reference_points(mats) -> np.ndarray:
    """BEVFusion's lifted points in float64: (B, N, D, fH, fW, 3)."""
    fh, fw = FEAT_HW
    ds = np.arange(*DBOUND)
    us = np.linspace(0, IMAGE_HW[1] - 1, fw)
    vs = np.linspace(0, IMAGE_HW[0] - 1, fh)
    d, v, u = np.meshgrid(ds, vs, us, indexing='ij')
    frustum = np.stack([u, v, d], -1)                  # (D, fH, fW, 3)
    out = np.zeros((B, N, *frustum.shape))
    for b in range(B):
        extra = mats['lidar_aug_matrix'][b]
        for n in range(N):
            post = mats['img_aug_matrix'][b, n]
            p = frustum - post[:3, 3]
            p = p @ np.linalg.inv(post[:3, :3]).T
            p = np.concatenate([p[..., :2] * p[..., 2:3], p[..., 2:3]], -1)
            c2l = mats['camera2lidar'][b, n]
            k = mats['camera_intrinsics'][b, n, :3, :3]
            p = p @ (c2l[:3, :3] @ np.linalg.inv(k)).T + c2l[:3, 3]
            out[b, n] = p @ extra[:3, :3].T + extra[:3, 3]
    return out


# --------------------------------------------------------------- depth nets --
class FixedDepthNet(BaseModule):
    """One-hot depth at bin ``(n + i + j) % D`` of every cell, context =
    the first C_OUT input channels (so the splat is a known sum of x)."""

    def __init__(self, in_channels=C_IN, context_channels=C_OUT,
                 depth_channels=NUM_D):
        super().__init__()
        self.in_channels = in_channels
        self.context_channels = context_channels
        self.depth_channels = depth_channels

    @staticmethod
    def bins(num_images, num_d):
        n = torch.arange(num_images).view(-1, 1, 1) % N
        i = torch.arange(FEAT_HW[0]).view(1, -1, 1)
        j = torch.arange(FEAT_HW[1]).view(1, 1, -1)
        return (n + i + j) % num_d                       # (B*N, fH, fW)

    def forward(self, x, mlp_input):
        k = self.bins(x.shape[0], self.depth_channels)
        logits = nn.functional.one_hot(k, self.depth_channels).permute(
            0, 3, 1, 2).float() * 1e4
        return dict(depth_logits=logits, context=x[:, :self.context_channels])


def adapter(depth_net=None, **kw):
    cfg = dict(in_channels=C_IN, out_channels=C_OUT, image_size=IMAGE_HW,
               feature_size=FEAT_HW, xbound=XBOUND, ybound=YBOUND,
               zbound=ZBOUND, dbound=DBOUND,
               depth_net=depth_net or dict(type=FixedDepthNet))
    cfg.update(kw)
    return BEVFusionViewTransform(**cfg)


def depth_net_cfg(**kw):
    return dict(type='DepthNet', in_channels=C_IN, mid_channels=8,
                context_channels=C_OUT, depth_channels=NUM_D, **kw)


# ------------------------------------------------------------------- tests --
@pytest.mark.parametrize('dbound,expected', [
    ([1.0, 60.0, 0.5], (0.75, 59.75, 0.5)),       # BEVFusion's nuScenes
    ([2.0, 30.0, 2.0], (1.0, 29.0, 2.0)),
    ([1.0, 60.2, 0.5], (0.75, 60.25, 0.5)),       # arange stops below 60.2
])
def test_dbound_to_depth_bins_centres_are_bevfusion_depths(dbound, expected):
    bins = dbound_to_depth_bins(dbound)
    assert bins == pytest.approx(expected)
    starts = torch.arange(*dbound, dtype=torch.float32)
    assert num_depth_bins(bins) == starts.numel()
    torch.testing.assert_close(DepthBins.of(bins).centers(), starts, rtol=0,
                               atol=1e-5)
    # bin k of our losses covers [d_k - step/2, d_k + step/2)
    step = dbound[2]
    index = torch.floor((starts + 0.49 * step - bins[0]) / step)
    assert torch.equal(index, torch.arange(starts.numel()).float())


def test_frustum_pixels_of_both_conventions():
    fusion = adapter().frustum_pixels()
    assert fusion.shape == (*FEAT_HW, 2)
    assert fusion[0, 0].tolist() == [0.0, 0.0]
    assert fusion[-1, -1].tolist() == [IMAGE_HW[1] - 1, IMAGE_HW[0] - 1]
    torch.testing.assert_close(fusion[0, 1, 0],
                               torch.tensor((IMAGE_HW[1] - 1) / (FEAT_HW[1] - 1)))
    centres = adapter(pixel_convention='centers').frustum_pixels()
    assert torch.equal(centres, feature_pixel_centers(FEAT_HW, STRIDE))
    assert centres[0, 0].tolist() == [STRIDE / 2 - 0.5, STRIDE / 2 - 0.5]


def test_lifted_points_equal_bevfusion_geometry():
    mats = rig()
    module = adapter()
    t = as_torch(mats)
    geometry = bevfusion_geometry(t['camera_intrinsics'], t['camera2lidar'],
                                  t['img_aug_matrix'], t['lidar_aug_matrix'])
    pts = module.lifted_points(geometry).double().numpy()
    ref = bevfusion_reference_points(mats)
    assert pts.shape == ref.shape == (B, N, NUM_D, *FEAT_HW, 3)
    np.testing.assert_allclose(pts, ref, rtol=0, atol=2e-4 * np.abs(ref).max())


@pytest.mark.parametrize('convention', ['bevfusion', 'centers'])
def test_lifted_points_project_back_with_lidar2image(convention):
    """The opposite way: lidar2image and the image augmentation put every
    lifted point back on its frustum pixel at its bin's depth."""
    mats = rig(1)
    module = adapter(pixel_convention=convention)
    t = as_torch(mats)
    geometry = bevfusion_geometry(t['camera_intrinsics'], t['camera2lidar'],
                                  t['img_aug_matrix'], t['lidar_aug_matrix'])
    pts = module.lifted_points(geometry).double().numpy()
    fh, fw = FEAT_HW
    if convention == 'bevfusion':
        us, vs = (np.linspace(0, IMAGE_HW[1] - 1, fw),
                  np.linspace(0, IMAGE_HW[0] - 1, fh))
    else:
        us, vs = (np.arange(fw) + 0.5) * STRIDE - 0.5, \
            (np.arange(fh) + 0.5) * STRIDE - 0.5
    depths = np.arange(*DBOUND)
    for b in range(B):
        for n in range(N):
            p = pts[b, n].reshape(-1, 3)
            homog = np.concatenate([p, np.ones((len(p), 1))], 1)
            lidar = homog @ np.linalg.inv(mats['lidar_aug_matrix'][b]).T
            q = lidar @ mats['lidar2image'][b, n].T
            uvd = np.stack([q[:, 0] / q[:, 2], q[:, 1] / q[:, 2], q[:, 2],
                            np.ones(len(q))], 1)
            aug = (uvd @ mats['img_aug_matrix'][b, n].T).reshape(
                NUM_D, fh, fw, 4)
            np.testing.assert_allclose(aug[..., 0], np.broadcast_to(
                us, (NUM_D, fh, fw)), atol=2e-3)
            np.testing.assert_allclose(aug[..., 1], np.broadcast_to(
                vs[:, None], (NUM_D, fh, fw)), atol=2e-3)
            np.testing.assert_allclose(aug[..., 2], np.broadcast_to(
                depths[:, None, None], (NUM_D, fh, fw)), rtol=1e-5)


def expected_bev(x: np.ndarray, mats) -> np.ndarray:
    """Per-point accumulation into (B, Z*C, X, Y) of the reference points."""
    ref = bevfusion_reference_points(mats)
    nx, ny, nz = 54, 36, 2
    out = np.zeros((B, nz, C_OUT, nx, ny))
    bins = FixedDepthNet.bins(B * N, NUM_D).view(B, N, *FEAT_HW).numpy()
    lows = np.array([XBOUND[0], YBOUND[0], ZBOUND[0]])
    steps = np.array([XBOUND[2], YBOUND[2], ZBOUND[2]])
    margin = np.inf
    for b in range(B):
        for n in range(N):
            for i in range(FEAT_HW[0]):
                for j in range(FEAT_HW[1]):
                    p = ref[b, n, bins[b, n, i, j], i, j]
                    cell = (p - lows) / steps
                    margin = min(margin, np.abs(cell - np.round(cell)).min())
                    ix, iy, iz = np.floor(cell).astype(int)
                    if 0 <= ix < nx and 0 <= iy < ny and 0 <= iz < nz:
                        out[b, iz, :, ix, iy] += x[b, n, :C_OUT, i, j]
    # no reference point is on a cell boundary (float32 vs float64 floors)
    assert margin > 2e-4, margin
    return out.reshape(B, nz * C_OUT, nx, ny)


def test_splat_has_bevfusion_layout_and_values():
    mats = rig(2)
    module = adapter()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(B, N, C_IN, *FEAT_HW, generator=g, requires_grad=True)
    t = as_torch(mats)
    bev = module(x, None, t['lidar2image'], t['camera_intrinsics'],
                 t['camera2lidar'], t['img_aug_matrix'], t['lidar_aug_matrix'],
                 [{} for _ in range(B)])
    assert bev.shape == (B, 2 * C_OUT, 54, 36)              # (B, Z*C, X, Y)
    ref = expected_bev(x.detach().double().numpy(), mats)
    assert np.count_nonzero(ref) > 20                       # a real test
    np.testing.assert_allclose(bev.detach().double().numpy(), ref, atol=1e-5)
    # gradient of a weighted sum: every x that landed gets its cell's weight
    weight = torch.randn(bev.shape, generator=g)
    (bev * weight).sum().backward()
    assert x.grad[:, :, C_OUT:].abs().sum() == 0           # not context
    assert x.grad[:, :, :C_OUT].abs().sum() > 0
    out = module.depth_outputs
    assert out['depth_logits'].shape == (B * N, NUM_D, *FEAT_HW)
    assert out['objects'] is None


def test_depth_loss_targets_the_lifted_depth():
    """GT depth d_k everywhere: one-hot logits at bin k score ~0, at bin
    k + 1 they score the BCE of a wrong bin."""
    mats = as_torch(rig(3))
    module = adapter(depth_loss=dict(type='DepthBCELoss', loss_weight=1.0))
    assert module.depth_loss.depth_bins == pytest.approx((1.0, 29.0, 2.0))
    assert module.depth_loss.downsample == STRIDE
    x = torch.zeros(B, N, C_IN, *FEAT_HW)
    module(x, None, **mats, metas=None)
    bins = FixedDepthNet.bins(B * N, NUM_D)                # (B*N, fH, fW)
    depths = torch.arange(*DBOUND)
    gt = depths[bins].repeat_interleave(STRIDE, 1).repeat_interleave(STRIDE, 2)
    right = module.loss(gt)['loss_depth']
    wrong = module.loss(depths[(bins + 1) % NUM_D].repeat_interleave(
        STRIDE, 1).repeat_interleave(STRIDE, 2))['loss_depth']
    assert right.item() < 1e-4
    assert wrong.item() > 10.0


def instances(seed=0):
    """Two objects per image of frame 0 (and one of frame 1, ignored)."""
    g = torch.Generator().manual_seed(seed)
    metas = []
    for b in range(B):
        masks, boxes, labels, img_index, frame_index = [], [], [], [], []
        for n in range(N):
            for k in range(3):
                y0 = int(torch.randint(0, 16, (1,), generator=g))
                x0 = int(torch.randint(0, 40, (1,), generator=g))
                mask = torch.zeros(IMAGE_HW, dtype=torch.bool)
                mask[y0:y0 + 16, x0:x0 + 20] = True
                masks.append(mask)
                boxes.append([x0 - 0.5, y0 - 0.5, x0 + 19.5, y0 + 15.5])
                labels.append((3 * n + k) % 10)
                img_index.append(n)
                frame_index.append(1 if k == 2 else 0)
        metas.append(dict(sample_idx=b, instances_2d=InstanceData(
            masks=torch.stack(masks), boxes=torch.tensor(boxes),
            labels=torch.tensor(labels), scores=torch.ones(len(masks)),
            img_index=torch.tensor(img_index),
            frame_index=torch.tensor(frame_index))))
    return metas


def test_spm_through_the_adapter_trains_with_our_losses():
    torch.manual_seed(0)
    plain = adapter(depth_net_cfg())
    spm = adapter(dict(type='StructuralPriorsDepthNet',
                       depth_net=depth_net_cfg(), num_groups=6,
                       decoder_mode='category'),
                  instance_parser=dict(type='InstanceParser', stride=STRIDE),
                  depth_loss=dict(type='DepthBCELoss'),
                  instance_depth_loss=dict(type='InstanceDepthLoss'))
    spm.depth_net.depth_net.load_state_dict(plain.depth_net.state_dict())
    plain.eval(), spm.eval()
    mats = as_torch(rig(4))
    g = torch.Generator().manual_seed(1)
    x = torch.randn(B, N, C_IN, *FEAT_HW, generator=g)
    metas = instances()
    bev_spm = spm(x, None, **mats, metas=metas)
    objects = spm.depth_outputs['objects']
    assert objects.num_images == B * N and objects.feat_hw == FEAT_HW
    assert objects.num_objects == B * N * 2                # frame 0 only
    # zero-initialised residual decoders: SPM starts as the plain depth net
    torch.testing.assert_close(bev_spm, plain(x, None, **mats, metas=metas))
    assert spm.depth_outputs['object_logits'].shape == (objects.num_pixels,
                                                        NUM_D)

    spm.train()
    bev = spm(x, None, **mats, metas=metas)
    gt_depth = torch.zeros(B * N, *IMAGE_HW)
    gt_box = torch.full((B * N, *IMAGE_HW), -1, dtype=torch.long)
    for b, meta in enumerate(metas):
        inst = meta['instances_2d']
        for k in range(len(inst)):
            if inst.frame_index[k] == 0:
                img = b * N + int(inst.img_index[k])
                area = inst.masks[k] & (torch.rand(IMAGE_HW, generator=g) < 0.3)
                gt_depth[img][area] = 8.0 + k + torch.rand(
                    int(area.sum()), generator=g)
                gt_box[img][area] = k
    losses = spm.loss(gt_depth, gt_box)
    assert set(losses) == {'loss_depth', 'loss_abs_depth', 'loss_rel_depth'}
    for name, value in losses.items():
        assert torch.isfinite(value) and value.item() > 0, name
    (sum(losses.values()) + bev.mean()).backward()
    present = set(objects.group.tolist())
    assert present
    for group, decoder in enumerate(spm.depth_net.decoders):
        grad = decoder.box_embed.weight.grad
        # the last conv is zero at init, so the gate's grad flows only
        # after a step; the conv itself learns at once where objects are
        conv = decoder.conv.weight.grad
        assert (conv.abs().sum() > 0) == (group in present), group
        assert grad is not None
    assert spm.depth_net.depth_net.depth_logit_conv.weight.grad.abs().sum() > 0


def test_explicit_objects_and_missing_instances():
    module = adapter(dict(type='StructuralPriorsDepthNet',
                          depth_net=depth_net_cfg(), num_groups=6),
                     instance_parser=dict(type='InstanceParser', stride=STRIDE))
    mats = as_torch(rig(5))
    x = torch.randn(B, N, C_IN, *FEAT_HW)
    with pytest.raises(ValueError, match="no entry of metas has 'instances_2d'"):
        module(x, None, **mats, metas=[{} for _ in range(B)])
    module.eval()
    with torch.no_grad():
        for decoder in module.depth_net.decoders:    # decoders that matter
            decoder.conv.weight.normal_(0, 0.5)
        metas = instances()
        parsed = module(x, None, **mats, metas=metas)
        objects = module.parse_objects(metas, N)
        given = module(x, None, **mats, metas=None, objects=objects)
        assert torch.equal(module.depth_outputs['objects'].pixel_index,
                           objects.pixel_index)
        empty = module(x, None, **mats, metas=None, objects=type(
            objects).empty(B * N, FEAT_HW, STRIDE))
    # the same module on the same features and objects: bitwise
    torch.testing.assert_close(given, parsed, rtol=0, atol=0)
    assert (given - empty).abs().max() > 1e-3


def test_downsample_and_config_errors():
    mats = as_torch(rig(6))
    module = adapter(downsample=2)
    bev = module(torch.randn(B, N, C_IN, *FEAT_HW), None, **mats, metas=None)
    assert bev.shape == (B, 2 * C_OUT, 27, 18)
    with pytest.raises(ValueError, match='context_channels is 3, expected 4'):
        adapter(out_channels=4)
    with pytest.raises(ValueError, match='depth_channels is 14, expected 28'):
        adapter(dbound=[1.0, 29.0, 1.0])
    with pytest.raises(ValueError, match='integer stride'):
        adapter(feature_size=(5, 8))
    with pytest.raises(ValueError, match=r'x expected \(B, N, 6, 4, 8\)'):
        adapter()(torch.randn(B, N, C_IN, 4, 9), None, **mats, metas=None)
