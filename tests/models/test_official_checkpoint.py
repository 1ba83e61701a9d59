"""Official BEVDepth R50 state-dict keys -> ours: hand-written official names
of each kind of layer, and a whole official-named state dict (our R50
nuScenes model's tensors under the official module names) that must load
into our model with strict=True after conversion."""
import re
from pathlib import Path

import pytest
import torch
from mmengine.config import Config
from mmengine.registry import DefaultScope

import iabev_plugin  # noqa: F401
from iabev_plugin.engine import safe_torch_load
from iabev_plugin.models.official_checkpoint import (
    convert_bevdepth_state_dict, main, official_key_to_ours)
from iabev_plugin.registry import MODELS

REPO = Path(__file__).resolve().parents[2]

# official name (BaseBEVDepth, mmdet / mmdet3d / mmcv module names) -> ours
EXAMPLES = {
    'backbone.img_backbone.layer3.5.bn2.running_var':
        'img_backbone.layer3.5.bn2.running_var',
    'backbone.img_neck.deblocks.0.0.weight': 'img_neck.deblocks.0.0.weight',
    'backbone.depth_net.depth_conv.4.conv_offset.weight':
        'depth_net.depth_conv.4.conv_offset.weight',
    'backbone.depth_net.depth_conv.3.aspp2.atrous_conv.weight':
        'depth_net.depth_conv.3.aspp2.atrous_conv.weight',
    'head.trunk.layer2.0.downsample.1.weight':
        'bev_encoder.trunk.layer2.0.downsample.1.weight',
    'head.neck.deblocks.3.1.running_mean': 'bev_encoder.neck.deblocks.3.1.running_mean',
    'head.shared_conv.conv.weight': 'bbox_head.shared_conv.0.weight',
    'head.shared_conv.bn.num_batches_tracked':
        'bbox_head.shared_conv.1.num_batches_tracked',
    'head.task_heads.5.heatmap.0.conv.weight':
        'bbox_head.task_heads.5.heatmap.0.0.weight',
    'head.task_heads.2.vel.0.bn.bias': 'bbox_head.task_heads.2.vel.0.1.bias',
    'head.task_heads.0.reg.1.bias': 'bbox_head.task_heads.0.reg.1.bias',
}


def test_examples():
    for official, ours in EXAMPLES.items():
        assert official_key_to_ours(official) == ours
    with pytest.raises(KeyError, match='no counterpart'):
        official_key_to_ours('head.something_new.weight')


def _official_name(ours: str) -> str:
    """Our key -> the official module path (written independently of the
    converter: ConvModule children are named conv / bn there)."""
    for a, b in (('img_backbone.', 'backbone.img_backbone.'),
                 ('img_neck.', 'backbone.img_neck.'),
                 ('depth_net.', 'backbone.depth_net.'),
                 ('bev_encoder.', 'head.'), ('bbox_head.', 'head.')):
        if ours.startswith(a):
            name = b + ours[len(a):]
            break
    name = re.sub(r'^head\.shared_conv\.0\.', 'head.shared_conv.conv.', name)
    name = re.sub(r'^head\.shared_conv\.1\.', 'head.shared_conv.bn.', name)
    m = re.match(r'^(head\.task_heads\.\d+\.\w+\.\d+)\.([01])\.(.*)$', name)
    if m:
        name = f"{m.group(1)}.{'conv' if m.group(2) == '0' else 'bn'}.{m.group(3)}"
    return 'model.' + name


def test_a_whole_official_state_dict_loads_strictly(tmp_path):
    cfg = Config.fromfile(str(REPO / 'configs/bevdepth/bevdepth_r50_2key_256x704_nus.py'))
    with DefaultScope.overwrite_default_scope('iabev'):
        model = MODELS.build(cfg.model)
    ours = model.state_dict()
    official = {_official_name(k): v.clone() for k, v in ours.items()}
    for buf in ('frustum', 'voxel_size', 'voxel_coord', 'voxel_num'):
        official[f'model.backbone.{buf}'] = torch.zeros(3)
    converted, dropped = convert_bevdepth_state_dict(official)
    assert len(dropped) == 4
    assert sorted(converted) == sorted(ours)
    model.load_state_dict(converted, strict=True)
    # the file the command writes loads with our weights-only loader
    src, dst = tmp_path / 'official.pth', tmp_path / 'ours.pth'
    torch.save({'state_dict': official, 'epoch': 23}, src)
    assert main([str(src), str(dst)]) == 0
    saved = safe_torch_load(str(dst), 'cpu')
    assert sorted(saved['state_dict']) == sorted(ours)
    torch.testing.assert_close(saved['state_dict']['depth_net.depth_conv.4.weight'],
                               ours['depth_net.depth_conv.4.weight'])


def test_depth_aggregation_is_refused():
    with pytest.raises(KeyError, match='Depth Refinement'):
        convert_bevdepth_state_dict(
            {'model.backbone.depth_aggregation_net.out_conv.0.weight': torch.zeros(1)})
