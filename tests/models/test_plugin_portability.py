"""The IA-BEV components in a detector that is not ours.

A different LSS-style detector is defined only here, in its own registry
scope ``otherdet`` (a child of mmengine's root MODELS, as another project's
registry would be): its own image encoder, its own shared depth network, its
own lift-splat (plain ``index_add``), its own BEV head and losses.  From its
config it takes ``iabev.InstanceParser``, ``iabev.StructuralPriorsDepthNet``
(wrapping the foreign depth network, built in the foreign scope),
``iabev.SelfBoostingStereo`` and ``iabev.InstanceDepthLoss``, and it trains
on hand-made tensors whose data samples are plain mmengine
``BaseDataElement`` objects (not our ``Det3DDataSample``).  Nothing of
``iabev_plugin.models.detectors`` is involved.
"""
import math
import sys
import types

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from mmengine.model import BaseModel, BaseModule
from mmengine.registry import MODELS as MMENGINE_MODELS
from mmengine.registry import DefaultScope, Registry
from mmengine.structures import BaseDataElement, InstanceData

import iabev_plugin  # noqa: F401  (what custom_imports=['iabev_plugin'] does)
from iabev_plugin.models.detectors import BEVDepth

SCOPE = 'otherdet'
BATCH, NUM_CAMS = 2, 2
IMG_HW = (64, 128)
STRIDE, STEREO_STRIDE = 16, 4
FEAT_HW = (IMG_HW[0] // STRIDE, IMG_HW[1] // STRIDE)
DEPTH_BINS = (2.0, 42.0, 2.0)                        # 20 bins
NUM_BINS = 20
BEV_RANGE, BEV_CELL = (-40.0, 40.0), 4.0             # 20 x 20 cells
NUM_BEV = int((BEV_RANGE[1] - BEV_RANGE[0]) / BEV_CELL)
FOCAL = 64.0
CAM_HEIGHT = 1.5
CAM_YAWS_DEG = (0.0, 180.0)                          # front, back
EGO_MOTION_M = 0.5                                   # forward between T-1 and T
OBJECTS_PER_IMAGE = 3
LIDAR_EVERY = 4                                      # LiDAR on every 4th px
NUM_STEPS = 8
LR = 5e-3


# ------------------------------------------------------------ the detector --
class PlainEncoder(nn.Module):
    """Four stride-2 conv blocks: stride-4 (stereo) and stride-16 features."""

    def __init__(self, stereo_channels: int, out_channels: int):
        super().__init__()

        def block(c_in, c_out):
            return nn.Sequential(nn.Conv2d(c_in, c_out, 3, 2, 1, bias=False),
                                 nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))
        self.stem = nn.Sequential(block(3, stereo_channels),
                                  block(stereo_channels, stereo_channels))
        self.down = nn.Sequential(block(stereo_channels, out_channels),
                                  block(out_channels, out_channels))

    def forward(self, x):
        stereo = self.stem(x)
        return self.down(stereo), stereo


class PlainDepthNet(BaseModule):
    """The foreign shared depth network, with the interface SPM wraps:
    ``forward_features(x, cam) -> dict(depth_feat, context)`` and
    ``depth_logit_conv``; ``cam`` is this detector's own camera descriptor
    (B, N, 4): fx, fy, cx, cy over the image width."""

    def __init__(self, in_channels, mid_channels, context_channels,
                 depth_channels, init_cfg=None):
        super().__init__(init_cfg=init_cfg)
        self.in_channels, self.mid_channels = in_channels, mid_channels
        self.context_channels = context_channels
        self.depth_channels = depth_channels
        self.trunk = nn.Sequential(
            nn.Conv2d(in_channels, mid_channels, 3, padding=1), nn.ReLU())
        self.cam_gate = nn.Linear(4, mid_channels)
        self.context_conv = nn.Conv2d(mid_channels, context_channels, 1)
        self.depth_logit_conv = nn.Conv2d(mid_channels, depth_channels, 1)

    def forward_features(self, x, cam):
        gate = torch.sigmoid(self.cam_gate(cam.flatten(0, 1)))[..., None, None]
        feat = self.trunk(x) * gate
        return dict(depth_feat=feat, context=self.context_conv(feat))


class OtherLSSDetector(BaseModel):
    """Encoder -> SPM (mono) + SBL (stereo of T vs T-1) -> lift-splat -> BEV
    heatmap.  Only frame T is lifted; T-1 only feeds the stereo."""

    def __init__(self, instance_parser, depth_net, stereo,
                 instance_depth_loss, stereo_channels=8, img_channels=32,
                 context_channels=8, data_preprocessor=None, init_cfg=None):
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        registry = OTHER_MODELS[0]
        self.encoder = PlainEncoder(stereo_channels, img_channels)
        self.parser = registry.build(instance_parser)
        self.depth_net = registry.build(depth_net)
        self.stereo = registry.build(stereo)
        self.instance_loss = registry.build(instance_depth_loss)
        self.head = nn.Sequential(
            nn.Conv2d(context_channels, 16, 3, padding=1), nn.ReLU(),
            nn.Conv2d(16, 1, 3, padding=1))

    def lift_splat(self, depth, context, cam2img, cam2ego):
        """(B*N, D, h, w) x (B*N, C, h, w) -> (B, C, Y, X) by index_add."""
        num_img, num_d, h, w = depth.shape
        v, u = torch.meshgrid(torch.arange(h) * STRIDE + (STRIDE - 1) / 2,
                              torch.arange(w) * STRIDE + (STRIDE - 1) / 2,
                              indexing='ij')
        d = DEPTH_BINS[0] + DEPTH_BINS[2] * (torch.arange(num_d) + 0.5)
        pix = torch.stack([u.expand(num_d, h, w) * d[:, None, None],
                           v.expand(num_d, h, w) * d[:, None, None],
                           d[:, None, None].expand(num_d, h, w),
                           torch.ones(num_d, h, w)], -1)     # (D, h, w, 4)
        img2ego = cam2ego.flatten(0, 1) @ torch.linalg.inv(
            cam2img.flatten(0, 1))                           # (B*N, 4, 4)
        pts = torch.einsum('iab,dhwb->idhwa', img2ego, pix)  # (B*N, D, h, w, 4)
        ix = torch.floor((pts[..., 0] - BEV_RANGE[0]) / BEV_CELL).long()
        iy = torch.floor((pts[..., 1] - BEV_RANGE[0]) / BEV_CELL).long()
        ok = (ix >= 0) & (ix < NUM_BEV) & (iy >= 0) & (iy < NUM_BEV)
        sample = torch.arange(num_img) // NUM_CAMS
        flat = (sample.view(-1, 1, 1, 1) * NUM_BEV + iy) * NUM_BEV + ix
        feats = depth[:, :, None] * context[:, None]         # (B*N, D, C, h, w)
        feats = feats.permute(0, 1, 3, 4, 2)[ok]             # (K, C)
        bev = context.new_zeros(BATCH * NUM_BEV * NUM_BEV, context.shape[1])
        bev = bev.index_add(0, flat[ok], feats)
        return bev.view(BATCH, NUM_BEV, NUM_BEV, -1).permute(0, 3, 1, 2)

    def forward(self, inputs, data_samples=None, mode='loss'):
        imgs, geo = inputs['imgs'], inputs['geometry']
        feat_t, stereo_t = self.encoder(imgs[:, 0].flatten(0, 1))
        with torch.no_grad():
            _, stereo_prev = self.encoder(imgs[:, 1].flatten(0, 1))
        objects = self.parser(data_samples, 0, NUM_CAMS, IMG_HW)
        cam = geo['cam2img'][:, 0, :, [0, 1, 0, 1], [0, 1, 2, 2]] / IMG_HW[1]
        mono = self.depth_net(feat_t, cam, objects)
        sbl = self.stereo(stereo_t, stereo_prev,
                          cam2img_cur=geo['cam2img'][:, 0],
                          cam2img_prev=geo['cam2img'][:, 1],
                          img_aug_cur=geo['img_aug'][:, 0],
                          img_aug_prev=geo['img_aug'][:, 1],
                          cur2prev_cam=geo['cur2prev_cam'], objects=objects)
        # own fusion: stereo logits added at the object pixels
        flat = mono['depth_logits'].permute(0, 2, 3, 1).reshape(-1, NUM_BINS)
        flat = flat.index_add(0, objects.pixel_index, sbl['stereo_logits'])
        logits = flat.view(-1, *FEAT_HW, NUM_BINS).permute(0, 3, 1, 2)
        bev = self.lift_splat(logits.softmax(1), mono['context'],
                              geo['cam2img'][:, 0], geo['cam2ego'])
        heat = self.head(bev)[:, 0]
        if mode != 'loss':
            return heat
        target = torch.stack([s.bev_target for s in data_samples])
        gt_depth = torch.stack([s.gt_depth for s in data_samples]).flatten(0, 1)
        gt_box = torch.stack([s.gt_depth_box for s in data_samples]
                             ).flatten(0, 1)
        losses = dict(loss_heatmap=F.binary_cross_entropy_with_logits(
            heat, target, pos_weight=torch.tensor(20.0)))
        losses['loss_depth'] = self.dense_depth_loss(logits, gt_depth)
        losses.update(self.instance_loss(mono['depth_logits'], objects,
                                         gt_depth, gt_box))
        return losses

    @staticmethod
    def dense_depth_loss(logits, gt_depth):
        """CE against the bin of the nearest point of every feature cell."""
        d = gt_depth.unflatten(1, (FEAT_HW[0], STRIDE)).unflatten(
            3, (FEAT_HW[1], STRIDE))
        d = torch.where(d > 0, d, torch.full_like(d, math.inf)).amin((2, 4))
        index = torch.floor((d - DEPTH_BINS[0]) / DEPTH_BINS[2])
        ok = torch.isfinite(d) & (index >= 0) & (index < NUM_BINS)
        return F.cross_entropy(logits.permute(0, 2, 3, 1)[ok],
                               index[ok].long())


OTHER_MODELS = []   # the scope's registry, created by the fixture


@pytest.fixture(scope='module')
def other_scope():
    """The foreign registry scope (removed from mmengine's tree afterwards)."""
    registry = Registry('model', parent=MMENGINE_MODELS, scope=SCOPE)
    registry.register_module(module=OtherLSSDetector)
    registry.register_module(module=PlainDepthNet)
    OTHER_MODELS.append(registry)
    # mmengine imports ``<scope>.registry`` when it switches to a scope
    package = types.ModuleType(SCOPE)
    package.registry = types.ModuleType(f'{SCOPE}.registry')
    package.registry.MODELS = registry
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, SCOPE, package)
        mp.setitem(sys.modules, f'{SCOPE}.registry', package.registry)
        with DefaultScope.overwrite_default_scope(SCOPE):
            yield registry
    OTHER_MODELS.clear()
    MMENGINE_MODELS._children.pop(SCOPE, None)


CONFIG = dict(
    type='OtherLSSDetector',
    instance_parser=dict(type='iabev.InstanceParser', stride=STRIDE,
                         score_thr=0.3),
    depth_net=dict(type='iabev.StructuralPriorsDepthNet',
                   depth_net=dict(type='PlainDepthNet', in_channels=32,
                                  mid_channels=16, context_channels=8,
                                  depth_channels=NUM_BINS),
                   num_groups=6, decoder_mode='category'),
    stereo=dict(type='iabev.SelfBoostingStereo', in_channels=8,
                depth_bins=DEPTH_BINS, rounds=2, num_hypotheses=[6, 10],
                sigma_thr=1.0, num_groups=4, conv_channels=[4]),
    instance_depth_loss=dict(type='iabev.InstanceDepthLoss',
                             depth_bins=DEPTH_BINS),
)


# --------------------------------------------------------------- the data --
def _camera_matrices():
    """cam2img (4, 4) and cam2ego (N, 4, 4): x right, y down, z forward."""
    cam2img = torch.eye(4)
    cam2img[0, 0] = cam2img[1, 1] = FOCAL
    cam2img[0, 2], cam2img[1, 2] = (IMG_HW[1] - 1) / 2, (IMG_HW[0] - 1) / 2
    cam2ego = []
    for yaw in CAM_YAWS_DEG:
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        m = torch.eye(4)
        m[:3, :3] = torch.tensor([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        m[2, 3] = CAM_HEIGHT
        cam2ego.append(m)
    return cam2img, torch.stack(cam2ego)


def make_batch(seed=0):
    """Images with bright object rectangles, 2D instances of both frames,
    sparse LiDAR depth on the objects, BEV heatmap targets at the objects'
    centres (back-projected with the objects' depths)."""
    g = torch.Generator().manual_seed(seed)
    cam2img, cam2ego = _camera_matrices()
    h, w = IMG_HW
    imgs = torch.rand(BATCH, 2, NUM_CAMS, 3, h, w, generator=g) * 0.2
    samples = []
    for b in range(BATCH):
        masks, boxes, labels, img_index, frame_index, gt_index = \
            [], [], [], [], [], []
        gt_depth = torch.zeros(NUM_CAMS, h, w)
        gt_box = torch.full((NUM_CAMS, h, w), -1, dtype=torch.long)
        target = torch.zeros(NUM_BEV, NUM_BEV)
        num_gt = 0
        for n in range(NUM_CAMS):
            for _ in range(OBJECTS_PER_IMAGE):
                bh = int(torch.randint(16, 40, (1,), generator=g))
                bw = int(torch.randint(16, 48, (1,), generator=g))
                y0 = int(torch.randint(0, h - bh, (1,), generator=g))
                x0 = int(torch.randint(0, w - bw, (1,), generator=g))
                depth = float(torch.empty(1).uniform_(6.0, 30.0, generator=g))
                label = int(torch.randint(0, 10, (1,), generator=g))
                for f in range(2):
                    dx = -2 * f                   # the object moves in T-1
                    mask = torch.zeros(h, w, dtype=torch.bool)
                    mask[y0:y0 + bh, max(x0 + dx, 0):x0 + dx + bw] = True
                    imgs[b, f, n, :, mask] += 0.6
                    masks.append(mask)
                    ys, xs = mask.nonzero(as_tuple=True)
                    boxes.append(torch.tensor([xs.min() - 0.5, ys.min() - 0.5,
                                               xs.max() + 0.5, ys.max() + 0.5]))
                    labels.append(label)
                    img_index.append(n)
                    frame_index.append(f)
                    gt_index.append(num_gt if f == 0 else -1)
                lidar = torch.zeros(h, w, dtype=torch.bool)
                lidar[y0:y0 + bh:LIDAR_EVERY, x0:x0 + bw:LIDAR_EVERY] = True
                ramp = torch.linspace(0, 1.0, bw)[None].expand(bh, bw)
                gt_depth[n][lidar] = (depth + ramp)[
                    lidar[y0:y0 + bh, x0:x0 + bw]]
                gt_box[n][lidar] = num_gt
                centre = torch.tensor([(x0 + (bw - 1) / 2) * depth,
                                       (y0 + (bh - 1) / 2) * depth, depth, 1.0])
                ego = cam2ego[n] @ torch.linalg.inv(cam2img) @ centre
                ix = int((ego[0] - BEV_RANGE[0]) // BEV_CELL)
                iy = int((ego[1] - BEV_RANGE[0]) // BEV_CELL)
                if 0 <= ix < NUM_BEV and 0 <= iy < NUM_BEV:
                    target[iy, ix] = 1.0
                num_gt += 1
        count = len(masks)
        sample = BaseDataElement(
            gt_depth=gt_depth, gt_depth_box=gt_box, bev_target=target,
            instances_2d=InstanceData(
                masks=torch.stack(masks), boxes=torch.stack(boxes).float(),
                labels=torch.tensor(labels), scores=torch.ones(count),
                img_index=torch.tensor(img_index),
                frame_index=torch.tensor(frame_index),
                gt_index=torch.tensor(gt_index)))
        samples.append(sample)
    cur2prev = torch.eye(4)
    cur2prev[2, 3] = EGO_MOTION_M      # camera T is ahead of camera T-1
    geometry = dict(
        cam2img=cam2img.expand(BATCH, 2, NUM_CAMS, 4, 4).clone(),
        img_aug=torch.eye(4).expand(BATCH, 2, NUM_CAMS, 4, 4).clone(),
        cur2prev_cam=cur2prev.expand(BATCH, NUM_CAMS, 4, 4).clone(),
        cam2ego=cam2ego.expand(BATCH, NUM_CAMS, 4, 4).clone())
    return dict(imgs=(imgs - 0.5) / 0.3, geometry=geometry), samples


# ------------------------------------------------------------------- tests --
@pytest.fixture(scope='module', autouse=True)
def one_thread(suite_threads):
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(threads)


def test_foreign_detector_builds_iabev_components_from_config(other_scope):
    torch.manual_seed(0)
    model = other_scope.build(CONFIG)
    assert type(model) is OtherLSSDetector
    assert not any(isinstance(m, BEVDepth) for m in model.modules())
    names = {type(model.parser).__name__, type(model.depth_net).__name__,
             type(model.stereo).__name__, type(model.instance_loss).__name__}
    assert names == {'InstanceParser', 'StructuralPriorsDepthNet',
                     'SelfBoostingStereo', 'InstanceDepthLoss'}
    for module in (model.parser, model.depth_net, model.stereo,
                   model.instance_loss):
        assert type(module).__module__.startswith('iabev_plugin.models.')
    # SPM wraps the foreign shared depth net, resolved in the foreign scope
    assert type(model.depth_net.depth_net) is PlainDepthNet
    assert len(model.depth_net.decoders) == 6


def test_foreign_detector_trains_with_the_iabev_components(other_scope):
    torch.manual_seed(0)
    model = other_scope.build(CONFIG)
    model.init_weights()
    model.train()
    inputs, samples = make_batch()
    objects = model.parser(samples, 0, NUM_CAMS, IMG_HW)
    assert objects.num_objects >= BATCH * NUM_CAMS * 2
    objects.validate()
    present = set(objects.group.tolist())
    optimizer = torch.optim.AdamW(model.parameters(), lr=LR)
    history = []
    for step in range(NUM_STEPS):
        losses = model(inputs, samples, mode='loss')
        assert set(losses) == {'loss_heatmap', 'loss_depth', 'loss_abs',
                               'loss_rel'}
        for name, value in losses.items():
            assert torch.isfinite(value), (step, name)
        total = sum(losses.values())
        optimizer.zero_grad()
        total.backward()
        if step == 0:
            # gradients reached every iabev module that had work to do
            for g in range(6):
                grad = model.depth_net.decoders[g].conv.weight.grad
                assert torch.isfinite(grad).all()
                assert (grad.abs().sum() > 0) == (g in present), g
            for name, p in model.stereo.matcher.named_parameters():
                assert p.grad is not None and p.grad.abs().sum() > 0, name
            grad = model.depth_net.depth_net.depth_logit_conv.weight.grad
            assert grad.abs().sum() > 0
        optimizer.step()
        history.append({k: v.item() for k, v in losses.items()}
                       | {'total': total.item()})
    assert losses['loss_abs'].item() > 0 and losses['loss_rel'].item() > 0
    first, last = history[0], history[-1]
    assert last['total'] < 0.5 * first['total'], history
    for key in ('loss_heatmap', 'loss_abs', 'loss_rel'):
        assert last[key] < first[key], (key, history)
    # after a step the decoders' gates learn too (their last conv moved)
    for g in present:
        grad = model.depth_net.decoders[g].box_embed.weight.grad
        assert grad.abs().sum() > 0, g
