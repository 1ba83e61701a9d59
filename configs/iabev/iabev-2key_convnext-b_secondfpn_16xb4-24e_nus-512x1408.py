# IA-BEV ConvNeXt-B, 512x1408, nuScenes, with BEVDepth's official 24-epoch
# 512x1408 recipe (bev_depth_lss_r50_512x1408_128x128_24e_2key:
# 24 epochs, no CBGS / EMA, weight decay 1e-3); no paper row by itself: the
# Table 1 config, iabev-2key_convnext-b_secondfpn_16xb4-cbgs-ema-20e_nus-512x1408.py, is this
# one with the paper's main-results setup (20 epochs, CBGS, EMA).
# The ImageNet ConvNeXt-B is a local file (never downloaded; missing ->
# FileNotFoundError saying where to get it); from scratch:
#   --cfg-options model.img_backbone.init_cfg=None
_base_ = [
    '../_base_/datasets/nuscenes_512x1408.py',
    '../_base_/models/bevdepth_r50.py',
    '../_base_/schedules/adamw_24e.py',
    '../_base_/default_runtime.py',
]
import runpy  # noqa: E402  (the IA-BEV delta, below)

# The IA-BEV delta (../_base_/models/iabev.py) on BEVDepth with a ConvNeXt-B
# and the deformable conv in its DepthNet (as the nuScenes R50 config).
__iabev = runpy.run_path('{{ fileDirname }}/../_base_/models/iabev.py')
stereo_channels = 64
model = __iabev['iabev_model'](
    _base_, stereo_channels=stereo_channels,
    shared_depth_net=dict(**_base_.model.depth_net, use_dcn=True,
                          dcn_groups=4),
    img_backbone=dict(_delete_=True, type='iabev.ConvNeXt', arch='base',
                      out_indices=(0, 1, 2, 3), drop_path_rate=0.2,
                      init_cfg=dict(
                          type='mmengine.Pretrained',
                          checkpoint='checkpoints/convnext_base-6075fbad.pth')),
    img_neck=dict(in_channels=[128, 256, 512, 1024]),
    bbox_head=dict(train_cfg=dict(code_weights=[1.0] * 10)),
)
train_dataloader = dict(batch_size=4)
# fp16 AMP; weight decay 1e-3 at high resolution; lr 2e-4 per 64 samples.
optim_wrapper = dict(type='mmengine.AmpOptimWrapper', dtype='float16',
                     optimizer=dict(weight_decay=1e-3))
auto_scale_lr = dict(enable=True, base_batch_size=64)
