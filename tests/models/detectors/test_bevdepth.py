"""BEVDepth end to end on the tiny synthetic world (configs/tests/)."""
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
TINY_CONFIG = REPO / 'configs' / 'tests' / 'bevdepth_tiny_synthetic.py'
NUM_CLASSES = 10
OVERFIT_STEPS = 20
OVERFIT_LR = 2e-3
OVERFIT_RATIO = 0.7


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
        mp.setenv('IABEV_TINY_INFO_ROOT', f"{Path(synthetic_infos['train']).parent}/")
        return Config.fromfile(str(TINY_CONFIG))


@pytest.fixture(scope='module')
def scope():
    with DefaultScope.overwrite_default_scope('iabev'):
        yield


@pytest.fixture(scope='module')
def model(tiny_cfg, scope):
    torch.manual_seed(0)
    m = MODELS.build(copy.deepcopy(tiny_cfg.model))
    m.init_weights()
    return m


@pytest.fixture(scope='module')
def samples(tiny_cfg, scope):
    """Two training samples (random image and BEV augmentation, so bda is
    not the identity); the second key frame has a real previous frame."""
    dataset = DATASETS.build(copy.deepcopy(tiny_cfg.train_dataloader.dataset))
    state = np.random.get_state()
    np.random.seed(0)
    out = [dataset[1], dataset[2]]
    np.random.set_state(state)
    assert not out[0]['data_samples'].prev_is_self
    return out


def _preprocess(model, samples, training):
    return model.data_preprocessor(pseudo_collate(copy.deepcopy(samples)), training)


def test_loss_is_finite_and_has_depth_term(model, samples):
    model.train()
    data = _preprocess(model, samples, True)
    assert data['inputs']['imgs'].shape == (2, 2, 6, 3, 64, 160)
    losses = model(**data, mode='loss')
    assert 'loss_depth' in losses
    assert sum(k.endswith('loss_heatmap') for k in losses) == 6
    assert sum(k.endswith('loss_bbox') for k in losses) == 6
    for name, value in losses.items():
        assert value.dim() == 0 and torch.isfinite(value), name
        assert value.item() > 0, name


@pytest.mark.main_pass_only(reason='a training trend: its margin dwarfs '
                            'kernel rounding; the AVX2 / thread passes '
                            'add nothing')
def test_loss_falls_when_overfitting_one_batch(model, samples):
    net = copy.deepcopy(model)
    net.train()
    data = _preprocess(net, samples[:1], True)
    optimizer = torch.optim.AdamW(net.parameters(), lr=OVERFIT_LR)
    torch.manual_seed(0)
    history = []
    for _ in range(OVERFIT_STEPS):
        losses = net(**data, mode='loss')
        total = sum(losses.values())
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history.append((total.item(), losses['loss_depth'].item()))
    (first, first_depth), (last, last_depth) = history[0], history[-1]
    assert all(math.isfinite(t) for t, _ in history)
    assert last < OVERFIT_RATIO * first, history
    assert last_depth < first_depth, history


def test_predict_outputs(model, samples, monkeypatch):
    model.eval()
    data = _preprocess(model, samples, False)
    captured = {}

    def keep_head_output(feats, metas):
        results = head_predict(feats, metas)
        captured['bev_frame'] = [r.bboxes_3d.clone() for r in results]
        return results

    def keep_depth(module, args, output):
        captured['depth_logits'] = output['depth_logits'].detach().clone()

    head_predict = model.bbox_head.predict
    monkeypatch.setattr(model.bbox_head, 'predict', keep_head_output)
    # The depth net runs for T first, then T-1: keep the first call only.
    handle = model.depth_net.register_forward_hook(
        lambda m, a, o: None if 'depth_logits' in captured else keep_depth(m, a, o))
    try:
        with torch.no_grad():
            out = model(**data, mode='predict')
    finally:
        handle.remove()
    assert len(out) == 2
    centers = 4.0 + 4.0 * np.arange(14)            # depth_bins [2, 58, 4]
    probs = captured['depth_logits'].softmax(1).numpy()
    expected_cells = (probs * centers[None, :, None, None]).sum(1)   # (B*N, 4, 10)
    bda = data['inputs']['geometry']['bda'].double().numpy()
    for b, sample in enumerate(out):
        pred = sample.pred_instances_3d
        boxes = pred.bboxes_3d
        assert boxes.ndim == 2 and boxes.shape[1] == 9 and len(boxes) > 0
        assert len(pred.scores_3d) == len(pred.labels_3d) == len(boxes)
        assert torch.all((pred.scores_3d >= 0) & (pred.scores_3d <= 1))
        assert torch.all((pred.labels_3d >= 0) & (pred.labels_3d < NUM_CLASSES))
        assert torch.isfinite(boxes).all()
        # Boxes leave the model in the un-augmented LiDAR frame: the head's
        # BEV-frame boxes through inv(bda), done here by hand.
        inv = np.linalg.inv(bda[b])
        src = captured['bev_frame'][b].double().numpy()
        scale = abs(np.linalg.det(bda[b][:3, :3])) ** (1 / 3)
        np.testing.assert_allclose(boxes[:, :3].numpy(),
                                   src[:, :3] @ inv[:3, :3].T + inv[:3, 3],
                                   atol=1e-3)
        np.testing.assert_allclose(boxes[:, 3:6].numpy(), src[:, 3:6] / scale,
                                   rtol=1e-5)
        heading = np.stack([np.cos(src[:, 6]), np.sin(src[:, 6])], 1) \
            @ inv[:2, :2].T
        dyaw = boxes[:, 6].numpy() - np.arctan2(heading[:, 1], heading[:, 0])
        np.testing.assert_allclose(np.angle(np.exp(1j * dyaw)), 0, atol=1e-4)
        np.testing.assert_allclose(boxes[:, 7:9].numpy(), src[:, 7:9] @ inv[:2, :2].T,
                                   atol=1e-4)
        # Expected depth at image resolution: each stride-16 cell's value
        # over its 16 x 16 pixels, inside the range of the bin centres.
        depth = sample.pred_depth
        assert tuple(depth.shape) == (6, 64, 160)
        assert torch.all((depth >= centers[0] - 1e-4) & (depth <= centers[-1] + 1e-4))
        ref = np.kron(expected_cells[b * 6:(b + 1) * 6], np.ones((1, 16, 16)))
        np.testing.assert_allclose(depth.numpy(), ref, rtol=1e-5)


def test_tensor_mode_returns_the_head_outputs_predict_decodes(model, samples,
                                                              monkeypatch):
    model.eval()
    data = _preprocess(model, samples, False)
    with torch.no_grad():
        outs = model(**data, mode='tensor')
    assert [o['heatmap'].shape[1] for o in outs] == [1, 2, 2, 1, 2, 2]
    expected_channels = dict(reg=2, height=1, dim=3, rot=2, vel=2)
    for o in outs:
        for key, channels in expected_channels.items():
            assert tuple(o[key].shape) == (2, channels, 32, 32)
    captured = {}
    decode = model.bbox_head.predict_by_feat

    def keep(preds, metas):
        captured['preds'] = preds
        return decode(preds, metas)

    monkeypatch.setattr(model.bbox_head, 'predict_by_feat', keep)
    with torch.no_grad():
        model(**_preprocess(model, samples, False), mode='predict')
    for o, p in zip(outs, captured['preds']):
        for key in o:
            torch.testing.assert_close(o[key], p[key])


def _image_grad(model, samples):
    model.train()
    data = _preprocess(model, samples[:1], True)
    imgs = data['inputs']['imgs'].clone().requires_grad_(True)
    data['inputs']['imgs'] = imgs
    losses = model(**data, mode='loss')
    sum(losses.values()).backward()
    model.zero_grad()
    return imgs.grad


def test_prev_frame_no_grad_stops_gradient_through_frame_t_minus_1(model, samples):
    net = copy.deepcopy(model)
    net.prev_frame_no_grad = True
    grad = _image_grad(net, samples)
    # Frame T-1's image branch builds no graph: its pixels get exactly 0...
    assert torch.count_nonzero(grad[:, 1]) == 0
    assert torch.count_nonzero(grad[:, 0]) > 0.5 * grad[:, 0].numel()
    # ... while with the option off they do get gradient.
    net.prev_frame_no_grad = False
    grad = _image_grad(net, samples)
    assert torch.count_nonzero(grad[:, 1]) > 0.5 * grad[:, 1].numel()


def test_prev_frame_still_feeds_the_forward_pass(model, samples):
    """No gradient does not mean unused: changing frame T-1's images changes
    the output (eval mode, so BN statistics do not couple the frames)."""
    model.eval()
    data = _preprocess(model, samples[:1], False)
    with torch.no_grad():
        base = model(**data, mode='tensor')[0]['heatmap']
        data['inputs']['imgs'][:, 1] += torch.randn_like(data['inputs']['imgs'][:, 1])
        changed = model(**data, mode='tensor')[0]['heatmap']
    assert (changed - base).abs().max() > 1e-4


def test_wrong_number_of_frames_is_a_clear_error(model, samples):
    model.eval()
    data = _preprocess(model, samples[:1], False)
    one_frame = dict(data['inputs'], imgs=data['inputs']['imgs'][:, :1])
    with pytest.raises(ValueError, match=r"inputs\['imgs'\] has 1 frames.*needs 2"):
        model(one_frame, data['data_samples'], mode='loss')
    geometry = {k: (v[:, :1] if v.dim() == 5 else v)
                for k, v in data['inputs']['geometry'].items()}
    with pytest.raises(ValueError, match='geometry'):
        model(dict(data['inputs'], geometry=geometry), data['data_samples'],
              mode='predict')
    with pytest.raises(ValueError, match='mode'):
        model(data['inputs'], data['data_samples'], mode='bogus')


def test_channels_last_gives_the_same_outputs_and_gradients(model, samples):
    """The NHWC layout is a speed option only: same head outputs and weight
    gradients as NCHW (float32 rounding), and 4D weights end up NHWC."""
    ref, nhwc = copy.deepcopy(model), copy.deepcopy(model)
    nhwc.channels_last = True
    results = []
    for net in (ref, nhwc):
        net.train()
        net.zero_grad()
        data = _preprocess(net, samples, True)
        torch.manual_seed(0)                # the same dropout masks
        losses = net(**data, mode='loss')
        sum(losses.values()).backward()
        results.append((losses, net))
    (loss_a, a), (loss_b, b) = results
    for k in loss_a:
        torch.testing.assert_close(loss_b[k], loss_a[k], rtol=1e-4, atol=1e-4)
    conv_a = a.img_backbone.conv1.weight
    conv_b = b.img_backbone.conv1.weight
    assert conv_b.is_contiguous(memory_format=torch.channels_last)
    assert not conv_b.is_contiguous()
    torch.testing.assert_close(conv_b.grad, conv_a.grad, rtol=1e-3, atol=1e-5)
