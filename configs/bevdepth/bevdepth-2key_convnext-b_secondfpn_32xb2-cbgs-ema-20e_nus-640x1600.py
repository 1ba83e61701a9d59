# The paper's main-results setup (Sec. 4.2: "20 epochs using both CBGS and
# EMA"), Table 2 (nuScenes test), row BEVDepth-ConvNeXt-B 640x1600: 0.520 mAP /
# 0.609 NDS (BEVDepth's own number).  BEVDepth's 640x1600 recipe
# (bev_depth_lss_r50_640x1600_128x128_24e_2key: resize range, weight decay 1e-3)
# with an ImageNet ConvNeXt-B, 2 samples per GPU (lr scaled by
# auto_scale_lr), 20 epochs, lr x0.1 at epochs 16 and 19, CBGS, EMA 0.999.
# The baseline of ../iabev/iabev-2key_convnext-b_secondfpn_32xb2-cbgs-ema-20e_nus-640x1600.py.
# Values: docs/official_recipe.md.
_base_ = [
    '../_base_/datasets/nuscenes_640x1600.py',
    '../_base_/models/bevdepth_r50.py',
    '../_base_/schedules/adamw_24e.py',
    '../_base_/default_runtime.py',
]
model = dict(
    # ImageNet ConvNeXt-B, a local file that is never downloaded (missing ->
    # FileNotFoundError saying where to get it); from scratch:
    #   --cfg-options model.img_backbone.init_cfg=None
    img_backbone=dict(
        _delete_=True, type='iabev.ConvNeXt', arch='base', out_indices=(0, 1, 2, 3),
        drop_path_rate=0.2,
        init_cfg=dict(type='mmengine.Pretrained',
                      checkpoint='checkpoints/convnext_base-6075fbad.pth')),
    img_neck=dict(in_channels=[128, 256, 512, 1024]),
    depth_net=dict(use_dcn=True, dcn_groups=4),
    bbox_head=dict(train_cfg=dict(code_weights=[1.0] * 10)),
)
# fp16 AMP; weight decay 1e-3 at high resolution; lr 2e-4 per 64 samples.
optim_wrapper = dict(type='mmengine.AmpOptimWrapper', dtype='float16',
                     optimizer=dict(weight_decay=1e-3))
auto_scale_lr = dict(enable=True, base_batch_size=64)

train_dataloader = dict(
    batch_size=2, num_workers=4,
    dataset=dict(_delete_=True, type='iabev.CBGSDataset', seed=0,
                 dataset={{_base_.train_dataloader.dataset}}))
param_scheduler = [
    dict(type='mmengine.MultiStepLR', by_epoch=True, milestones=[16, 19], gamma=0.1),
]
train_cfg = dict(max_epochs=20, val_interval=20)
custom_hooks = [
    dict(type='iabev.IterationSeedHook'),
    # averaged = 0.999 averaged + 0.001 model, every iteration, BN buffers too
    dict(type='mmengine.EMAHook', ema_type='mmengine.ExponentialMovingAverage', momentum=0.001,
         update_buffers=True),
]
