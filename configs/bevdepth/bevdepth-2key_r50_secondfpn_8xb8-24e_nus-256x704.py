# The paper's ablation setup (Tables 3-5: 24 epochs, no CBGS, no EMA, no
# Depth Refinement), baseline row of Table 3 (0.330 mAP / 0.425 NDS):
# BEVDepth R50, 2 key frames, 256x704, nuScenes, BEVDepth's official
# bev_depth_lss_r50_256x704_128x128_24e_2key recipe (8 GPUs x 8 samples).
# Every value against the official file and line: docs/official_recipe.md.
# The main-results setup (Table 1): bevdepth-2key_r50_secondfpn_8xb8-cbgs-ema-20e_nus-256x704.py.
_base_ = [
    '../_base_/datasets/nuscenes.py',
    '../_base_/models/bevdepth_r50.py',
    '../_base_/schedules/adamw_24e.py',
    '../_base_/default_runtime.py',
]
train_dataloader = dict(batch_size=8, num_workers=4)

# nuScenes-only values (the CPU demo configs share the bases and keep theirs).
model = dict(
    # ImageNet ResNet-50 (BEVDepth: torchvision://resnet50), a local file that
    # is never downloaded; missing -> FileNotFoundError saying where to get it.
    # Training from scratch is an explicit choice:
    #   --cfg-options model.img_backbone.init_cfg=None
    img_backbone=dict(init_cfg=dict(
        _delete_=True, type='mmengine.Pretrained',
        checkpoint='checkpoints/resnet50-0676ba61.pth')),
    # BEVDepth's DepthNet: deformable 3x3 conv (groups 4) after the ASPP
    depth_net=dict(use_dcn=True, dcn_groups=4),
    # the 2key config sets all ten code weights to 1.0 (velocity too)
    bbox_head=dict(train_cfg=dict(code_weights=[1.0] * 10)),
)
# fp16 AMP (BEVDepth: precision=16); lr 2e-4 is for a total batch of 64 and
# scales linearly with the real one (world size x batch_size).
optim_wrapper = dict(type='mmengine.AmpOptimWrapper', dtype='float16')
auto_scale_lr = dict(enable=True, base_batch_size=64)
