# TINY BEVDepth for the end-to-end tests (tests/commands, tests/engine,
# tests/models/detectors): the CPU synthetic config shrunk until one training
# iteration takes a fraction of a second on one core.  Not a model to train.
#
# Data: a synthetic world rendered by `iabev make-synthetic` with its infos
# (`iabev create-data nuscenes`).  Both folders come from the environment so
# that the tests can point the config at their session fixtures (the infos
# live in a different folder than the world there):
#   IABEV_TINY_DATA_ROOT  dataroot of the world (default: data/synth_tiny/ of
#                         the repository)
#   IABEV_TINY_INFO_ROOT  absolute folder of nuscenes_infos_{train,val}.pkl
#                         (default: the same folder)
# Both must end with '/'.  (Config variables are resolved per file, so a
# `--cfg-options data_root=...` would not reach the pipeline and evaluator
# copies; mmengine's `{{$ENV:default}}` substitution reaches all of them.)
_base_ = ['../bevdepth/bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py']

# Defaults are absolute (the repository's data/synth_tiny/, found from this
# file): a relative ann_file would be joined to data_root by the dataset.
data_root = '{{$IABEV_TINY_DATA_ROOT:{{fileDirname}}/../../data/synth_tiny/}}'
info_root = '{{$IABEV_TINY_INFO_ROOT:{{fileDirname}}/../../data/synth_tiny/}}'
train_ann_file = info_root + 'nuscenes_infos_train.pkl'
val_ann_file = info_root + 'nuscenes_infos_val.pkl'
class_names = [
    'car', 'truck', 'construction_vehicle', 'bus', 'trailer', 'barrier',
    'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone'
]

input_size = (64, 160)                 # (H, W), multiples of 32
bev_grid = dict(x=[-51.2, 51.2, 3.2], y=[-51.2, 51.2, 3.2], z=[-5.0, 3.0, 8.0])
depth_bins = [2.0, 58.0, 4.0]          # 14 bins
img_base_channels = 16                 # ResNet-18 stages: 16, 32, 64, 128
neck_channels = 8                      # 4 levels -> 32 channels at stride 16
context_channels = 8
bev_channels = context_channels * 2    # two key frames
bev_neck_channels = 8                  # 4 levels -> 32 channels

# The tests' world is 96x176: resize around the test-time factor (160/176).
ida_aug_conf = dict(final_dim=input_size, resize_lim=(0.91, 1.0),
                    bot_pct_lim=(0.0, 0.0), rot_lim=(-5.4, 5.4), rand_flip=True)
instances2d = dict(source='segmentor', file='instances2d/segmentor.json',
                   data_root=data_root, classes=class_names)
# The parent's pipelines with this ImageAug3D and the 2D instances before
# packing (the IA-BEV tests read them; BEVDepth ignores them).
train_pipeline = ([dict(t, **ida_aug_conf) if t.type == 'iabev.ImageAug3D'
                   else t for t in _base_.train_pipeline[:-1]]
                  + [dict(type='iabev.LoadInstances2D', **instances2d)]
                  + _base_.train_pipeline[-1:])
test_pipeline = ([dict(t, **ida_aug_conf) if t.type == 'iabev.ImageAug3D'
                  else t for t in _base_.test_pipeline[:-1]]
                 + [dict(type='iabev.LoadInstances2D', **instances2d)]
                 + _base_.test_pipeline[-1:])
# Samplers spelled out here, not only inherited, so that no change of the
# parent brings back mmengine 0.10.7's sleep: with a DefaultSampler the
# iteration-based loop restarts the dataloader at every epoch end and sleeps
# 2 s there (`_InfiniteDataloaderIterator`; 9 iterations of this config on
# the tests' 4-sample train split: 2 sleeps, 4 s of a 46 s run on the
# shared cores; none with InfiniteSampler).  The test loop runs one finite
# pass (no restart, no sleep): DefaultSampler is what it needs there.
train_dataloader = dict(
    batch_size=1, num_workers=0, persistent_workers=False,
    sampler=dict(_delete_=True, type='mmengine.InfiniteSampler', shuffle=True),
    dataset=dict(data_root=data_root,
                 ann_file=train_ann_file,
                 pipeline=train_pipeline))
test_dataloader = dict(
    batch_size=1, num_workers=0, persistent_workers=False,
    sampler=dict(_delete_=True, type='mmengine.DefaultSampler', shuffle=False),
    dataset=dict(data_root=data_root,
                 ann_file=val_ann_file,
                 pipeline=test_pipeline))
test_evaluator = [
    dict(type='iabev.NuScenesDetectionMetric', _scope_='iabev',
         ann_file=val_ann_file, data_root=data_root,
         classes=class_names),
    dict(type='iabev.DepthMetric', _scope_='iabev'),
]
# No validation while training (the loop would run it after the last
# iteration); `iabev test` evaluates.
val_dataloader = None
val_evaluator = None
val_cfg = None

model = dict(
    img_backbone=dict(depth=18, base_channels=img_base_channels),
    img_neck=dict(in_channels=[img_base_channels * 2 ** i for i in range(4)],
                  out_channels=[neck_channels] * 4),
    depth_net=dict(in_channels=neck_channels * 4, mid_channels=16,
                   context_channels=context_channels,
                   depth_bins=depth_bins),
    view_transformer=dict(bev=bev_grid, depth_bins=depth_bins),
    bev_encoder=dict(
        trunk=dict(in_channels=bev_channels, base_channels=bev_channels),
        neck=dict(in_channels=[bev_channels, bev_channels, bev_channels * 2,
                               bev_channels * 4],
                  out_channels=[bev_neck_channels] * 4)),
    bbox_head=dict(in_channels=bev_neck_channels * 4, share_conv_channel=8,
                   separate_head=dict(head_conv=8),
                   bbox_coder=dict(bev=bev_grid)),
    depth_loss=dict(depth_bins=depth_bins),
)

max_iters = 4
optim_wrapper = dict(optimizer=dict(lr=2e-3, weight_decay=1e-4))
# Defined on the full 4 iterations, so that a run cut short by
# `--cfg-options train_cfg.max_iters=2` and resumed follows the same schedule.
param_scheduler = [
    dict(type='mmengine.LinearLR', start_factor=0.5, by_epoch=False,
         begin=0, end=max_iters),
]
train_cfg = dict(type='mmengine.IterBasedTrainLoop', max_iters=max_iters,
                 val_interval=max_iters)
default_hooks = dict(logger=dict(interval=1),
                     checkpoint=dict(by_epoch=False, interval=max_iters))
log_processor = dict(by_epoch=False, window_size=1)
randomness = dict(seed=0, deterministic=False)
