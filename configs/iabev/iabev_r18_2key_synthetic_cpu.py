# Small IA-BEV for a 2-core CPU on the synthetic world (the demo): the CPU
# BEVDepth config with only the depth components and losses swapped, and a
# shorter schedule.
_base_ = ['../bevdepth/bevdepth_r18_2key_synthetic_cpu.py']

# 1000 iterations: an IA-BEV step (stereo, instance parsing, SPM decoders,
# 2D instance loading) costs ~0.58 s against BEVDepth's ~0.35 s on 2 cores,
# so IA-BEV's 1000 take about the wall-clock time of BEVDepth's 1600 and
# `make demo` stays under 15 minutes.
max_iters = 1000
param_scheduler = [
    dict(type='LinearLR', start_factor=0.1, by_epoch=False, begin=0, end=50),
    dict(type='CosineAnnealingLR', by_epoch=False, begin=50, end=max_iters,
         eta_min=1e-5),
]
train_cfg = dict(max_iters=max_iters, val_interval=max_iters)
default_hooks = dict(checkpoint=dict(interval=max_iters))

stereo_channels = 16
# The baseline's pipelines plus the 2D instances.  The demo world is small:
# keep every image's augmentation-independent instance parts (GT silhouettes,
# decoded masks) in memory (~0.1 MB each).
instances2d = dict(type='iabev.LoadInstances2D', source='segmentor',
                   file='instances2d/segmentor.json',
                   data_root=_base_.data_root,
                   classes=_base_.class_names,
                   cache_size=2400)
# LoadInstances2D goes right before packing.
train_pipeline = (_base_.train_pipeline[:-1] + [instances2d]
                  + _base_.train_pipeline[-1:])
test_pipeline = (_base_.test_pipeline[:-1] + [instances2d]
                 + _base_.test_pipeline[-1:])
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
model = dict(
    type='IABEV',
    img_neck=dict(return_stereo_feat=True, stereo_in_index=0,
                  stereo_channels=stereo_channels),
    depth_net=dict(_delete_=True, type='StructuralPriorsDepthNet',
                   depth_net={{_base_.model.depth_net}},
                   num_groups=6, decoder_mode='category',
                   use_box_embedding=True),
    instance_parser=dict(type='InstanceParser', stride={{_base_.feat_stride}},
                         score_thr=0.3),
    stereo=dict(type='SelfBoostingStereo', in_channels=stereo_channels,
                depth_bins={{_base_.depth_bins}}, rounds=2,
                num_hypotheses=[12, 20, 20], sigma_thr=1.0,
                num_groups=4, conv_channels=[8, 8]),
    instance_depth_loss=dict(type='InstanceDepthLoss',
                             depth_bins={{_base_.depth_bins}},
                             loss_abs_weight=0.5, loss_rel_weight=2.0),
)
