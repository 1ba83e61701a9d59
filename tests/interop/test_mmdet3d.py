"""The plugin inside mmdetection3d 1.4.0 (pure wheels, mmcv-lite, CPU).

Exercised here: mmdet3d's config inheritance (``mmdet3d::`` bases) and
``custom_imports``, its ``MODELS`` registry and default scope,
``Det3DDataSample``, ``LiDARInstance3DBoxes`` (9-dof, gravity centre),
``CenterHead`` (``loss`` with ``GaussianFocalLoss`` / ``L1Loss`` of mmdet,
``predict_by_feat`` with ``nms_type='circle'``, numba) and its
``CenterPointBBoxCoder``.  Compiled mmcv ops (rotated NMS, rotated IoU) are
checked to raise with the ``mmcv._ext`` stand-in of
:mod:`iabev_plugin.compat.mmcv_lite` (imported by this folder's conftest).
"""
import copy
import importlib
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn
from mmengine.config import Config
from mmengine.registry import DefaultScope
from mmengine.structures import BaseDataElement, InstanceData

pytest.importorskip('mmdet3d', reason='mmdet3d is not installed; make '
                    'install-mmdet3d installs the pure wheels (mmcv-lite '
                    '2.1.0, mmdet 3.3.0, mmdet3d 1.4.0) without changing our '
                    'pins')

from mmdet3d.registry import MODELS as MMDET3D_MODELS  # noqa: E402
from mmdet3d.structures import (Det3DDataSample,  # noqa: E402
                                LiDARInstance3DBoxes)
from mmengine.model import BaseModule  # noqa: E402

import iabev_plugin  # noqa: F401,E402
from iabev_plugin.compat.mmcv_lite import MmcvLiteOpUnavailable  # noqa: E402
from iabev_plugin.models.depth import (InstanceParser,  # noqa: E402
                                       SelfBoostingStereo,
                                       StructuralPriorsDepthNet)
from iabev_plugin.models.depth.camera_params import \
    build_mlp_input  # noqa: E402
from iabev_plugin.models.detectors import IABEV  # noqa: E402
from iabev_plugin.models.heads import CenterHead as OurCenterHead  # noqa: E402
from iabev_plugin.models.losses import InstanceDepthLoss  # noqa: E402
from iabev_plugin.models.view_transformers import (  # noqa: E402
    BEVFusionViewTransform, LSSViewTransformer)
from iabev_plugin.registry import MODELS  # noqa: E402
from iabev_plugin.structures.classes import NUSCENES_CLASSES  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
MIXED_CONFIG = HERE / 'configs' / 'mixed_lss_centerhead.py'
BEVFUSION_CONFIG = REPO / 'examples' / 'mmdet3d' / \
    'bevfusion_iabev_view_transform.py'
BEVFUSION_BASE = 'bevfusion_lidar-cam_voxel0075_second_secfpn_8xb4-cyclic-20e_nus-3d.py'
TINY_IABEV = REPO / 'configs' / 'tests' / 'iabev_tiny_synthetic.py'
# mmcv's ops loaded against iabev_plugin.compat.mmcv_lite's stand-in
STAND_IN = getattr(importlib.import_module('mmcv.ops.nms').ext_module,
                   'IS_STAND_IN', False)

BATCH, NUM_CAMS = 2, 2
IMG_HW, STRIDE = (64, 128), 16
FEAT_HW = (IMG_HW[0] // STRIDE, IMG_HW[1] // STRIDE)
FOCAL, CAM_HEIGHT = 64.0, 1.5
CAM_YAWS_DEG = (0.0, 180.0)
OBJECTS_PER_IMAGE = 3
SIZES = {0: (4.5, 1.9, 1.6), 5: (2.5, 0.5, 1.0), 8: (0.7, 0.7, 1.8)}
NUM_STEPS, LR = 6, 5e-3


@pytest.fixture(scope='module', autouse=True)
def one_thread(suite_threads):
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(threads)


# --------------------------------------------- an mmdet3d-side LSS detector --
class InteropLSSDetector(BaseModule):
    """A minimal mmdet3d-side camera detector: its own encoder and BEV conv,
    our parser / SPM / LSS / instance loss, mmdet3d's CenterHead.  Every
    child is built through mmdet3d's ``MODELS``, as an mmdet3d detector does.
    """

    def __init__(self, img_channels, bev_channels, instance_parser, depth_net,
                 stereo, instance_depth_loss, view_transformer, bbox_head,
                 train_cfg, test_cfg, init_cfg=None):
        super().__init__(init_cfg=init_cfg)
        layers, c_in = [], 3
        for c_out in (8, 8, img_channels, img_channels):   # stride 16
            layers += [nn.Conv2d(c_in, c_out, 3, 2, 1), nn.BatchNorm2d(c_out),
                       nn.ReLU(inplace=True)]
            c_in = c_out
        self.encoder = nn.Sequential(*layers)
        self.instance_parser = MMDET3D_MODELS.build(instance_parser)
        self.depth_net = MMDET3D_MODELS.build(depth_net)
        self.stereo = MMDET3D_MODELS.build(stereo)
        self.instance_depth_loss = MMDET3D_MODELS.build(instance_depth_loss)
        self.view_transformer = MMDET3D_MODELS.build(view_transformer)
        self.bev_conv = nn.Sequential(
            nn.Conv2d(self.depth_net.context_channels, bev_channels, 3,
                      padding=1), nn.ReLU(inplace=True))
        self.bbox_head = MMDET3D_MODELS.build(dict(
            bbox_head, train_cfg=train_cfg['pts'], test_cfg=test_cfg['pts']))

    def bev_features(self, inputs, data_samples):
        imgs, geo = inputs['imgs'], inputs['geometry']
        feats = self.encoder(imgs.flatten(0, 1))
        objects = self.instance_parser(data_samples, 0, NUM_CAMS, IMG_HW)
        mlp_input = build_mlp_input(geo['cam2img'], geo['img_aug'],
                                    geo['cam2lidar'], geo['bda'])
        depth = self.depth_net(feats, mlp_input, objects)
        bev = self.view_transformer(depth['depth_logits'].softmax(1),
                                    depth['context'], geo['cam2img'],
                                    geo['img_aug'], geo['cam2bev'])
        return [self.bev_conv(bev)], depth, objects

    def loss(self, inputs, data_samples):
        feats, depth, objects = self.bev_features(inputs, data_samples)
        losses = dict(self.bbox_head.loss(feats, data_samples))
        gt_depth = torch.stack([s.gt_depth for s in data_samples]).flatten(0, 1)
        gt_box = torch.stack([s.gt_depth_box for s in data_samples]
                             ).flatten(0, 1)
        losses.update(self.instance_depth_loss(depth['depth_logits'], objects,
                                               gt_depth, gt_box))
        return losses, objects


@pytest.fixture(scope='module')
def mmdet3d_scope():
    MMDET3D_MODELS.register_module(module=InteropLSSDetector)
    with DefaultScope.overwrite_default_scope('mmdet3d'):
        yield
    MMDET3D_MODELS._module_dict.pop('InteropLSSDetector', None)


@pytest.fixture(scope='module')
def mixed_cfg():
    cfg = Config.fromfile(str(MIXED_CONFIG))     # imports iabev_plugin
    assert cfg.default_scope == 'mmdet3d'
    assert cfg.custom_imports.imports == ['iabev_plugin']
    return cfg


# --------------------------------------------------------------- the data --
def camera_matrices():
    """cam2img (4, 4); cam2lidar (N, 4, 4): x right, y down, z forward."""
    cam2img = torch.eye(4)
    cam2img[0, 0] = cam2img[1, 1] = FOCAL
    cam2img[0, 2], cam2img[1, 2] = (IMG_HW[1] - 1) / 2, (IMG_HW[0] - 1) / 2
    cam2lidar = []
    for yaw in CAM_YAWS_DEG:
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        m = torch.eye(4)
        m[:3, :3] = torch.tensor([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        m[2, 3] = CAM_HEIGHT
        cam2lidar.append(m)
    return cam2img, torch.stack(cam2lidar)


def make_batch(seed=0, sample_type=Det3DDataSample):
    """Images with bright object rectangles; per object a 2D instance, sparse
    LiDAR depth on it and a 9-dof LiDAR box at its back-projected centre."""
    g = torch.Generator().manual_seed(seed)
    cam2img, cam2lidar = camera_matrices()
    h, w = IMG_HW
    imgs = torch.rand(BATCH, NUM_CAMS, 3, h, w, generator=g) * 0.2
    samples = []
    for b in range(BATCH):
        masks, boxes2d, labels2d, img_index, boxes3d, labels3d = \
            [], [], [], [], [], []
        gt_depth = torch.zeros(NUM_CAMS, h, w)
        gt_box = torch.full((NUM_CAMS, h, w), -1, dtype=torch.long)
        for n in range(NUM_CAMS):
            for _ in range(OBJECTS_PER_IMAGE):
                label = [0, 5, 8][int(torch.randint(0, 3, (1,), generator=g))]
                bh = int(torch.randint(16, 32, (1,), generator=g))
                bw = int(torch.randint(16, 40, (1,), generator=g))
                y0 = int(torch.randint(0, h - bh, (1,), generator=g))
                x0 = int(torch.randint(0, w - bw, (1,), generator=g))
                depth = float(torch.empty(1).uniform_(8.0, 30.0, generator=g))
                mask = torch.zeros(h, w, dtype=torch.bool)
                mask[y0:y0 + bh, x0:x0 + bw] = True
                imgs[b, n, :, mask] += 0.6
                k = len(boxes3d)
                lidar = torch.zeros(h, w, dtype=torch.bool)
                lidar[y0:y0 + bh:3, x0:x0 + bw:3] = True
                gt_depth[n][lidar] = depth + torch.rand(
                    int(lidar.sum()), generator=g)
                gt_box[n][lidar] = k
                uv = torch.tensor([(x0 + (bw - 1) / 2) * depth,
                                   (y0 + (bh - 1) / 2) * depth, depth, 1.0])
                centre = (cam2lidar[n] @ torch.linalg.inv(cam2img) @ uv)[:3]
                yaw = float(torch.empty(1).uniform_(-math.pi, math.pi,
                                                    generator=g))
                vel = torch.randn(2, generator=g).tolist()
                boxes3d.append([*centre.tolist(), *SIZES[label], yaw, *vel])
                labels3d.append(label)
                masks.append(mask)
                boxes2d.append([x0 - 0.5, y0 - 0.5, x0 + bw - 0.5,
                                y0 + bh - 0.5])
                labels2d.append(label)
                img_index.append(n)
        count = len(masks)
        instances_2d = InstanceData(
            masks=torch.stack(masks), boxes=torch.tensor(boxes2d),
            labels=torch.tensor(labels2d), scores=torch.ones(count),
            img_index=torch.tensor(img_index),
            frame_index=torch.zeros(count, dtype=torch.long),
            gt_index=torch.arange(count))
        gt_3d = InstanceData(
            bboxes_3d=LiDARInstance3DBoxes(torch.tensor(boxes3d), box_dim=9,
                                           origin=(0.5, 0.5, 0.5)),
            labels_3d=torch.tensor(labels3d))
        sample = sample_type(metainfo=dict(box_type_3d=LiDARInstance3DBoxes,
                                           sample_idx=b))
        sample.gt_instances_3d = gt_3d
        sample.instances_2d = instances_2d
        sample.gt_depth = gt_depth
        sample.gt_depth_box = gt_box
        samples.append(sample)
    geometry = dict(
        cam2img=cam2img.expand(BATCH, NUM_CAMS, 4, 4).clone(),
        img_aug=torch.eye(4).expand(BATCH, NUM_CAMS, 4, 4).clone(),
        cam2lidar=cam2lidar.expand(BATCH, NUM_CAMS, 4, 4).clone(),
        bda=torch.eye(4).expand(BATCH, 4, 4).clone())
    geometry['cam2bev'] = geometry['cam2lidar']
    return dict(imgs=(imgs - 0.5) / 0.3, geometry=geometry), samples


# ------------------------------------------------------------------- tests --
def test_mmdet3d_config_builds_the_four_components(mixed_cfg, mmdet3d_scope):
    """Through mmdet3d's MODELS, under its default scope, unscoped children."""
    model_cfg = mixed_cfg.model
    expected = dict(instance_parser=InstanceParser,
                    depth_net=StructuralPriorsDepthNet,
                    stereo=SelfBoostingStereo,
                    instance_depth_loss=InstanceDepthLoss,
                    view_transformer=LSSViewTransformer)
    for key, cls in expected.items():
        module = MMDET3D_MODELS.build(copy.deepcopy(model_cfg[key]))
        assert type(module) is cls, key
    torch.manual_seed(0)
    spm = MMDET3D_MODELS.build(copy.deepcopy(model_cfg.depth_net))
    torch.manual_seed(0)
    with DefaultScope.overwrite_default_scope('iabev'):
        reference = MODELS.build(copy.deepcopy(model_cfg.depth_net))
    assert type(spm.depth_net).__module__.startswith('iabev_plugin.')
    for (k, a), (_, b) in zip(spm.state_dict().items(),
                              reference.state_dict().items()):
        assert torch.equal(a, b), k
    # mmdet3d's own CenterHead from the same config and scope
    model = MMDET3D_MODELS.build(copy.deepcopy(model_cfg))
    assert type(model.bbox_head).__module__.startswith('mmdet3d.')
    assert len(model.bbox_head.task_heads) == 6


def test_mmdet3d_data_samples_go_into_instance_parser(mixed_cfg,
                                                       mmdet3d_scope):
    parser = MMDET3D_MODELS.build(copy.deepcopy(mixed_cfg.model.instance_parser))
    _, samples = make_batch(sample_type=Det3DDataSample)
    _, plain = make_batch(sample_type=BaseDataElement)
    assert isinstance(samples[0], Det3DDataSample)
    objects = parser(samples, 0, NUM_CAMS, IMG_HW)
    reference = parser(plain, 0, NUM_CAMS, IMG_HW)
    objects.validate()
    assert objects.num_images == BATCH * NUM_CAMS
    assert objects.num_objects > BATCH * NUM_CAMS
    for name in ('pixel_index', 'object_id', 'image_index', 'label', 'group',
                 'gt_index'):
        assert torch.equal(getattr(objects, name), getattr(reference, name))
    # SPM groups of car / barrier / pedestrian: three different ones
    groups = dict(zip(objects.label.tolist(), objects.group.tolist()))
    assert len(set(groups.values())) == len(groups)


def test_our_bev_trains_mmdet3d_center_head(mixed_cfg, mmdet3d_scope):
    torch.manual_seed(0)
    model = MMDET3D_MODELS.build(copy.deepcopy(mixed_cfg.model))
    model.init_weights()
    model.train()
    inputs, samples = make_batch()
    optimizer = torch.optim.AdamW(model.parameters(), lr=LR)
    history = []
    for step in range(NUM_STEPS):
        losses, objects = model.loss(inputs, samples)
        assert {f'task{t}.loss_heatmap' for t in range(6)} <= set(losses)
        assert {'loss_abs', 'loss_rel'} <= set(losses)
        for name, value in losses.items():
            assert torch.isfinite(value), (step, name)
        total = sum(losses.values())
        optimizer.zero_grad()
        total.backward()
        if step == 0:
            present = set(objects.group.tolist())
            assert len(present) == 3
            for g, decoder in enumerate(model.depth_net.decoders):
                grad = decoder.conv.weight.grad
                assert (grad.abs().sum() > 0) == (g in present), g
            trunk = model.depth_net.depth_net
            assert trunk.depth_logit_conv.weight.grad.abs().sum() > 0
            assert trunk.context_conv.weight.grad.abs().sum() > 0
            assert model.encoder[0].weight.grad.abs().sum() > 0
        optimizer.step()
        history.append({k: v.item() for k, v in losses.items()}
                       | {'total': total.item()})
    assert history[-1]['total'] < history[0]['total'], history
    heat = [sum(h[f'task{t}.loss_heatmap'] for t in (0, 3, 5)) for h in history]
    assert heat[-1] < heat[0], heat

    # predict with circle NMS (numba): at most post_max_size per task, no two
    # kept centres of a task within its radius (squared distance, m^2)
    model.eval()
    with torch.no_grad():
        feats, _, _ = model.bev_features(inputs, samples)
        preds = model.bbox_head.predict_by_feat(
            model.bbox_head(feats), [s.metainfo for s in samples])
    test_cfg = mixed_cfg.model.test_cfg.pts
    starts = np.cumsum([0] + [t['num_class'] for t in
                              mixed_cfg.model.bbox_head.tasks])
    for pred in preds:
        assert isinstance(pred.bboxes_3d, LiDARInstance3DBoxes)
        assert pred.bboxes_3d.tensor.shape[1] == 9
        assert len(pred.scores_3d) > 6
        labels = pred.labels_3d.long()
        assert 0 <= labels.min() and labels.max() < len(NUSCENES_CLASSES)
        xy = pred.bboxes_3d.tensor[:, :2]
        for t, radius in enumerate(test_cfg.min_radius):
            sel = (labels >= starts[t]) & (labels < starts[t + 1])
            assert int(sel.sum()) <= test_cfg.post_max_size
            d2 = torch.cdist(xy[sel], xy[sel]).pow(2)
            d2.fill_diagonal_(math.inf)
            assert (d2 > radius).all(), t


@pytest.mark.skipif(not STAND_IN, reason='a compiled mmcv is installed')
def test_compiled_ops_raise_with_the_stand_in(mixed_cfg, mmdet3d_scope):
    """What needs compiled mmcv ops: rotated NMS (CenterHead's
    nms_type='rotate') and rotated IoU of 3D boxes."""
    cfg = copy.deepcopy(mixed_cfg.model)
    cfg.test_cfg.pts.nms_type = 'rotate'
    model = MMDET3D_MODELS.build(cfg)
    model.eval()
    inputs, samples = make_batch()
    with torch.no_grad():
        feats, _, _ = model.bev_features(inputs, samples)
        with pytest.raises(MmcvLiteOpUnavailable,
                           match=r'mmcv\._ext\.nms_rotated is a compiled mmcv '
                                 r'op, and mmcv-lite has no compiled ops'):
            model.bbox_head.predict_by_feat(model.bbox_head(feats),
                                            [s.metainfo for s in samples])
    boxes = samples[0].gt_instances_3d.bboxes_3d
    with pytest.raises(MmcvLiteOpUnavailable,
                       match=r'mmcv\._ext\.box_iou_rotated is a compiled '
                             r'mmcv op, and mmcv-lite has no compiled ops'):
        LiDARInstance3DBoxes.overlaps(boxes, boxes)


def test_full_iabev_builds_under_the_mmdet3d_scope(mmdet3d_scope):
    """``iabev.IABEV`` in an mmdet3d config: no ``_scope_`` needed; its
    ``CenterHead`` is ours although mmdet3d has one of the same name."""
    cfg = Config.fromfile(str(TINY_IABEV)).model.to_dict()
    torch.manual_seed(0)
    model = MMDET3D_MODELS.build(dict(cfg, type='iabev.IABEV'))
    assert type(model) is IABEV
    assert type(model.bbox_head) is OurCenterHead
    assert type(model.data_preprocessor).__name__ == 'BEVDataPreprocessor'
    torch.manual_seed(0)
    with DefaultScope.overwrite_default_scope('iabev'):
        reference = MODELS.build(cfg)
    state, ref = model.state_dict(), reference.state_dict()
    assert state.keys() == ref.keys()
    for key in state:
        assert torch.equal(state[key], ref[key]), key


def test_bevfusion_example_needs_mmdet3d_root(monkeypatch):
    """Without MMDET3D_ROOT the example is a clear error, not a path next to
    itself; BEVFusion's projects/ is not in the wheel (so CI has only the
    stand-in below)."""
    monkeypatch.delenv('MMDET3D_ROOT', raising=False)
    with pytest.raises(KeyError, match='MMDET3D_ROOT'):
        Config.fromfile(str(BEVFUSION_CONFIG), import_custom_modules=False)
    wheel = Path(importlib.util.find_spec('mmdet3d').origin).parent
    assert not list(wheel.rglob('BEVFusion')), 'the wheel ships BEVFusion now'
    header = BEVFUSION_CONFIG.read_text()
    assert 'PYTHONPATH=/path/to/mmdetection3d' in header


def test_readme_bevfusion_config_swaps_in_the_adapter(tmp_path, mmdet3d_scope,
                                                      monkeypatch):
    """examples/mmdet3d/bevfusion_iabev_view_transform.py on a stand-in of
    BEVFusion's nuScenes config (projects/ is not in the wheel): the view
    transform becomes ours and runs on BEVFusion's matrices."""
    base_dir = tmp_path / 'projects' / 'BEVFusion' / 'configs'
    base_dir.mkdir(parents=True)
    (base_dir / BEVFUSION_BASE).write_text(
        (HERE / 'configs' / 'bevfusion_base_stand_in.py').read_text())
    monkeypatch.setenv('MMDET3D_ROOT', str(tmp_path))
    cfg = Config.fromfile(str(BEVFUSION_CONFIG), import_custom_modules=False)
    assert cfg.custom_imports.imports[0] == 'iabev_plugin.compat.bevfusion_ops'
    assert 'iabev_plugin' in cfg.custom_imports.imports
    # the 2D instances SPM parses, right after BEVFusion's ImageAug3D, and
    # passed on as metainfo
    train = [t.type for t in cfg.train_dataloader.dataset.dataset.pipeline]
    test = [t.type for t in cfg.val_dataloader.dataset.pipeline]
    assert train == ['LoadAnnotations3D', 'ImageAug3D',
                     'iabev.BEVFusionProjectedInstances2D', 'Pack3DDetInputs']
    assert test == ['ImageAug3D', 'iabev.BEVFusionProjectedInstances2D',
                    'Pack3DDetInputs']
    for pipeline in (cfg.train_dataloader.dataset.dataset.pipeline,
                     cfg.val_dataloader.dataset.pipeline):
        assert pipeline[-1].meta_keys[-2:] == ['instances_2d', 'token']
    assert cfg.val_evaluator.type == 'iabev.NuScenesDetectionMetric'
    assert cfg.val_evaluator._scope_ == 'iabev'
    vt = cfg.model.view_transform
    assert vt.type == 'iabev.BEVFusionViewTransform'
    assert 'downsample' in vt and vt.image_size == [256, 704]
    module = MMDET3D_MODELS.build(copy.deepcopy(vt))
    assert type(module) is BEVFusionViewTransform
    assert module.num_depth_bins == 118 and module.grid['x'] == 360
    assert module.depth_bins == pytest.approx((0.75, 59.75, 0.5))
    # run it on a small variant (same config, narrow widths, 1 camera)
    small = copy.deepcopy(vt)
    small.update(in_channels=8, out_channels=4, image_size=[64, 176],
                 feature_size=[8, 22], xbound=[-54.0, 54.0, 1.2],
                 ybound=[-54.0, 54.0, 1.2])
    small.depth_net.depth_net.update(in_channels=8, mid_channels=8,
                                     context_channels=4)
    small.instance_parser.stride = 8
    module = MMDET3D_MODELS.build(small).eval()   # BN of one camera
    cam2img, cam2lidar = camera_matrices()
    empty = InstanceData(masks=torch.zeros(0, 64, 176, dtype=torch.bool),
                         boxes=torch.zeros(0, 4), labels=torch.zeros(0).long(),
                         scores=torch.zeros(0), img_index=torch.zeros(0).long(),
                         frame_index=torch.zeros(0).long())
    x = torch.randn(1, 1, 8, 8, 22)
    bev = module(x, None, None, cam2img[None, None], cam2lidar[None, :1],
                 torch.eye(4)[None, None], torch.eye(4)[None],
                 [dict(instances_2d=empty)])
    assert module.depth_outputs['objects'].num_objects == 0
    # (B, C, X, Y) halved by downsample=2
    assert bev.shape == (1, 4, 45, 45)
    assert torch.isfinite(bev).all() and bev.abs().sum() > 0
