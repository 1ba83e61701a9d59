"""The nuScenes configs' ImageNet checkpoints: a missing file fails at
``init_weights`` with what the file is, where to download it, where to put
it, and how to train from scratch instead; nothing is downloaded."""
import os
from pathlib import Path

import pytest
import torch
from mmengine.config import Config
from mmengine.registry import DefaultScope

import iabev_plugin  # noqa: F401
from iabev_plugin.models.backbones.checkpoints import (
    KNOWN_CHECKPOINTS, missing_checkpoint_message)
from iabev_plugin.registry import MODELS

REPO = Path(__file__).resolve().parents[3]


@pytest.mark.parametrize('rel,name', [
    ('bevdepth/bevdepth_r50_2key_256x704_nus.py', 'resnet50-0676ba61.pth'),
    ('iabev/iabev_convnext-b_2key_512x1408_20e_cbgs_ema_nus.py',
     'convnext_base-6075fbad.pth')])
def test_missing_imagenet_checkpoint_says_where_to_get_it(rel, name, tmp_path,
                                                          monkeypatch):
    cfg = Config.fromfile(str(REPO / 'configs' / rel))
    assert cfg.model.img_backbone.init_cfg.checkpoint == f'checkpoints/{name}'
    monkeypatch.chdir(tmp_path)          # no checkpoints/ folder here
    with DefaultScope.overwrite_default_scope('iabev'):
        backbone = MODELS.build(cfg.model.img_backbone)
    with pytest.raises(FileNotFoundError) as err:
        backbone.init_weights()
    msg = str(err.value)
    url = KNOWN_CHECKPOINTS[name][1]
    assert url in msg
    assert str(tmp_path / 'checkpoints' / name) in msg        # where to put it
    assert 'init_cfg=None' in msg                             # from scratch
    assert 'never download' in msg


def test_present_checkpoint_loads_and_unknown_names_still_explain(tmp_path,
                                                                  monkeypatch):
    monkeypatch.chdir(tmp_path)
    msg = missing_checkpoint_message('weights/mine.pth')
    assert str(tmp_path / 'weights' / 'mine.pth') in msg and 'http' not in msg
    # a file that is there is loaded (a tiny ResNet's own state dict)
    from iabev_plugin.models.backbones import ResNet
    src = ResNet(depth=18, base_channels=8)
    (tmp_path / 'checkpoints').mkdir()
    torch.save(src.state_dict(), tmp_path / 'checkpoints' / 'r18.pth')
    dst = ResNet(depth=18, base_channels=8, init_cfg=dict(
        type='Pretrained', checkpoint='checkpoints/r18.pth'))
    dst.init_weights()
    assert not dst.pretrained_report.missing
    assert os.path.isfile(dst.pretrained_report.checkpoint)
