# Small IA-BEV for a 2-core CPU on the synthetic world (the demo): the CPU
# BEVDepth config with only the depth components and losses swapped, and a
# shorter schedule.
_base_ = ['../bevdepth/bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py']

# 1000 iterations: an IA-BEV step (stereo, instance parsing, SPM decoders,
# 2D instance loading) costs ~0.58 s against BEVDepth's ~0.35 s on 2 cores,
# so IA-BEV's 1000 take about the wall-clock time of BEVDepth's 1600 and
# `make demo` stays under 15 minutes.
max_iters = 1000
param_scheduler = [
    dict(type='mmengine.LinearLR', start_factor=0.1, by_epoch=False, begin=0, end=50),
    dict(type='mmengine.CosineAnnealingLR', by_epoch=False, begin=50, end=max_iters,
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
# The IA-BEV delta (../_base_/models/iabev.py) at the CPU widths.
import runpy  # noqa: E402

__iabev = runpy.run_path('{{ fileDirname }}/../_base_/models/iabev.py')
model = __iabev['iabev_model'](
    _base_, stereo_channels=stereo_channels,
    stereo=dict(num_groups=4, conv_channels=[8, 8]))
