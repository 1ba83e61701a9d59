# BEVDepth: AdamW, lr 2e-4 at total batch 64 (linear in the batch), 24 epochs,
# lr x0.1 at epochs 19 and 23, grad clip 5.
optim_wrapper = dict(
    type='mmengine.OptimWrapper',
    optimizer=dict(type='mmengine.AdamW', lr=2e-4, weight_decay=1e-7),
    clip_grad=dict(max_norm=5, norm_type=2))
param_scheduler = [
    dict(type='mmengine.MultiStepLR', by_epoch=True, milestones=[19, 23], gamma=0.1),
]
train_cfg = dict(type='mmengine.EpochBasedTrainLoop', max_epochs=24, val_interval=24)
val_cfg = dict(type='mmengine.ValLoop')
test_cfg = dict(type='mmengine.TestLoop')
auto_scale_lr = dict(enable=False, base_batch_size=64)
