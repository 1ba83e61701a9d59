"""DepthNet: shapes, the camera gating against a functional recomputation,
per-camera locality of the (B, N) -> B*N ordering, gradients, ASPP, DCN."""

import pytest
import torch
import torch.nn.functional as F

from iabev_plugin.models.depth import ASPP
from iabev_plugin.registry import MODELS

B, N, C_IN, MID, CTX, D, H, W = 2, 3, 12, 16, 5, 7, 4, 6


def _net(**kwargs):
    torch.manual_seed(0)
    return MODELS.build(dict(type='iabev.DepthNet', in_channels=C_IN, mid_channels=MID,
                             context_channels=CTX, depth_channels=D, **kwargs))


def _inputs(seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B * N, C_IN, H, W, generator=g),
            torch.randn(B, N, 27, generator=g))


def test_shapes():
    out = _net()(*_inputs())
    assert out['depth_logits'].shape == (B * N, D, H, W)
    assert out['context'].shape == (B * N, CTX, H, W)


def test_forward_equals_functional_recomputation():
    net = _net()
    x, m = _inputs()
    with torch.no_grad():  # non-trivial BN statistics for the camera vector
        net.bn.running_mean.uniform_(-1, 1)
        net.bn.running_var.uniform_(0.5, 2.0)
    net.eval()
    with torch.no_grad():
        out = net(x, m)
        bn = net.bn
        cam = (m.reshape(B * N, 27) - bn.running_mean) / torch.sqrt(
            bn.running_var + bn.eps) * bn.weight + bn.bias
        feat = net.reduce_conv(x)

        def gate(mlp, se):
            e = F.linear(F.relu(F.linear(cam, mlp.fc1.weight, mlp.fc1.bias)),
                         mlp.fc2.weight, mlp.fc2.bias)[..., None, None]
            e = F.conv2d(F.relu(F.conv2d(e, se.conv_reduce.weight, se.conv_reduce.bias)),
                         se.conv_expand.weight, se.conv_expand.bias)
            return torch.sigmoid(e)

        ctx = F.conv2d(feat * gate(net.context_mlp, net.context_se),
                       net.context_conv.weight, net.context_conv.bias)
        depth = net.depth_conv(feat * gate(net.depth_mlp, net.depth_se))
    torch.testing.assert_close(out['context'], ctx)
    torch.testing.assert_close(out['depth_logits'], depth)


def test_camera_parameters_act_per_image():
    net = _net().eval()
    x, m = _inputs()
    with torch.no_grad():
        base = net(x, m)
        m2 = m.clone()
        m2[1, 0] += 1.0  # camera 0 of sample 1 = image 1 * N + 0
        moved = net(x, m2)
    changed = [not torch.allclose(base['depth_logits'][i], moved['depth_logits'][i])
               for i in range(B * N)]
    assert changed == [i == N for i in range(B * N)]
    assert not torch.allclose(base['context'][N], moved['context'][N])


def test_gradients_reach_mlp_input_and_parameters():
    net = _net()
    x, m = _inputs()
    x.requires_grad_()
    m.requires_grad_()
    out = net(x, m)
    loss = out['depth_logits'].log_softmax(1).mean() + out['context'].square().mean()
    loss.backward()
    assert m.grad is not None and m.grad.abs().sum() > 0
    assert x.grad.abs().sum() > 0
    for name, p in net.named_parameters():
        assert p.grad is not None, name


def test_parameter_names_follow_bevdepth():
    names = set(_net().state_dict())
    for key in ('reduce_conv.0.weight', 'reduce_conv.1.running_var', 'context_conv.bias',
                'bn.weight', 'depth_mlp.fc1.weight', 'context_mlp.fc2.bias',
                'depth_se.conv_reduce.weight', 'context_se.conv_expand.bias',
                'depth_conv.0.conv1.weight', 'depth_conv.2.bn2.bias',
                'depth_conv.3.aspp4.atrous_conv.weight',
                'depth_conv.3.global_avg_pool.1.weight', 'depth_conv.3.conv1.weight',
                'depth_conv.5.weight'):
        assert key in names, key


def test_aspp_pooled_branch_equals_bilinear_upsampling():
    torch.manual_seed(0)
    aspp = ASPP(6, 4).eval()
    x = torch.randn(2, 6, 5, 7)
    with torch.no_grad():
        pooled = aspp.global_avg_pool(x)
        up = F.interpolate(pooled, size=(5, 7), mode='bilinear', align_corners=True)
        branches = [aspp.aspp1(x), aspp.aspp2(x), aspp.aspp3(x), aspp.aspp4(x), up]
        ref = torch.relu(aspp.bn1(aspp.conv1(torch.cat(branches, 1))))
        torch.testing.assert_close(aspp(x), ref)


def test_bad_mlp_input():
    net = _net()
    x, m = _inputs()
    with pytest.raises(ValueError, match='mlp_input'):
        net(x, m[..., :26])
    with pytest.raises(ValueError, match='B\\*N'):
        net(x, m[:1])


def test_dcn_zero_and_integer_offsets():
    # pure PyTorch (iabev_plugin/ops/deform_conv.py): no torchvision needed
    from iabev_plugin.models.depth import DeformConv2dPack
    torch.manual_seed(0)
    dcn = DeformConv2dPack(8, 8, groups=4)
    dcn.init_weights()
    x = torch.randn(2, 8, 6, 7)
    # zero offsets (the init) = a plain grouped conv
    torch.testing.assert_close(dcn(x), F.conv2d(x, dcn.weight, padding=1, groups=4))
    # every tap moved by (+1, +1) = the grouped conv of the image shifted by one
    with torch.no_grad():
        dcn.conv_offset.bias.fill_(1.0)
    # out(i, j) = sum_k w(k) x(i + ky, j + kx), zero beyond the last row/column
    ref = F.conv2d(F.pad(x, (0, 2, 0, 2)), dcn.weight, groups=4)
    torch.testing.assert_close(dcn(x), ref, rtol=1e-4, atol=1e-5)
    out = _net(use_dcn=True)(*_inputs())
    assert out['depth_logits'].shape == (B * N, D, H, W)
