"""The issue-20 SBL switches that change inference are refused by the export
by name (the graph implements round-0 uniform hypotheses and stereo on every
image); the training-only ones export as before."""
import copy

import pytest

from iabev_plugin.deploy import ExportableDetector
from export_helpers import build_tiny_model


@pytest.mark.parametrize('key, value, message', [
    ('hypothesis_spacing', 'inverse', r"hypothesis_spacing='inverse'\) is "
                                      'not exported'),
    ('min_baseline', 0.5, r'min_baseline=0.5\) is not exported')])
def test_inference_levers_are_refused_by_name(tiny_cfgs, key, value,
                                              message):
    cfg = copy.deepcopy(tiny_cfgs['iabev'])
    cfg.model.stereo[key] = value
    with pytest.raises(ValueError, match=message):
        ExportableDetector(build_tiny_model(cfg))


def test_training_only_levers_export(tiny_cfgs):
    cfg = copy.deepcopy(tiny_cfgs['iabev'])
    cfg.model.stereo_moving_speed = 0.3
    cfg.model.joint_frame_encoding = True
    cfg.model.stereo_loss = dict(type='StereoMatchingLoss',
                                 depth_bins=cfg.model.stereo.depth_bins)
    ExportableDetector(build_tiny_model(cfg))       # no error
