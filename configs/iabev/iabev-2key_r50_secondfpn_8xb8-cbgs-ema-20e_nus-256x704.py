# The paper's main-results setup (Sec. 4.2: "20 epochs using both CBGS and
# EMA"), Table 1 (nuScenes val), row IA-BEV-R50 256x704: 0.400 mAP /
# 0.516 NDS.  The 24-epoch IA-BEV R50 config with 20 epochs, lr x0.1 at
# epochs 16 and 19, CBGS and EMA 0.999 (as
# ../bevdepth/bevdepth-2key_r50_secondfpn_8xb8-cbgs-ema-20e_nus-256x704.py, its baseline).
_base_ = ['./iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']

train_dataloader = dict(dataset=dict(
    _delete_=True, type='iabev.CBGSDataset', seed=0,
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
