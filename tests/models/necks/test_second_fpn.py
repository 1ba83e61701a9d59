"""SECONDFPN: BEVDepth's image-neck shapes, per-level values against closed
forms (transposed conv = scatter of a channel mix, strided conv = patch
linear map), gradient flow, the stereo-feature option and input checks."""
import pytest
import torch

from iabev_plugin.models.necks import SECONDFPN
from iabev_plugin.registry import MODELS

BN_EPS = 1e-3


def _features(channels, strides, h, w, n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(n, c, h // s, w // s, generator=g)
            for c, s in zip(channels, strides)]


def test_bevdepth_image_neck_shapes():
    neck = MODELS.build(dict(type='iabev.SECONDFPN', in_channels=[256, 512, 1024, 2048],
                             upsample_strides=[0.25, 0.5, 1, 2],
                             out_channels=[128, 128, 128, 128]))
    neck.init_weights()
    feats = _features([256, 512, 1024, 2048], [4, 8, 16, 32], 64, 192, n=1)
    out = neck(feats)
    assert isinstance(out, list) and len(out) == 1
    assert out[0].shape == (1, 512, 4, 12)  # stride 16 of a 64 x 192 image
    assert neck.fused_channels == 512


def test_levels_against_closed_forms():
    c_in, c_out = (3, 4, 5), (2, 3, 2)
    neck = SECONDFPN(in_channels=c_in, out_channels=c_out,
                     upsample_strides=(0.25, 1, 2))
    neck.eval()  # BN with default running stats: y = x / sqrt(1 + eps)
    x0, x1, x2 = _features(c_in, (1, 4, 8), 16, 16, n=2)
    out = neck([x0, x1, x2])[0]
    assert out.shape == (2, 7, 4, 4)
    scale = 1.0 / (1.0 + BN_EPS) ** 0.5
    # level 0: 4x4 conv with stride 4 = linear map of each 4x4 patch
    w0 = neck.deblocks[0][0].weight                              # (2, 3, 4, 4)
    patches = x0.view(2, 3, 4, 4, 4, 4)                           # n c I a J b
    ref0 = torch.einsum('ncIaJb,ocab->noIJ', patches, w0)
    # level 1: 1x1 transposed conv = channel mix (weight is (in, out, 1, 1))
    w1 = neck.deblocks[1][0].weight[:, :, 0, 0]
    ref1 = torch.einsum('nchw,co->nohw', x1, w1)
    # level 2: 2x2 transposed conv, stride 2: out[2i+a, 2j+b] = W[:, :, a, b]^T x[i, j]
    w2 = neck.deblocks[2][0].weight                              # (5, 2, 2, 2)
    ref2 = torch.einsum('ncij,coab->noiajb', x2, w2).reshape(2, 2, 4, 4)
    ref = torch.relu(torch.cat([ref0, ref1, ref2], 1) * scale)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)


def test_gradient_reaches_every_parameter_and_input():
    neck = SECONDFPN(in_channels=(4, 6), out_channels=(3, 3),
                     upsample_strides=(0.5, 2))
    neck.init_weights()
    feats = [f.requires_grad_() for f in _features((4, 6), (1, 4), 8, 8)]
    out = neck(feats)[0]
    out.square().mean().backward()
    for name, p in neck.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(f.grad.abs().sum() > 0 for f in feats)


def test_use_conv_for_no_stride_and_bev_neck():
    # BEVDepth's BEV neck: four levels brought to full resolution, 4 x 64 channels
    neck = SECONDFPN(in_channels=(8, 16, 32, 64), out_channels=(4, 4, 4, 4),
                     upsample_strides=(1, 2, 4, 8), use_conv_for_no_stride=True)
    assert isinstance(neck.deblocks[0][0], torch.nn.Conv2d)
    assert isinstance(neck.deblocks[1][0], torch.nn.ConvTranspose2d)
    out = neck(_features((8, 16, 32, 64), (1, 2, 4, 8), 32, 32))[0]
    assert out.shape == (2, 16, 32, 32)


def test_stereo_feature_option():
    feats = _features((4, 8), (4, 8), 32, 32)
    feats[0].requires_grad_()
    plain = SECONDFPN(in_channels=(4, 8), out_channels=(2, 2),
                      upsample_strides=(0.5, 1), return_stereo_feat=True,
                      detach_stereo=True)
    out = plain(feats)
    assert set(out) == {'img_feat', 'stereo_feat'}
    assert out['img_feat'].shape == (2, 4, 4, 4)
    assert torch.equal(out['stereo_feat'], feats[0])
    assert not out['stereo_feat'].requires_grad  # detached from the backbone
    proj = SECONDFPN(in_channels=(4, 8), out_channels=(2, 2),
                     upsample_strides=(0.5, 1), return_stereo_feat=True,
                     stereo_channels=6)
    out = proj(feats)
    assert out['stereo_feat'].shape == (2, 6, 8, 8)
    out['stereo_feat'].sum().backward()
    assert feats[0].grad is not None
    assert proj.stereo_channels == 6 and plain.stereo_channels == 4


def test_bad_inputs():
    with pytest.raises(ValueError, match='same length'):
        SECONDFPN(in_channels=(4, 8), out_channels=(2,), upsample_strides=(1, 2))
    with pytest.raises(ValueError, match='1/k'):
        SECONDFPN(in_channels=(4,), out_channels=(2,), upsample_strides=(0.3,))
    neck = SECONDFPN(in_channels=(4, 8), out_channels=(2, 2), upsample_strides=(1, 2))
    with pytest.raises(ValueError, match='one resolution'):
        neck([torch.randn(1, 4, 8, 8), torch.randn(1, 8, 5, 4)])
    with pytest.raises(ValueError, match=r'feats\[1\]'):
        neck([torch.randn(1, 4, 8, 8), torch.randn(1, 7, 4, 4)])
