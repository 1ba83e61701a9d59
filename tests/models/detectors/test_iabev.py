"""IA-BEV end to end on the tiny synthetic world (configs/tests/).

The detector's numbers are checked against references written here: the
instance depth losses against a per-object loop over the raw LiDAR depth
maps, the final depth against ``mono + stereo`` at the parsed object pixels,
the predicted depth map against the final distribution's expectation.
"""
import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from mmengine.config import Config
from mmengine.dataset import pseudo_collate
from mmengine.registry import DefaultScope

import iabev_plugin  # noqa: F401  (registers the modules)
from iabev_plugin.registry import DATASETS, MODELS

REPO = Path(__file__).resolve().parents[3]
TINY_CONFIG = REPO / 'configs' / 'tests' / 'iabev_tiny_synthetic.py'
NUM_CAMS = 6
IMG_HW = (64, 160)
STRIDE = 16
DEPTH_BINS = (2.0, 58.0, 4.0)          # the tiny config's 14 bins
BIN_CENTERS = DEPTH_BINS[0] + DEPTH_BINS[2] * (np.arange(14) + 0.5)
ABS_WEIGHT, REL_WEIGHT = 0.5, 2.0      # lambda_3, lambda_4 of the paper
NUM_GROUPS = 6
OVERFIT_STEPS = 20
OVERFIT_LR = 2e-3
OVERFIT_RATIO = 0.7
SOURCES = ('segmentor', 'gt_projection')


@pytest.fixture(scope='module', autouse=True)
def one_thread(suite_threads):
    """One intra-op thread: faster on the shared 2 cores and reproducible."""
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope='module')
def tiny_cfg(synthetic_infos):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv('IABEV_TINY_DATA_ROOT', f"{synthetic_infos['root']}/")
        mp.setenv('IABEV_TINY_INFO_ROOT',
                  f"{Path(synthetic_infos['train']).parent}/")
        return Config.fromfile(str(TINY_CONFIG))


@pytest.fixture(scope='module')
def scope():
    with DefaultScope.overwrite_default_scope('iabev'):
        yield


def _build(model_cfg):
    torch.manual_seed(0)
    m = MODELS.build(copy.deepcopy(model_cfg))
    m.init_weights()
    return m


@pytest.fixture(scope='module')
def model(tiny_cfg, scope):
    return _build(tiny_cfg.model)


def _dataset_samples(tiny_cfg, source):
    """Two training samples (frames 1 and 2 of the train scene: both have a
    real previous frame) with 2D instances from ``source``."""
    cfg = copy.deepcopy(tiny_cfg.train_dataloader.dataset)
    for step in cfg.pipeline:
        if step['type'] == 'iabev.LoadInstances2D' and source != 'segmentor':
            step.clear()
            step.update(type='iabev.LoadInstances2D', source=source,
                        classes=list(tiny_cfg.class_names))
    dataset = DATASETS.build(cfg)
    state = np.random.get_state()
    np.random.seed(0)
    out = [dataset[1], dataset[2]]
    np.random.set_state(state)
    assert not out[0]['data_samples'].prev_is_self
    return out


@pytest.fixture(scope='module')
def samples(tiny_cfg, scope):
    return {source: _dataset_samples(tiny_cfg, source) for source in SOURCES}


def _preprocess(model, samples, training):
    return model.data_preprocessor(pseudo_collate(copy.deepcopy(samples)),
                                   training)


def _loss_and_depth(model, data):
    """``model.loss`` and the depth output of frame T of that same call."""
    captured = {}
    extract = model.extract_feat

    def keep(*args, **kwargs):
        captured['out'] = extract(*args, **kwargs)
        return captured['out']

    model.extract_feat = keep
    try:
        losses = model(**data, mode='loss')
    finally:
        del model.extract_feat        # back to the class method
    return losses, captured['out'][1]


# -------------------------------------------------------------- references --
def reference_instance_losses(mono_logits, objects, data_samples,
                              rel_reading='as_printed'):
    """Unweighted (L_abs, L_rel) of the paper by a loop over the objects.

    ``rel_reading``: ``'as_printed'`` (d_gt_i - D̂_j) - (d_gt_i - D_gt_j), or
    ``'instance_offset'`` (d̂_i - D̂_j) - (d_gt_i - D_gt_j) with d̂_i the mean
    prediction over the object's supervised cells.

    Per object cell: the nearest LiDAR point of its 16 x 16 patch that lies
    in the object's GT box (any GT box when the object has no gt_index);
    cells whose depth falls outside the bins are dropped; target = mean of
    the depths of the most-voted bin (ties: the nearer bin).
    """
    gt_depth = torch.cat([s.gt_depth for s in data_samples]).double().numpy()
    gt_box = torch.cat([s.gt_depth_box for s in data_samples]).numpy()
    prob = mono_logits.detach().double().softmax(1).numpy()
    h, w = objects.feat_hw
    start, stop, step = DEPTH_BINS
    pix = objects.pixel_index.numpy()
    obj_of = objects.object_id.numpy()
    abs_terms, rel_terms = [], []
    for o in range(objects.num_objects):
        gt_idx = int(objects.gt_index[o])
        cells, depths = [], []
        for p in pix[obj_of == o]:
            img, y, x = p // (h * w), (p % (h * w)) // w, p % w
            patch = gt_depth[img, y * STRIDE:(y + 1) * STRIDE,
                             x * STRIDE:(x + 1) * STRIDE]
            boxes = gt_box[img, y * STRIDE:(y + 1) * STRIDE,
                           x * STRIDE:(x + 1) * STRIDE]
            ok = (patch > 0) & ((boxes == gt_idx) if gt_idx >= 0
                                else (boxes >= 0))
            if not ok.any():
                continue
            d = patch[ok].min()
            if start <= d < stop:
                cells.append((img, y, x))
                depths.append(d)
        if not depths:
            continue
        depths = np.array(depths)
        bins = np.floor((depths - start) / step).astype(int)
        votes = np.bincount(bins, minlength=14)
        best = int(np.argmax(votes))            # first maximum = nearer bin
        target = depths[bins == best].mean()
        pred = np.array([(prob[i, :, y, x] * BIN_CENTERS).sum()
                         for i, y, x in cells])
        abs_terms.append(np.mean((target - pred) ** 2))
        inst_pred = pred.mean() if rel_reading == 'instance_offset' else target
        rel_terms.append(np.mean(((inst_pred - pred) - (target - depths)) ** 2))
    if not abs_terms:
        return 0.0, 0.0, 0
    return float(np.mean(abs_terms)), float(np.mean(rel_terms)), len(abs_terms)


# ------------------------------------------------------------------- tests --
@pytest.mark.parametrize('source', SOURCES)
def test_losses_are_finite_and_instance_losses_match_a_reference(
        model, samples, source):
    model.train()
    data = _preprocess(model, samples[source], True)
    losses, depth_out = _loss_and_depth(model, data)
    expected = {'loss_depth', 'loss_abs_depth', 'loss_rel_depth'}
    expected |= {f'task{i}.{k}' for i in range(6)
                 for k in ('loss_heatmap', 'loss_bbox')}
    assert set(losses) == expected
    for name, value in losses.items():
        assert value.dim() == 0 and torch.isfinite(value), name
        assert value.item() > 0, name
    objects = depth_out['objects']
    assert objects.num_images == 2 * NUM_CAMS
    assert objects.feat_hw == (IMG_HW[0] // STRIDE, IMG_HW[1] // STRIDE)
    assert objects.num_objects >= 5
    objects.validate()
    if source == 'gt_projection':      # GT projections know their box
        assert bool((objects.gt_index >= 0).all())
    # the config's reading (the IA-BEV configs: 'instance_offset')
    reading = model.instance_depth_loss.rel_reading
    assert reading == 'instance_offset'
    ref_abs, ref_rel, num_used = reference_instance_losses(
        depth_out['mono_logits'], objects, data['data_samples'], reading)
    assert num_used >= 3
    np.testing.assert_allclose(losses['loss_abs_depth'].item(),
                               ABS_WEIGHT * ref_abs, rtol=1e-4)
    np.testing.assert_allclose(losses['loss_rel_depth'].item(),
                               REL_WEIGHT * ref_rel, rtol=1e-4)
    # the dense depth loss sees the final (mono + stereo) logits
    gt_depth = torch.cat([s.gt_depth for s in data['data_samples']])
    torch.testing.assert_close(
        losses['loss_depth'],
        model.depth_loss(depth_out['depth_logits'], gt_depth))


def test_final_depth_is_mono_plus_stereo_at_object_pixels_only(model, samples):
    model.train()
    data = _preprocess(model, samples['segmentor'], True)
    with torch.no_grad():
        _, depth_out = model.extract_feat(data['inputs'], data['data_samples'])
    objects, stereo = depth_out['objects'], depth_out['stereo']
    mono, final = depth_out['mono_logits'], depth_out['depth_logits']
    num_p, num_d = objects.num_pixels, mono.shape[1]
    assert num_p > 0
    assert tuple(stereo['stereo_logits'].shape) == (num_p, num_d)
    diff = (final - mono).permute(0, 2, 3, 1).reshape(-1, num_d)
    on_object = torch.zeros(len(diff), dtype=torch.bool)
    on_object[objects.pixel_index] = True
    # background cells keep the mono logits exactly
    assert torch.count_nonzero(diff[~on_object]) == 0
    torch.testing.assert_close(diff[objects.pixel_index],
                               stereo['stereo_logits'])
    # log(prob + eps) < 0 at every object pixel: stereo acted everywhere
    assert bool((diff[objects.pixel_index] < 0).all())
    # stereo_prob is a distribution over the D bins; logits are its log
    torch.testing.assert_close(stereo['stereo_prob'].sum(1),
                               torch.ones(num_p))
    torch.testing.assert_close(
        stereo['stereo_logits'],
        torch.log(stereo['stereo_prob'] + model.stereo.log_eps))


def test_stereo_record_of_frame_t(model, samples):
    model.train()
    data = _preprocess(model, samples['segmentor'], True)
    with torch.no_grad():
        _, depth_out = model.extract_feat(data['inputs'], data['data_samples'])
    objects, stereo = depth_out['objects'], depth_out['stereo']
    record = stereo['record']
    assert 1 <= len(record) <= 2
    first = record[0]
    # round 0: every object pixel of T, 12 hypotheses over the bin-centre range
    assert torch.equal(first['pixel_index'], objects.pixel_index)
    assert tuple(first['hypotheses'].shape) == (objects.num_pixels, 12)
    torch.testing.assert_close(first['hypotheses'][:, 0],
                               torch.full((objects.num_pixels,),
                                          float(BIN_CENTERS[0])))
    torch.testing.assert_close(first['hypotheses'][:, -1],
                               torch.full((objects.num_pixels,),
                                          float(BIN_CENTERS[-1])))
    assert torch.equal(first['filtered'], first['sigma'] < 1.0)
    assert torch.equal(first['kept'], ~first['filtered'])
    final_round = stereo['final_round']
    assert torch.equal(final_round == 0, first['filtered']) or len(record) == 1
    if len(record) == 2:
        second = record[1]
        # round 1: only the uncertain pixels, 20 hypotheses in mu +/- 3 sigma
        assert torch.equal(second['object_pixel'],
                           first['object_pixel'][first['kept']])
        num_kept = len(second['object_pixel'])
        assert tuple(second['hypotheses'].shape) == (num_kept, 20)
        mu = first['mu'][first['kept']]
        half = (3 * first['sigma'][first['kept']]).clamp_min(DEPTH_BINS[2])
        lo = (mu - half).clamp(BIN_CENTERS[0], BIN_CENTERS[-1])
        hi = (mu + half).clamp(BIN_CENTERS[0], BIN_CENTERS[-1])
        torch.testing.assert_close(second['hypotheses'][:, 0], lo)
        torch.testing.assert_close(second['hypotheses'][:, -1], hi)
        assert torch.equal(final_round[second['object_pixel']],
                           torch.ones(len(second['object_pixel']),
                                      dtype=torch.long))


@pytest.mark.main_pass_only(reason='a training trend: its margin dwarfs '
                            'kernel rounding; the AVX2 / thread passes '
                            'add nothing')
def test_loss_falls_when_overfitting_one_batch(model, samples):
    net = copy.deepcopy(model)
    net.train()
    data = _preprocess(net, samples['segmentor'][:1], True)
    optimizer = torch.optim.AdamW(net.parameters(), lr=OVERFIT_LR)
    torch.manual_seed(0)
    history = []
    for _ in range(OVERFIT_STEPS):
        losses = net(**data, mode='loss')
        total = sum(losses.values())
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history.append({k: v.item() for k, v in losses.items()}
                       | {'total': total.item()})
    first, last = history[0], history[-1]
    assert all(math.isfinite(h['total']) for h in history)
    assert last['total'] < OVERFIT_RATIO * first['total'], history
    for key in ('loss_depth', 'loss_abs_depth'):
        assert last[key] < first[key], (key, first[key], last[key])
    # The instance-offset L_rel starts near zero (an untrained object's
    # depths are almost constant) and may rise while L_abs (~200x larger)
    # pulls every pixel to the instance depth; trained on its own it falls.
    assert net.instance_depth_loss.rel_reading == 'instance_offset'
    net = copy.deepcopy(model)
    net.train()
    optimizer = torch.optim.AdamW(net.parameters(), lr=OVERFIT_LR)
    torch.manual_seed(0)
    rel = []
    for _ in range(OVERFIT_STEPS):
        loss = net(**data, mode='loss')['loss_rel_depth']
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        rel.append(loss.item())
    assert rel[-1] < 0.5 * rel[0], rel


def _grads(module):
    return {n: p.grad for n, p in module.named_parameters()}


def test_gradients_reach_present_group_decoders_and_the_matcher(model,
                                                                samples):
    net = copy.deepcopy(model)
    net.train()
    data = _preprocess(net, samples['segmentor'], True)
    losses, depth_out = _loss_and_depth(net, data)
    sum(losses.values()).backward()
    present = set(depth_out['objects'].group.tolist())
    assert len(present) >= 2, present
    decoders = net.depth_net.decoders
    for g in range(NUM_GROUPS):
        grad = decoders[g].conv.weight.grad
        assert grad is not None and torch.isfinite(grad).all()
        if g in present:
            assert grad.abs().sum() > 0, g
        else:   # run on an empty selection: zero, not missing, gradients
            assert torch.count_nonzero(grad) == 0, g
    for name, grad in _grads(net.stereo.matcher).items():
        assert grad is not None and grad.abs().sum() > 0, name
    for name, grad in _grads(net.img_neck.stereo_proj).items():
        assert grad is not None and grad.abs().sum() > 0, name
    # The residual decoders' last conv starts at zero (SPM = DepthNet at
    # init), so the box embedding and SE gate get gradient from the second
    # step on.
    optimizer = torch.optim.AdamW(net.parameters(), lr=OVERFIT_LR)
    optimizer.step()
    optimizer.zero_grad()
    losses = net(**data, mode='loss')
    sum(losses.values()).backward()
    for g in present:
        for name in ('box_embed.weight', 'se_reduce.weight',
                     'se_expand.weight'):
            grad = dict(decoders[g].named_parameters())[name].grad
            assert grad.abs().sum() > 0, (g, name)


def test_batch_without_2d_instances(model, samples):
    net = copy.deepcopy(model)
    net.train()
    data = _preprocess(net, samples['segmentor'], True)
    for sample in data['data_samples']:
        sample.instances_2d = sample.instances_2d[:0]
        assert tuple(sample.instances_2d.masks.shape) == (0,) + IMG_HW
    losses, depth_out = _loss_and_depth(net, data)
    assert depth_out['objects'].num_pixels == 0
    for name, value in losses.items():
        assert torch.isfinite(value), name
    assert losses['loss_abs_depth'].item() == 0.0
    assert losses['loss_rel_depth'].item() == 0.0
    # no object pixel to fuse: the depth logits are the mono tensor (bitwise
    # by construction, as in the other mono == depth checks below)
    assert torch.equal(depth_out['depth_logits'], depth_out['mono_logits'])
    assert depth_out['stereo']['record'] == []
    sum(losses.values()).backward()
    for name, p in net.named_parameters():
        if p.requires_grad:   # (the ResNet stem is frozen, as in BEVDepth)
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    # no object: the decoders and the matcher get exact zeros
    for module in (net.depth_net.decoders, net.stereo.matcher):
        for name, grad in _grads(module).items():
            assert torch.count_nonzero(grad) == 0, name
    assert net.img_backbone.layer1[0].conv1.weight.grad.abs().sum() > 0


def test_zero_stereo_rounds_give_the_mono_logits(tiny_cfg, model, samples,
                                                 scope):
    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.stereo.rounds = 0
    net = _build(cfg)
    # same weights as the 2-round model (it only lacks the matcher)
    missing, unexpected = net.load_state_dict(model.state_dict(),
                                              strict=False)
    assert not missing and all(k.startswith('stereo.matcher.')
                               for k in unexpected)
    net.train()
    data = _preprocess(net, samples['segmentor'], True)
    losses, depth_out = _loss_and_depth(net, data)
    assert depth_out['objects'].num_pixels > 0
    assert torch.equal(depth_out['depth_logits'], depth_out['mono_logits'])
    assert torch.count_nonzero(depth_out['stereo']['stereo_logits']) == 0
    assert depth_out['stereo']['record'] == []
    assert all(torch.isfinite(v) for v in losses.values())


def test_predict_outputs(model, samples):
    model.eval()
    data = _preprocess(model, samples['segmentor'], False)
    captured = {}
    extract = model.extract_feat

    def keep(*args, **kwargs):
        captured['out'] = extract(*args, **kwargs)
        return captured['out']

    model.extract_feat = keep
    try:
        with torch.no_grad():
            out = model(**data, mode='predict')
    finally:
        del model.extract_feat
    depth_out = captured['out'][1]
    assert depth_out['objects'].num_pixels > 0
    probs = depth_out['depth_logits'].softmax(1).numpy()
    cells = (probs * BIN_CENTERS[None, :, None, None]).sum(1)   # (B*N, 4, 10)
    assert len(out) == 2
    for b, sample in enumerate(out):
        pred = sample.pred_instances_3d
        assert pred.bboxes_3d.ndim == 2 and pred.bboxes_3d.shape[1] == 9
        assert len(pred.bboxes_3d) > 0
        assert len(pred.scores_3d) == len(pred.labels_3d) == len(pred.bboxes_3d)
        assert torch.isfinite(pred.bboxes_3d).all()
        assert torch.all((pred.labels_3d >= 0) & (pred.labels_3d < 10))
        depth = sample.pred_depth
        assert tuple(depth.shape) == (NUM_CAMS,) + IMG_HW
        ref = np.kron(cells[b * NUM_CAMS:(b + 1) * NUM_CAMS],
                      np.ones((1, STRIDE, STRIDE)))
        np.testing.assert_allclose(depth.numpy(), ref, rtol=1e-5)


def test_missing_data_samples_and_stereo_feat_are_clear_errors(tiny_cfg,
                                                               model, samples,
                                                               scope):
    data = _preprocess(model, samples['segmentor'][:1], False)
    with pytest.raises(ValueError, match='data_samples'):
        model.extract_feat(data['inputs'], None)
    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.img_neck.return_stereo_feat = False
    net = _build(cfg)
    net.eval()
    with pytest.raises(ValueError, match='return_stereo_feat'):
        net(**data, mode='predict')
    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.instance_parser.stride = 8
    with pytest.raises(ValueError, match='feat_stride'):
        MODELS.build(cfg)


ABLATION_DIR = REPO / 'configs' / 'iabev' / 'ablations'


@pytest.mark.parametrize('name', sorted(p.name for p in
                                        ABLATION_DIR.glob('*.py')))
def test_ablation_switches_run_on_the_tiny_model(tiny_cfg, samples, scope,
                                                 name):
    """Each R50 ablation's depth switches, applied to the tiny model, train:
    the loss terms and depth outputs are the ones the row asks for."""
    row = Config.fromfile(str(ABLATION_DIR / name)).model
    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.depth_net.decoder_mode = row.depth_net.decoder_mode
    cfg.img_neck.return_stereo_feat = row.img_neck.return_stereo_feat
    if row.stereo is None:
        cfg.stereo = None
    else:
        cfg.stereo.rounds = row.stereo.rounds
        cfg.stereo.num_hypotheses = row.stereo.num_hypotheses   # one per round
    if row.instance_depth_loss is None:
        cfg.instance_depth_loss = None
    else:
        cfg.instance_depth_loss.loss_abs_weight = \
            row.instance_depth_loss.loss_abs_weight
        cfg.instance_depth_loss.loss_rel_weight = \
            row.instance_depth_loss.loss_rel_weight
    net = _build(cfg)
    net.train()
    data = _preprocess(net, samples['segmentor'][:1], True)
    losses, depth_out = _loss_and_depth(net, data)
    assert all(torch.isfinite(v) for v in losses.values())
    has_loss = row.instance_depth_loss is not None
    assert ('loss_abs_depth' in losses) == has_loss
    assert ('loss_rel_depth' in losses) == has_loss
    if has_loss:
        assert losses['loss_abs_depth'].item() > 0
        assert (losses['loss_rel_depth'].item() > 0) == \
            (row.instance_depth_loss.loss_rel_weight > 0)
    assert (net.depth_net.decoders is None) == \
        (row.depth_net.decoder_mode == 'shared')
    if row.stereo is None:
        assert 'stereo' not in depth_out
        assert torch.equal(depth_out['depth_logits'],
                           depth_out['mono_logits'])
    else:
        record = depth_out['stereo']['record']
        assert 1 <= len(record) <= row.stereo.rounds or \
            row.stereo.rounds == len(record) == 0
        assert torch.equal(depth_out['depth_logits'],
                           depth_out['mono_logits']) == (row.stereo.rounds == 0)
    sum(losses.values()).backward()


def test_bfloat16_autocast_step_matches_float32(model, samples):
    """Under bfloat16 autocast (the CPU demo's AutocastOptimWrapper) the
    losses stay close to float32, the stereo module still runs in float32,
    and every decoder / matcher gradient is finite."""
    net = copy.deepcopy(model)
    net.train()
    for m in net.modules():     # dropout masks would differ between dtypes
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
    data = _preprocess(net, samples['segmentor'], True)
    torch.manual_seed(0)
    ref, _ = _loss_and_depth(net, data)
    seen = []
    hook = net.stereo.matcher.register_forward_hook(
        lambda m, args, out: seen.append(out.dtype))
    try:
        torch.manual_seed(0)
        with torch.autocast('cpu', dtype=torch.bfloat16):
            losses, depth_out = _loss_and_depth(net, data)
    finally:
        hook.remove()
    assert seen and set(seen) == {torch.float32}
    for k, v in losses.items():
        assert v.dtype == torch.float32 and torch.isfinite(v), k
        # bfloat16 keeps 8 mantissa bits; the depth losses sit a few layers
        # after the input, the box losses of a handful of GT cells behind
        # ~30 untrained bf16 layers (measured: <= 1 % vs <= 16 %)
        tol = 0.03 if 'depth' in k else 0.3
        scale = abs(ref[k].item())
        if k == 'loss_rel_depth':
            # the instance-offset reading subtracts each object's mean
            # prediction: untrained, a small difference of near-equal depths
            # (~0.7 against L_abs ~150), which bf16's rounding of the logits
            # moves by ~0.2; bounded against the instance losses' sum
            scale += abs(ref['loss_abs_depth'].item())
        assert abs(v.item() - ref[k].item()) <= tol * scale, \
            (k, v.item(), ref[k].item())
    total, total_ref = sum(losses.values()).item(), sum(ref.values()).item()
    assert abs(total - total_ref) <= 0.03 * total_ref, (total, total_ref)
    sum(losses.values()).backward()
    for name, grad in _grads(net.stereo.matcher).items():
        assert grad is not None and torch.isfinite(grad).all(), name
    for g, dec in enumerate(net.depth_net.decoders):
        assert torch.isfinite(dec.conv.weight.grad).all(), g


# ------------------------------------------------------- no GT at inference --
def _predict(model, data):
    model.eval()
    with torch.no_grad():
        out = model(**copy.deepcopy(data), mode='predict')
    return [(s.pred_instances_3d.bboxes_3d, s.pred_instances_3d.scores_3d,
             s.pred_instances_3d.labels_3d, s.pred_depth) for s in out]


def _strip_gt(data):
    data = copy.deepcopy(data)
    for s in data['data_samples']:
        for key in ('gt_instances_3d', 'gt_depth', 'gt_depth_box'):
            if hasattr(s, key):
                delattr(s, key)
        if 'gt_index' in s.instances_2d:
            del s.instances_2d.gt_index
    return data


def _reorder_gt(data):
    data = copy.deepcopy(data)
    for s in data['data_samples']:
        gt = s.gt_instances_3d
        perm = torch.randperm(len(gt), generator=torch.Generator().manual_seed(3))
        inverse = torch.empty_like(perm)
        inverse[perm] = torch.arange(len(perm))
        s.gt_instances_3d = gt[perm]
        gi = s.instances_2d.gt_index
        s.instances_2d.gt_index = torch.where(gi >= 0, inverse[gi.clamp(min=0)], gi)
    return data


def test_predictions_read_no_ground_truth(model, samples):
    """Boxes and depth are bit-identical with the GT fields removed or the GT
    boxes reordered, on a batch whose instances are GT-matched (the GT
    projections: every instance has a GT box)."""
    data = _preprocess(model, samples['gt_projection'], False)
    inst = [s.instances_2d for s in data['data_samples']]
    assert all(len(i) and bool((i.gt_index[i.frame_index == 0] >= 0).all())
               for i in inst)
    ref = _predict(model, data)
    assert sum(len(r[0]) for r in ref) > 0
    # bitwise by construction: the same model, kernels and inputs (the GT
    # fields are never read), so even top-k's order among ties is the same
    for variant in (_strip_gt(data), _reorder_gt(data)):
        for got, want in zip(_predict(model, variant), ref):
            for g, w in zip(got, want):
                assert torch.equal(g, w)


# ---------------------------------------------- fine-tuning from BEVDepth ---
def test_bevdepth_checkpoint_loads_into_iabev_exactly(tiny_cfg, samples, scope,
                                                      tmp_path):
    """IA-BEV built from a BEVDepth checkpoint (``load_from``) predicts exactly
    what BEVDepth predicts while SBL is off: every BEVDepth weight lands in
    its place (the shared depth net under SPM included), the only keys left
    at initialisation are the zero-initialised SPM decoders."""
    from mmengine.runner import load_checkpoint
    base = Config.fromfile(str(REPO / 'configs' / 'tests'
                               / 'bevdepth_tiny_synthetic.py'))
    bevdepth = _build(base.model)
    # some training so that no weight is at its initial value by chance
    bevdepth.train()
    optim = torch.optim.SGD(bevdepth.parameters(), lr=1e-2)
    data = _preprocess(bevdepth, samples['segmentor'], True)
    for _ in range(2):
        optim.zero_grad()
        sum(v for k, v in bevdepth(**copy.deepcopy(data), mode='loss').items()
            if 'loss' in k).backward()
        optim.step()
    ckpt = tmp_path / 'bevdepth.pth'
    torch.save(dict(state_dict=bevdepth.state_dict(), meta={}), ckpt)

    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.stereo = None
    cfg.img_neck = copy.deepcopy(base.model.img_neck)
    torch.manual_seed(1)
    iabev = MODELS.build(cfg)
    iabev.init_weights()
    missing = []
    load_checkpoint(iabev, str(ckpt), map_location='cpu', strict=False,
                    logger='silent')
    result = iabev.load_state_dict(torch.load(ckpt)['state_dict'], strict=False)
    missing, unexpected = result.missing_keys, result.unexpected_keys
    assert unexpected == []
    assert missing and all(k.startswith('depth_net.decoders.') for k in missing)
    for key, value in bevdepth.state_dict().items():
        target = key if key in iabev.state_dict() else \
            key.replace('depth_net.', 'depth_net.depth_net.', 1)
        assert torch.equal(iabev.state_dict()[target], value), key

    data = _preprocess(bevdepth, samples['segmentor'], False)
    got, want = _predict(iabev, data), _predict(bevdepth, data)
    assert sum(len(w[0]) for w in want) > 0
    # exact: the same modules with the same weights run the same kernels on
    # the same inputs (SPM's zero-init residuals add exact zeros), so the
    # head maps, and with them top-k's tie order, are bitwise equal
    for g_sample, w_sample in zip(got, want):
        for g, w in zip(g_sample, w_sample):
            torch.testing.assert_close(g, w, rtol=0, atol=0)


def _frame_outputs(net, data):
    """``model.loss`` and, per frame, ``frame_depth``'s output and inputs."""
    outs = {}
    frame_depth = net.frame_depth

    def keep(frame, encoded, geometry, data_samples=None):
        out = frame_depth(frame, encoded, geometry, data_samples)
        outs[frame] = dict(out=out, encoded=encoded, geometry=geometry)
        return out

    net.frame_depth = keep
    try:
        losses = net(**data, mode='loss')
    finally:
        del net.frame_depth
    return losses, outs


def test_frame_t_minus_1_stereo_against_t_has_no_gradient(tiny_cfg, model,
                                                          samples, scope):
    """stereo_frames='both': T-1's object pixels are matched against T (the
    reversed pair) and fused like T's, without gradient into SBL even when
    T-1's mono branch trains; 'current' (default) leaves T-1 mono."""
    data = _preprocess(model, samples['segmentor'][:1], True)
    model.train()
    _, outs = _frame_outputs(model, data)
    assert 'stereo' in outs[0]['out'] and 'stereo' not in outs[1]['out']
    assert torch.equal(outs[1]['out']['depth_logits'],
                       outs[1]['out']['mono_logits'])

    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.stereo_frames = 'both'
    cfg.prev_frame_no_grad = False      # T-1's mono branch gets gradient
    net = _build(cfg)
    net.train()
    data = _preprocess(net, samples['segmentor'][:1], True)
    losses, outs = _frame_outputs(net, data)
    out1, enc = outs[1]['out'], outs[1]['encoded']
    objects, stereo = out1['objects'], out1['stereo']
    assert objects.num_pixels > 0 and len(stereo['record']) >= 1
    assert not stereo['stereo_logits'].requires_grad
    assert out1['mono_logits'].requires_grad
    # fused as frame T's: mono + stereo logits at T-1's object pixels only
    num_d = out1['mono_logits'].shape[1]
    diff = (out1['depth_logits'] - out1['mono_logits']).permute(
        0, 2, 3, 1).reshape(-1, num_d)
    on_object = torch.zeros(len(diff), dtype=torch.bool)
    on_object[objects.pixel_index] = True
    assert torch.count_nonzero(diff[~on_object]) == 0
    torch.testing.assert_close(diff[objects.pixel_index],
                               stereo['stereo_logits'])
    # the reference call: T-1's stereo features against T's with T-1's
    # matrices as the reference and the inverse camera motion
    g = data['inputs']['geometry']
    with torch.no_grad():
        ref = net.stereo(enc[1]['stereo_feat'], enc[0]['stereo_feat'],
                         cam2img_cur=g['cam2img'][:, 1],
                         cam2img_prev=g['cam2img'][:, 0],
                         img_aug_cur=g['img_aug'][:, 1],
                         img_aug_prev=g['img_aug'][:, 0],
                         cur2prev_cam=torch.linalg.inv(g['cur2prev_cam']),
                         objects=objects)
    torch.testing.assert_close(ref['stereo_prob'], stereo['stereo_prob'])
    # gradients: T-1's final logits reach its mono depth net, never SBL
    net.zero_grad(set_to_none=True)
    out1['depth_logits'].sum().backward(retain_graph=True)
    assert all(p.grad is None for p in net.stereo.parameters())
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0
               for p in net.depth_net.parameters())
    # the loss still trains SBL through frame T
    net.zero_grad(set_to_none=True)
    sum(losses.values()).backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0
               for p in net.stereo.parameters())

    bad = copy.deepcopy(tiny_cfg.model)
    bad.stereo_frames = 'all'
    with pytest.raises(ValueError, match='stereo_frames'):
        _build(bad)
    bad.stereo_frames, bad.stereo = 'both', None
    with pytest.raises(ValueError, match=r"stereo_frames='both' needs"):
        _build(bad)


def test_cell_mean_cost_sampling_trains_in_the_detector(tiny_cfg, samples,
                                                        scope):
    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.stereo.cost_sampling = 'cell_mean'
    net = _build(cfg)
    net.train()
    data = _preprocess(net, samples['segmentor'][:1], True)
    losses, depth_out = _loss_and_depth(net, data)
    assert all(torch.isfinite(v) for v in losses.values())
    assert net.stereo.cost_sampling == 'cell_mean'
    assert depth_out['stereo']['stereo_prob'].shape[0] == \
        depth_out['objects'].num_pixels
    sum(losses.values()).backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0
               for p in net.stereo.parameters())


# ------------------------------------------- matcher levers (issue 20) --
LEVERS = dict(stereo_loss=dict(type='StereoMatchingLoss',
                               depth_bins=DEPTH_BINS, loss_weight=1.0),
              stereo_moving_speed=0.3, joint_frame_encoding=True)


def _lever_model(tiny_cfg, **levers):
    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.update(levers)
    cfg.stereo.update(min_baseline=0.5, hypothesis_spacing='inverse',
                      num_hypotheses=[16, 8], normalize=True)
    return _build(cfg)


def test_moving_mask_drops_exactly_the_moving_pixels_in_training(
        tiny_cfg, samples, scope):
    net = _lever_model(tiny_cfg, **LEVERS)
    net.train()
    data = _preprocess(net, samples['gt_projection'], True)
    _, depth_out = _loss_and_depth(net, copy.deepcopy(data))
    objects = depth_out['objects']
    # reference: speed of each pixel's GT box, by a loop over objects
    num_cams = objects.num_images // len(data['data_samples'])
    want = torch.zeros(objects.num_pixels, dtype=torch.bool)
    for o in range(objects.num_objects):
        gi = int(objects.gt_index[o])
        if gi < 0:
            continue
        sample = data['data_samples'][int(objects.image_index[o]) // num_cams]
        vel = sample.gt_instances_3d.bboxes_3d[gi, 7:9]
        want[objects.object_id == o] = float(vel.norm()) > 0.3
    assert 0 < int(want.sum()) < objects.num_pixels
    assert torch.equal(net.moving_pixels(objects, data['data_samples']), want)
    valid = depth_out['stereo']['stereo_valid']
    # every moving pixel has no stereo; the static ones keep it unless their
    # image has no baseline
    assert not bool(valid[want].any())
    assert bool(valid[~want].any())
    # eval mode: no mask (inference reads no ground truth)
    net.eval()
    assert net.moving_pixels(objects, data['data_samples']) is None


def test_levers_on_predictions_read_no_ground_truth(tiny_cfg, samples, scope):
    net = _lever_model(tiny_cfg, **LEVERS)
    data = _preprocess(net, samples['gt_projection'], False)
    ref = _predict(net, data)
    for variant in (_strip_gt(data), _reorder_gt(data)):
        for got, want in zip(_predict(net, variant), ref):
            for g, w in zip(got, want):
                assert torch.equal(g, w)


def test_stereo_loss_trains_the_matcher_and_stereo_features(tiny_cfg,
                                                             samples, scope):
    net = _lever_model(tiny_cfg, **LEVERS)
    net.train()
    data = _preprocess(net, samples['segmentor'], True)
    losses, depth_out = _loss_and_depth(net, copy.deepcopy(data))
    assert 'loss_stereo' in losses and float(losses['loss_stereo']) > 0
    net.zero_grad()
    losses['loss_stereo'].backward()
    for name, grad in _grads(net.stereo.matcher).items():
        assert grad is not None and grad.abs().sum() > 0, name
    for name, grad in _grads(net.img_neck.stereo_proj).items():
        assert grad is not None and grad.abs().sum() > 0, name
    # the stereo loss alone does not touch the depth net or the head
    for name, p in net.depth_net.named_parameters():
        assert p.grad is None or float(p.grad.abs().sum()) == 0, name
    # off by default: no stereo term, stereo on every object pixel
    plain = _build(tiny_cfg.model)
    plain.train()
    losses, out = _loss_and_depth(plain, copy.deepcopy(data))
    assert 'loss_stereo' not in losses
    assert bool(out['stereo']['stereo_valid'].all())


def test_joint_frame_encoding_is_one_batch_norm_call(tiny_cfg, samples,
                                                     scope):
    net = _lever_model(tiny_cfg, joint_frame_encoding=True)
    data = _preprocess(net, samples['segmentor'], True)
    imgs = data['inputs']['imgs']
    b, _, n = imgs.shape[:3]
    net.train()
    with torch.no_grad():
        joint = net.encode_frames(imgs)
        both = net.encode_image(torch.cat([imgs[:, 0].flatten(0, 1),
                                           imgs[:, 1].flatten(0, 1)]))
    for f in range(2):
        for key in ('feat', 'stereo_feat'):
            torch.testing.assert_close(
                joint[f][key], both[key][f * b * n:(f + 1) * b * n])
    net.joint_frame_encoding = False
    with torch.no_grad():
        apart = net.encode_frames(imgs)
    # in training, separate calls normalise each frame by its own statistics
    assert not torch.allclose(apart[1]['stereo_feat'], joint[1]['stereo_feat'])
    # in eval mode (running statistics) both ways agree
    net.eval()
    with torch.no_grad():
        apart = net.encode_frames(imgs)
        net.joint_frame_encoding = True
        joint = net.encode_frames(imgs)
    for f in range(2):
        torch.testing.assert_close(apart[f]['stereo_feat'],
                                   joint[f]['stereo_feat'],
                                   rtol=1e-4, atol=1e-5)
    # T-1 carries no gradient with prev_frame_no_grad
    net.train()
    assert net.prev_frame_no_grad
    out = net.encode_frames(imgs)
    assert out[0]['feat'].requires_grad and not out[1]['feat'].requires_grad


@pytest.mark.parametrize('stop', ['input', 'trunk'])
def test_instance_losses_stopped_at_the_depth_net_spare_the_backbone(
        tiny_cfg, samples, scope, stop):
    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.depth_net.instance_grad_stop = stop
    cfg.instance_loss_balance = dict(type='GradientBalance', ratio=0.5)
    net = _build(cfg)
    net.train()
    data = _preprocess(net, samples['segmentor'], True)
    losses = net(**copy.deepcopy(data), mode='loss')
    inst = losses['loss_abs_depth'] + losses['loss_rel_depth']
    assert float(inst) > 0
    inst.backward(retain_graph=True)
    for name, p in net.named_parameters():
        if name.startswith(('img_backbone.', 'img_neck.')):
            assert p.grad is None or float(p.grad.abs().sum()) == 0, name
    dec = net.depth_net.decoders
    assert any(float(p.grad.abs().sum()) > 0 for p in dec.parameters()
               if p.grad is not None)
    # the whole loss still trains the backbone, and the balance measured
    # the detection gradient on the depth logits
    net.zero_grad()
    sum(v for k, v in losses.items() if 'loss' in k).backward()
    assert any(float(p.grad.abs().sum()) > 0
               for p in net.img_backbone.parameters() if p.grad is not None)
    assert float(net.instance_loss_balance.det_norm) > 0
