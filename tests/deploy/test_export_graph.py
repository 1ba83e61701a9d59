"""ExportableDetector (the export graph, run in PyTorch) against the eager
detectors: head maps, decoded boxes after post-processing, and IA-BEV's
per-frame depth logits with both SBL rounds active; its masked pieces
against the eager sparse ops."""
import copy

import pytest
import torch
from mmengine.dataset import pseudo_collate

from iabev_plugin.deploy import ExportableDetector
from iabev_plugin.deploy.graph import (DET_OUTPUTS, masked_submanifold_conv3d,
                                       pixel_neighbours)
from iabev_plugin.deploy.inputs import graph_inputs, postprocess
from iabev_plugin.models.depth.camera_params import build_mlp_input
from iabev_plugin.structures.camera_geometry import BatchCameraGeometry
from iabev_plugin.structures.object_pixels import ObjectPixels
from iabev_plugin.models.depth.spm_depth_net import StructuralPriorsDepthNet
from iabev_plugin.ops.sparse_conv import SparseSites, SubMConv3d
from detection_matching import assert_same_detections, task_label_groups
from export_helpers import build_tiny_model

HEAD_ATOL = 1e-5
DEPTH_ATOL = 1e-4
SCORE_ATOL = 1e-6
BOX_ATOL = 1e-4


def _run_both(model, wrapper, samples):
    """Graph outputs (dict) and the eager predict (samples, head maps) of
    one batch."""
    batch = pseudo_collate(samples)
    inputs, data = graph_inputs(model, copy.deepcopy(batch),
                                wrapper.input_names())
    captured = []
    hook = model.bbox_head.register_forward_hook(
        lambda mod, args, out: captured.append(out))
    with torch.no_grad():
        outs = dict(zip(wrapper.output_names(), wrapper(**inputs)))
        predicted = model(**data, mode='predict')
    hook.remove()
    # the graph runs the same bbox_head module: captured[0] is the graph's
    # own head output, captured[1] eager predict's
    assert len(captured) == 2
    return inputs, outs, predicted, captured[1]


def _check_against_eager(model, wrapper, samples):
    inputs, outs, predicted, preds = _run_both(model, wrapper, samples)
    for t, maps in enumerate(wrapper.task_maps):
        for name in maps:
            torch.testing.assert_close(outs[f'task{t}_{name}'],
                                       preds[t][name], atol=HEAD_ATOL,
                                       rtol=0)
    results = postprocess(outs, model.bbox_head, inputs['bda'],
                          wrapper.task_topk)
    groups = task_label_groups(model.bbox_head)
    for res, sample in zip(results, predicted):
        ref = sample.pred_instances_3d
        assert len(ref.scores_3d) > 0
        # as sets: the heat maps agree to ~1e-6 (HEAD_ATOL), and candidates
        # closer than that in score leave top-k in another order on another
        # CPU (detection_matching's docstring)
        matched = assert_same_detections(res, ref, score_atol=SCORE_ATOL,
                                         box_atol=BOX_ATOL,
                                         label_groups=groups)
        assert matched >= len(ref.scores_3d) - 2 * len(groups)


@pytest.mark.parametrize('max_num', [500, 1500])
def test_bevdepth_graph_equals_eager_predict(tiny_models, val_sets, max_num):
    """max_num 1500 > the 1024 cells of a one-class task: the tasks keep
    different K and are decoded one by one."""
    model = copy.deepcopy(tiny_models['bevdepth'])
    model.bbox_head.bbox_coder.max_num = max_num
    wrapper = ExportableDetector(model).eval()
    assert (len(set(wrapper.task_topk)) > 1) == (max_num > 1024)
    assert wrapper.input_names() == ['imgs', 'cam2img', 'img_aug',
                                     'cam2lidar', 'bda', 'prev2cur']
    assert wrapper.output_names()[-len(DET_OUTPUTS):] == list(DET_OUTPUTS)
    _check_against_eager(model, wrapper, [val_sets['bevdepth'][i]
                                          for i in (0, 3)])


def _stereo_threshold_at_median(model, samples):
    """SBL's sigma_thr set to the median round-0 sigma of the batch, so that
    half of the object pixels stop after round 0 and half go on."""
    record = {}
    hook = model.stereo.register_forward_hook(
        lambda mod, args, out: record.setdefault('out', out))
    data = model.data_preprocessor(pseudo_collate(copy.deepcopy(samples)),
                                   False)
    with torch.no_grad():
        model(**data, mode='predict')
    hook.remove()
    model.stereo.sigma_thr = float(record['out']['record'][0]['sigma']
                                   .median())


@pytest.mark.parametrize('score', ['conv', 'correlation'])
def test_iabev_graph_equals_eager_with_both_stereo_rounds(tiny_cfgs,
                                                          val_sets, score):
    cfg = copy.deepcopy(tiny_cfgs['iabev'])
    cfg.model.stereo.score = score
    model = build_tiny_model(cfg)
    samples = [val_sets['iabev'][i] for i in (1, 2)]
    _stereo_threshold_at_median(model, samples)
    wrapper = ExportableDetector(model).eval()
    assert wrapper.input_names()[-4:] == ['cur2prev_cam', 'object_map',
                                          'object_labels', 'object_boxes']
    # per-frame depth logits of the graph against eager frame_depth
    batch = pseudo_collate(copy.deepcopy(samples))
    inputs, data = graph_inputs(model, copy.deepcopy(batch),
                                wrapper.input_names())
    geometry = data['inputs']['geometry']
    img_hw = tuple(inputs['imgs'].shape[-2:])
    with torch.no_grad():
        x = wrapper._normalise(inputs['imgs']).transpose(0, 1).flatten(0, 2)
        feat, stereo_feat = wrapper._encode(x)
        geos = [BatchCameraGeometry.of(geometry).frame(f) for f in range(2)]
        geo = {k: torch.cat([g[k] for g in geos]) for k in (
            'cam2img', 'img_aug', 'cam2lidar', 'bda', 'cam2bev')}
        mlp = build_mlp_input(geo['cam2img'], geo['img_aug'],
                              geo['cam2lidar'], geo['bda'])
        logits, _ = wrapper._iabev_depth(
            feat, stereo_feat, mlp, geometry, inputs['object_map'],
            inputs['object_labels'], inputs['object_boxes'], img_hw)
        imgs = data['inputs']['imgs']
        encoded = [model.encode_image(imgs[:, f].flatten(0, 1))
                   for f in range(2)]
        images = imgs.shape[0] * imgs.shape[2]
        for f in range(2):
            out = model.frame_depth(
                f, encoded, BatchCameraGeometry.of(geometry, img_hw).frame(f),
                data['data_samples'])
            torch.testing.assert_close(logits[f * images:(f + 1) * images],
                                       out['depth_logits'], atol=DEPTH_ATOL,
                                       rtol=0)
            if f == 0:
                rounds = out['stereo']['record']
                # the masked rounds were exercised: pixels stopped after
                # round 0 and others were boosted in round 1
                assert len(rounds) == 2
                assert 0 < int(rounds[0]['filtered'].sum()) < \
                    len(rounds[0]['sigma'])
                assert len(rounds[1]['sigma']) == int(rounds[0]['kept'].sum())
                # SPM and SBL both change the logits (not a no-op test)
                assert float((out['depth_logits']
                              - out['mono_logits']).abs().max()) > 0.1
    _check_against_eager(model, wrapper, samples)


def test_iabev_graph_without_objects(tiny_models, val_sets):
    model = tiny_models['iabev']
    wrapper = ExportableDetector(model).eval()
    samples = copy.deepcopy([val_sets['iabev'][i] for i in (0, 1)])
    for sample in samples:
        del sample['data_samples'].instances_2d
    inputs, outs, predicted, preds = _run_both(model, wrapper, samples)
    assert inputs['object_labels'].shape == (0,)
    assert int(inputs['object_map'].max()) == -1
    for t, maps in enumerate(wrapper.task_maps):
        for name in maps:
            torch.testing.assert_close(outs[f'task{t}_{name}'],
                                       preds[t][name], atol=HEAD_ATOL,
                                       rtol=0)


def _random_columns(gen, num_images, hw, num):
    cells = torch.randperm(num_images * hw[0] * hw[1], generator=gen)[:num]
    cells = cells.sort().values
    img = cells // (hw[0] * hw[1])
    rest = cells % (hw[0] * hw[1])
    return cells, torch.stack([img, rest // hw[1], rest % hw[1]], 1)


def test_masked_submanifold_conv_equals_sparse_conv_on_active_subset():
    gen = torch.Generator().manual_seed(0)
    num_images, hw, num_l, c_in, c_out = 3, (6, 9), 5, 4, 3
    pixel_index, columns = _random_columns(gen, num_images, hw, 70)
    active = torch.rand(70, generator=gen) < 0.6
    conv = SubMConv3d(c_in, c_out, 3)
    x = torch.randn(70, num_l, c_in, generator=gen, dtype=torch.float64)
    conv = conv.double()
    # eager: the sparse conv over the active columns only
    act = active.nonzero().squeeze(1)
    sites = SparseSites.from_columns(columns[act], num_l, hw, num_images)
    ref = conv(x[act].reshape(-1, c_in), sites).view(len(act), num_l, c_out)
    nbr, found = pixel_neighbours(pixel_index, num_images * hw[0] * hw[1],
                                  hw, (3, 3))
    valid = found & active[nbr] & active[:, None]
    # inactive pixels hold garbage that must not leak in
    x_masked = torch.where(active[:, None, None], x, torch.full_like(x, 1e6))
    out = masked_submanifold_conv3d(x_masked, conv.weight, conv.bias, nbr,
                                    valid)
    torch.testing.assert_close(out[act], ref, atol=1e-9, rtol=0)
    # and the neighbourhood matters (the test is not of a 1x1x1 conv)
    assert not torch.allclose(ref, (x[act] @ conv.weight[:, :, 1, 1, 1].t()
                                    + conv.bias), atol=1e-3)


@pytest.mark.parametrize('mode', ['category', 'parallel'])
def test_spm_export_equals_module(mode):
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    spm = StructuralPriorsDepthNet(
        dict(type='DepthNet', in_channels=8, mid_channels=8,
             context_channels=4, depth_channels=6), num_groups=3,
        decoder_mode=mode).eval()
    for dec in spm.decoders:
        torch.nn.init.normal_(dec.last_conv.weight, std=0.3)
    num_images, hw = 4, (5, 7)
    pixel_index, columns = _random_columns(gen, num_images, hw, 60)
    per_image = 3                         # objects of every image
    num_obj = num_images * per_image
    object_id = columns[:, 0] * per_image + torch.randint(
        0, per_image, (60,), generator=gen)
    objects = ObjectPixels(
        num_images, hw, 16, pixel_index=pixel_index, object_id=object_id,
        image_index=torch.arange(num_obj) // per_image,
        label=torch.zeros(num_obj, dtype=torch.long),
        group=torch.randint(0, 3, (num_obj,), generator=gen),
        box_hw=torch.rand(num_obj, 2, generator=gen),
        box=torch.zeros(num_obj, 4), score=torch.ones(num_obj),
        gt_index=torch.full((num_obj,), -1))
    x = torch.randn(num_images, 8, *hw, generator=gen)
    mlp = torch.randn(2, 2, 27, generator=gen)
    with torch.no_grad():
        ref = spm(x, mlp, objects)

        class Host:                       # the attributes _spm reads
            pass
        host = Host()
        host.model = Host()
        host.model.depth_net = spm
        logits, context = ExportableDetector._spm(
            host, x, mlp, pixel_index, object_id, objects.group,
            objects.box_hw, objects.dense_object_map().view(-1))
    torch.testing.assert_close(logits, ref['depth_logits'], atol=1e-5,
                               rtol=0)
    torch.testing.assert_close(context, ref['context'])
    with torch.no_grad():             # the decoders change the logits
        shared = spm.depth_net(x, mlp)['depth_logits']
    assert float((ref['depth_logits'] - shared).abs().max()) > 1e-2


def test_unsupported_components_are_named(tiny_cfgs):
    cfg = copy.deepcopy(tiny_cfgs['iabev'])
    cfg.model.stereo.backend = 'dense'
    model = build_tiny_model(cfg)
    with pytest.raises(ValueError, match=r"backend='dense'"):
        ExportableDetector(model)
    with pytest.raises(ValueError, match='expected a BEVDepth or IABEV'):
        ExportableDetector(torch.nn.Linear(2, 2))


@pytest.mark.parametrize('key, value, where', [
    ('cost_sampling', 'cell_mean', 'stereo'),
    ('stereo_frames', 'both', 'model')])
def test_new_sbl_readings_are_refused_by_name(tiny_cfgs, key, value, where):
    """The graph implements the default readings only: the non-default ones
    are refused with their key rather than exported as a different graph."""
    cfg = copy.deepcopy(tiny_cfgs['iabev'])
    (cfg.model.stereo if where == 'stereo' else cfg.model)[key] = value
    model = build_tiny_model(cfg)
    with pytest.raises(ValueError, match=rf"{key}='{value}'\) is not exported"):
        ExportableDetector(model)
