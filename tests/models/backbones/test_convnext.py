"""ConvNeXt: torchvision names/shapes and parameter counts, local pretrained
loading checked against a functional forward written here from torchvision's
architecture, stochastic depth, freezing and checkpointing."""
import pytest
import torch
import torch.nn.functional as F

from iabev_plugin.models.backbones import ConvNeXt
from iabev_plugin.models.backbones.convnext import StochasticDepth
from iabev_plugin.registry import MODELS

TV_ARCH = {'tiny': ((3, 3, 9, 3), (96, 192, 384, 768)),
           'small': ((3, 3, 27, 3), (96, 192, 384, 768)),
           'base': ((3, 3, 27, 3), (128, 256, 512, 1024)),
           'large': ((3, 3, 27, 3), (192, 384, 768, 1536))}
# torchvision's documented parameter counts (with the 1000-class classifier)
TV_NUM_PARAMS = {'tiny': 28_589_128, 'small': 50_223_688, 'base': 88_591_464,
                 'large': 197_767_336}
SMALL_ARCH = dict(depths=(1, 1, 2, 1), channels=(8, 16, 24, 32))
EPS = 1e-6


def tv_convnext_shapes(depths, dims):
    """Key -> shape table of torchvision's ConvNeXt state dict."""
    t = {'features.0.0.weight': (dims[0], 3, 4, 4), 'features.0.0.bias': (dims[0],),
         'features.0.1.weight': (dims[0],), 'features.0.1.bias': (dims[0],)}
    for i, (n, c) in enumerate(zip(depths, dims)):
        if i > 0:
            p = f'features.{2 * i}'
            t.update({f'{p}.0.weight': (dims[i - 1],), f'{p}.0.bias': (dims[i - 1],),
                      f'{p}.1.weight': (c, dims[i - 1], 2, 2), f'{p}.1.bias': (c,)})
        for j in range(n):
            p = f'features.{2 * i + 1}.{j}'
            t.update({f'{p}.layer_scale': (c, 1, 1),
                      f'{p}.block.0.weight': (c, 1, 7, 7), f'{p}.block.0.bias': (c,),
                      f'{p}.block.2.weight': (c,), f'{p}.block.2.bias': (c,),
                      f'{p}.block.3.weight': (4 * c, c), f'{p}.block.3.bias': (4 * c,),
                      f'{p}.block.5.weight': (c, 4 * c), f'{p}.block.5.bias': (c,)})
    t.update({'classifier.0.weight': (dims[-1],), 'classifier.0.bias': (dims[-1],),
              'classifier.2.weight': (1000, dims[-1]), 'classifier.2.bias': (1000,)})
    return t


def random_state_dict(depths, dims, seed=0):
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for key, shape in tv_convnext_shapes(depths, dims).items():
        if key.endswith('layer_scale'):
            sd[key] = 0.5 + torch.rand(shape, generator=g)
        elif len(shape) == 1 and 'weight' in key:  # LayerNorm scales
            sd[key] = 0.5 + torch.rand(shape, generator=g)
        elif len(shape) >= 2:
            fan_in = torch.Size(shape[1:]).numel()
            sd[key] = torch.randn(shape, generator=g) / fan_in ** 0.5
        else:
            sd[key] = 0.1 * torch.randn(shape, generator=g)
    return sd


def _ln2d(x, sd, p):
    x = x.permute(0, 2, 3, 1)
    x = F.layer_norm(x, x.shape[-1:], sd[f'{p}.weight'], sd[f'{p}.bias'], EPS)
    return x.permute(0, 3, 1, 2)


def reference_forward(x, sd, depths):
    """Functional torchvision ConvNeXt (eval: no stochastic depth)."""
    x = F.conv2d(x, sd['features.0.0.weight'], sd['features.0.0.bias'], stride=4)
    x = _ln2d(x, sd, 'features.0.1')
    outs = []
    for i, n in enumerate(depths):
        if i > 0:
            p = f'features.{2 * i}'
            x = _ln2d(x, sd, f'{p}.0')
            x = F.conv2d(x, sd[f'{p}.1.weight'], sd[f'{p}.1.bias'], stride=2)
        for j in range(n):
            p = f'features.{2 * i + 1}.{j}'
            c = x.shape[1]
            y = F.conv2d(x, sd[f'{p}.block.0.weight'], sd[f'{p}.block.0.bias'],
                         padding=3, groups=c).permute(0, 2, 3, 1)
            y = F.layer_norm(y, (c,), sd[f'{p}.block.2.weight'],
                             sd[f'{p}.block.2.bias'], EPS)
            y = F.linear(F.gelu(F.linear(y, sd[f'{p}.block.3.weight'],
                                         sd[f'{p}.block.3.bias'])),
                         sd[f'{p}.block.5.weight'], sd[f'{p}.block.5.bias'])
            x = x + sd[f'{p}.layer_scale'] * y.permute(0, 3, 1, 2)
        outs.append(x)
    return outs


def test_tiny_state_dict_matches_torchvision():
    with torch.device('meta'):
        model = ConvNeXt('tiny')
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    expected = {k: v for k, v in tv_convnext_shapes(*TV_ARCH['tiny']).items()
                if not k.startswith('classifier.')}
    assert got == expected


@pytest.mark.parametrize('arch', ['tiny', 'small', 'base', 'large'])
def test_parameter_count_equals_torchvision_minus_classifier(arch):
    with torch.device('meta'):
        model = ConvNeXt(arch)
    c = TV_ARCH[arch][1][-1]
    classifier = 2 * c + c * 1000 + 1000
    assert sum(p.numel() for p in model.parameters()) == \
        TV_NUM_PARAMS[arch] - classifier


def test_base_output_shapes():
    with torch.device('meta'):
        model = ConvNeXt('base', out_indices=(0, 2, 3))
        outs = model(torch.empty(2, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [
        (2, 128, 16, 24), (2, 512, 4, 6), (2, 1024, 2, 3)]


def test_pretrained_load_and_forward_match_reference(tmp_path):
    sd = random_state_dict(**{'depths': SMALL_ARCH['depths'],
                              'dims': SMALL_ARCH['channels']})
    path = tmp_path / 'convnext.pth'
    torch.save(sd, path)
    model = MODELS.build(dict(type='iabev.ConvNeXt', arch=SMALL_ARCH, init_cfg=dict(
        type='Pretrained', checkpoint=str(path))))
    model.init_weights()
    assert sorted(model.pretrained_report.ignored) == [
        'classifier.0.bias', 'classifier.0.weight', 'classifier.2.bias',
        'classifier.2.weight']
    assert model.pretrained_report.missing == []
    for key, value in model.state_dict().items():
        assert torch.equal(value, sd[key]), key
    model.eval()
    x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        outs = model(x)
    for out, ref in zip(outs, reference_forward(x, sd, SMALL_ARCH['depths'])):
        torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)


def test_missing_file_raises_with_path(tmp_path):
    path = tmp_path / 'convnext_tiny-983f1562.pth'
    model = ConvNeXt(SMALL_ARCH, init_cfg=dict(type='Pretrained', checkpoint=str(path)))
    with pytest.raises(FileNotFoundError, match=str(path)):
        model.init_weights()


def test_drop_path_schedule_is_linear():
    with torch.device('meta'):
        model = ConvNeXt('tiny')
    probs = [b.stochastic_depth.p for i in (1, 3, 5, 7) for b in model.features[i]]
    assert len(probs) == 18
    expected = [0.1 * k / 17 for k in range(18)]
    assert probs == pytest.approx(expected)


def test_stochastic_depth_drops_whole_samples():
    torch.manual_seed(0)
    sd = StochasticDepth(0.5)
    x = torch.ones(2000, 3, 2, 2)
    sd.train()
    y = sd(x)
    per_sample = y.flatten(1)
    # every sample is all 0 or all 1 / (1 - p) = 2
    assert torch.all((per_sample == 0).all(1) | (per_sample == 2).all(1))
    kept = (per_sample[:, 0] > 0).float().mean().item()
    assert abs(kept - 0.5) < 0.05
    sd.eval()
    assert torch.equal(sd(x), x)


def test_frozen_stages_and_with_cp():
    torch.manual_seed(0)
    model = ConvNeXt(SMALL_ARCH, frozen_stages=2, drop_path_rate=0.0)
    model.init_weights()
    frozen = {'features.0.', 'features.1.', 'features.2.', 'features.3.'}
    for name, p in model.named_parameters():
        assert p.requires_grad != name.startswith(tuple(frozen)), name
    cp = ConvNeXt(SMALL_ARCH, frozen_stages=2, drop_path_rate=0.0, with_cp=True)
    cp.load_state_dict(model.state_dict())
    x = torch.randn(2, 3, 32, 32)
    grads = []
    for m in (model, cp):
        m.train()
        out = m(x)
        sum(o.square().mean() for o in out).backward()
        grads.append({n: p.grad for n, p in m.named_parameters() if p.requires_grad})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 0
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-4,
                                   atol=1e-7)


def test_invalid_arch():
    with pytest.raises(ValueError, match='arch'):
        ConvNeXt('huge')
    with pytest.raises(KeyError, match='depths'):
        ConvNeXt(dict(channels=(1, 2, 3, 4)))
