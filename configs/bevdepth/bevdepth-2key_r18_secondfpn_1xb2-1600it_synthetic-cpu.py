# Small BEVDepth for a 2-core CPU on the synthetic world (the demo's baseline):
# ResNet-18 at half width (no pretrained weights, trained from scratch),
# 128x352 input, 56 depth bins of 1 m, 64x64 BEV of 1.6 m cells.
# Everything else (pipeline, head, losses) is the baseline's.
_base_ = [
    '../_base_/datasets/synthetic_nus.py',
    '../_base_/models/bevdepth_r50.py',
    '../_base_/schedules/adamw_24e.py',
    '../_base_/default_runtime.py',
]

data_root = 'data/synthetic_demo/'
input_size = (128, 352)
bev_grid = dict(x=[-51.2, 51.2, 1.6], y=[-51.2, 51.2, 1.6], z=[-5.0, 3.0, 8.0])
depth_bins = [2.0, 58.0, 1.0]
context_channels = 32
bev_channels = context_channels * 2

# The world is rendered at the input size: augment around scale 1.
ida_aug_conf = dict(final_dim=input_size, resize_lim=(0.94, 1.1),
                    bot_pct_lim=(0.0, 0.0), rot_lim=(-5.4, 5.4), rand_flip=True)
# The base pipelines with this ImageAug3D and without LoadInstances2D:
# BEVDepth uses no 2D instances (IA-BEV's configs add them).
train_pipeline = [dict(t, **ida_aug_conf) if t.type == 'iabev.ImageAug3D' else t
                  for t in _base_.train_pipeline
                  if t.type != 'iabev.LoadInstances2D']
test_pipeline = [dict(t, **ida_aug_conf) if t.type == 'iabev.ImageAug3D' else t
                 for t in _base_.test_pipeline
                 if t.type != 'iabev.LoadInstances2D']
# Data in the main process: on 2 cores a loader worker competes with the
# training threads (0.41 vs 0.47 s per iteration measured; the cached
# instances make the pipeline cheap).  InfiniteSampler: with DefaultSampler
# an iteration-based loop restarts the dataloader at every epoch end and
# mmengine (0.10.x, `_InfiniteDataloaderIterator`) sleeps 2 s there, which
# on a small world is most of the data time (3 iterations per epoch: ~0.77 s
# per iteration).
train_dataloader = dict(
    batch_size=2, num_workers=0, persistent_workers=False,
    sampler=dict(_delete_=True, type='mmengine.InfiniteSampler', shuffle=True),
    dataset=dict(data_root=data_root, pipeline=train_pipeline))
val_dataloader = dict(
    batch_size=2, num_workers=1, persistent_workers=True,
    dataset=dict(data_root=data_root, pipeline=test_pipeline))
test_dataloader = val_dataloader
val_evaluator = [
    dict(type='iabev.NuScenesDetectionMetric', _scope_='iabev',
         ann_file=data_root + 'nuscenes_infos_val.pkl', data_root=data_root,
         classes={{_base_.class_names}}),
    dict(type='iabev.DepthMetric', _scope_='iabev', constant_baseline=True),
]
test_evaluator = val_evaluator

model = dict(
    channels_last=True,          # faster oneDNN convolutions on CPU
    img_backbone=dict(depth=18, base_channels=32),
    img_neck=dict(in_channels=[32, 64, 128, 256], out_channels=[32, 32, 32, 32]),
    depth_net=dict(in_channels=128, mid_channels=64,
                   context_channels=context_channels,
                   depth_bins=depth_bins),
    view_transformer=dict(bev=bev_grid, depth_bins=depth_bins),
    bev_encoder=dict(
        trunk=dict(in_channels=bev_channels, base_channels=bev_channels),
        neck=dict(in_channels=[bev_channels, bev_channels, bev_channels * 2,
                               bev_channels * 4],
                  out_channels=[32, 32, 32, 32])),
    bbox_head=dict(in_channels=128, share_conv_channel=32,
                   separate_head=dict(head_conv=32),
                   bbox_coder=dict(bev=bev_grid)),
    depth_loss=dict(depth_bins=depth_bins),
)

# 1600 iterations of batch 2 (20 epochs of the 160 train key frames): the
# budget of a 15-minute demo.  Measured on synthetic val (seed 0): mAP 0.053
# at 600 iterations, 0.120 at 1000, 0.155 at 1600; fewer, larger batches
# (4 x 500: 0.081) and batch 1 (1 x 2000: 0.025) were worse.
max_iters = 1600
# Precision from the hardware (dtype='auto'): bfloat16 autocast on CPUs with
# AMX / AVX512-BF16 (about 2x faster steps; parameters, optimizer state and
# the depth losses stay float32), float32 on CPUs that would emulate bfloat16
# (10x slower there).
# The fused AdamW kernel: about 2.5x faster than the per-parameter loop on CPU.
optim_wrapper = dict(type='iabev.AutocastOptimWrapper', dtype='auto',
                     optimizer=dict(lr=2e-3, weight_decay=1e-4, fused=True))
param_scheduler = [
    dict(type='mmengine.LinearLR', start_factor=0.1, by_epoch=False, begin=0, end=50),
    dict(type='mmengine.CosineAnnealingLR', by_epoch=False, begin=50, end=max_iters,
         eta_min=1e-5),
]
train_cfg = dict(_delete_=True, type='mmengine.IterBasedTrainLoop', max_iters=max_iters,
                 val_interval=max_iters)
default_hooks = dict(logger=dict(interval=20),
                     checkpoint=dict(by_epoch=False, interval=max_iters))
log_processor = dict(by_epoch=False, window_size=20)
# Threads from the free cores, chosen once at the start of training: with one
# other busy process on 2 cores a step took 2.1 s at 2 threads and 0.51 s at 1
# (benchmarks/bench_busy_machine.py); idle, the choice is 2 as before.
custom_hooks = _base_.custom_hooks + [dict(type='iabev.CPUThreadsHook')]
