"""benchmarks/train_step_flops.py credits every FLOP of a train step to the
component that made it, backward included, also where a component returns
a list (FlopCounterMode's module tracker misplaces backward there): checked
against the closed-form FLOPs of a convolution and a linear layer."""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / 'benchmarks'))
import train_step_flops as bench  # noqa: E402


class _Backbone(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 8, 3)

    def forward(self, x):
        return [self.conv(x)]             # a list, as the neck / head return


class _Head(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.fc = torch.nn.Linear(8, 4)

    def forward(self, feats):
        return [self.fc(feats[0].mean((2, 3)))]


class _Detector(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.img_backbone, self.bbox_head = _Backbone(), _Head()

    def train_step(self, x, wrapper):
        loss = self.bbox_head(self.img_backbone(x))[0].square().sum()
        loss.backward()
        return loss


def test_flops_per_component_forward_and_backward():
    torch.manual_seed(0)
    model, x = _Detector(), torch.randn(2, 3, 16, 16)
    result = bench.count_flops(model, x, None)
    conv = 2 * 2 * 8 * 3 * 9 * 14 * 14    # 2 x N x Cout x Cin x k^2 x Hout x Wout
    fc = 2 * 2 * 8 * 4
    # backward: the weight gradients (same FLOPs as the forward); the input
    # needs none, the linear layer's input gradient is one more matmul
    assert result['components'] == {'backbone': 2 * conv, 'head': 3 * fc}
    from torch.utils.flop_counter import FlopCounterMode
    counter = FlopCounterMode(display=False)
    with counter:
        model.train_step(x, None)
    assert result['total'] == counter.get_total_flops()
    # the forwards are restored
    assert 'wrapped' not in model.img_backbone.forward.__qualname__


def test_head_choice_names_the_demo_pairs():
    from iabev_plugin.apis.demo import DEMO_CONFIGS
    both = bench.demo_configs('both')
    assert both == {**bench.demo_configs('light'), **bench.demo_configs('full')}
    assert bench.demo_configs('light') == {
        'BEVDepth (light head)': DEMO_CONFIGS['light']['bevdepth'],
        'IA-BEV (light head)': DEMO_CONFIGS['light']['iabev']}
    assert len(both) == 4 and all(
        (Path(__file__).resolve().parents[2] / c).is_file()
        for c in both.values())
