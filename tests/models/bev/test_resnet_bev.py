"""BEV encoder (BEVDepth trunk + neck) and a few training steps with CenterHead."""
import pytest
import torch
from mmengine.structures import InstanceData

from iabev_plugin.models.bev import BEVEncoder, BEVResNet
from iabev_plugin.registry import MODELS

# BEVDepth, 2 key frames: 80 * 2 BEV channels, trunk 160/320/640, neck 4 x 64.
BEVDEPTH_TRUNK = dict(type='BEVResNet', in_channels=160, depth=18, num_stages=3,
                      strides=(1, 2, 2), base_channels=160, out_indices=(0, 1, 2))
BEVDEPTH_NECK = dict(type='SECONDFPN', in_channels=[160, 160, 320, 640],
                     upsample_strides=[1, 2, 4, 8], out_channels=[64, 64, 64, 64])


def _basic_block_params(c_in, c, with_down):
    convs = 9 * c_in * c + 9 * c * c + (c_in * c if with_down else 0)
    norms = 2 * c * (3 if with_down else 2)
    return convs + norms


def test_bevdepth_encoder_shapes_and_size():
    enc = MODELS.build(dict(type='iabev.BEVEncoder', trunk=BEVDEPTH_TRUNK,
                            neck=BEVDEPTH_NECK)).eval()
    default = BEVEncoder()           # the defaults are BEVDepth's config
    assert [p.shape for p in default.parameters()] == [p.shape for p in enc.parameters()]
    # 32 x 32 instead of 128 x 128 keeps the test fast; the layout is the same.
    x = torch.randn(1, 160, 32, 32)
    with torch.no_grad():
        levels = enc.trunk(x)
        out = enc(x)
    assert [tuple(t.shape[1:]) for t in levels] == [
        (160, 32, 32), (160, 16, 16), (320, 8, 8), (640, 4, 4)]
    assert enc.trunk.level_channels == [160, 160, 320, 640]
    assert len(out) == 1 and out[0].shape == (1, 256, 32, 32)
    # Independent parameter count: stem 7x7 conv + BN, 2 basic blocks per
    # stage (first block of stages 2, 3 with a 1x1 projection), 4 deconvs + BN.
    stem = 160 * 160 * 49 + 2 * 160
    stages = (_basic_block_params(160, 160, False) * 2
              + _basic_block_params(160, 320, True) + _basic_block_params(320, 320, False)
              + _basic_block_params(320, 640, True) + _basic_block_params(640, 640, False))
    neck = sum(c * 64 * s * s + 2 * 64 for c, s in zip([160, 160, 320, 640], [1, 2, 4, 8]))
    assert sum(p.numel() for p in enc.parameters()) == stem + stages + neck


def test_trunk_init_and_input_checks():
    trunk = BEVResNet(in_channels=8, base_channels=8)
    trunk.init_weights()
    blocks = [m for m in trunk.modules() if type(m).__name__ == 'BasicBlock']
    assert len(blocks) == 6
    assert all(float(b.bn2.weight.abs().sum()) == 0 for b in blocks)  # zero-init
    with pytest.raises(ValueError, match='divisible'):
        trunk(torch.randn(1, 8, 36, 36))
    with pytest.raises(ValueError, match='channels'):
        trunk(torch.randn(1, 4, 32, 32))
    with pytest.raises(KeyError, match='with_maxpool'):
        BEVResNet(with_maxpool=True)


@pytest.fixture
def single_thread(suite_threads):
    """Tiny tensors: one intra-op thread is faster and, on a shared machine,
    avoids threads spinning against other processes (restored afterwards)."""
    before = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(before)


@pytest.mark.main_pass_only(reason='a training trend: its margin dwarfs '
                            'kernel rounding; the AVX2 / thread passes '
                            'add nothing')
def test_training_steps_reduce_loss(single_thread):
    torch.manual_seed(0)
    bev = dict(x=[-51.2, 51.2, 3.2], y=[-51.2, 51.2, 3.2], z=[-5, 3, 8])
    enc = BEVEncoder(
        trunk=dict(type='BEVResNet', in_channels=16, base_channels=16),
        neck=dict(type='SECONDFPN', in_channels=[16, 16, 32, 64], upsample_strides=[1, 2, 4, 8],
                  out_channels=[16, 16, 16, 16]))
    head = MODELS.build(dict(
        type='CenterHead', in_channels=64, share_conv_channel=16,
        separate_head=dict(head_conv=16),
        bbox_coder=dict(type='CenterPointBBoxCoder', bev=bev)))
    enc.init_weights()
    x = torch.randn(2, 16, 32, 32)
    boxes = torch.tensor([[10.0, 5.0, 0.0, 4.5, 1.9, 1.6, 0.5, 2.0, 0.0],
                          [-20.0, 30.0, 0.5, 10.0, 2.8, 3.5, -1.0, 0.0, 0.0],
                          [0.0, -25.0, -0.2, 0.7, 0.7, 1.8, 0.0, 0.5, 0.5]])
    gts = [InstanceData(bboxes_3d=boxes, labels_3d=torch.tensor([0, 3, 8])),
           InstanceData(bboxes_3d=boxes[:1], labels_3d=torch.tensor([0]))]
    params = list(enc.parameters()) + list(head.parameters())
    opt = torch.optim.Adam(params, lr=3e-3)
    history = []
    for _ in range(12):
        losses = head.loss(enc(x), gts)
        total = sum(losses.values())
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(float(total.detach()))
    assert all(torch.isfinite(torch.tensor(history)))
    assert history[-1] < 0.3 * history[0], history
