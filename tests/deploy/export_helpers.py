"""Helpers of the export tests (imported by name: pytest puts this folder
on sys.path)."""
import copy
from pathlib import Path

import torch

from iabev_plugin.registry import MODELS

REPO = Path(__file__).resolve().parents[2]
CONFIGS = dict(
    bevdepth=REPO / 'configs' / 'tests' / 'bevdepth_tiny_synthetic.py',
    iabev=REPO / 'configs' / 'tests' / 'iabev_tiny_synthetic.py')


def build_tiny_model(cfg) -> torch.nn.Module:
    """The config's model, seeded, in eval mode; IA-BEV's SPM decoders get
    non-zero last convs (they are zero-initialised, which would make SPM the
    shared DepthNet)."""
    torch.manual_seed(0)
    model = MODELS.build(copy.deepcopy(cfg.model))
    model.init_weights()
    decoders = getattr(model.depth_net, 'decoders', None)
    if decoders is not None:
        gen = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for dec in decoders:
                dec.last_conv.weight.copy_(torch.randn(
                    dec.last_conv.weight.shape, generator=gen) * 0.3)
    return model.eval()
