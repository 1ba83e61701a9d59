default_scope = 'iabev'
custom_imports = dict(imports=['iabev_plugin'], allow_failed_imports=False)

default_hooks = dict(
    timer=dict(type='mmengine.IterTimerHook'),
    logger=dict(type='mmengine.LoggerHook', interval=50),
    param_scheduler=dict(type='mmengine.ParamSchedulerHook'),
    checkpoint=dict(type='mmengine.CheckpointHook', interval=1, max_keep_ckpts=3),
    sampler_seed=dict(type='mmengine.DistSamplerSeedHook'),
    # off unless `iabev test --show-dir DIR` (mmdet3d's convention)
    visualization=dict(type='iabev.BEVVisualizationHook', draw=False),
)
# the demo's pictures (cameras + BEV, depth) for the visualization hook
visualizer = dict(type='iabev.BEVDetLocalVisualizer',
                  vis_backends=[dict(type='mmengine.LocalVisBackend')])
# Dropout etc. draw per-iteration seeds, so `--resume` reproduces a run.
custom_hooks = [dict(type='iabev.IterationSeedHook'),
                # a NaN / inf loss or gradient skips the step; more than
                # max_skipped_steps such iterations stop the run
                dict(type='iabev.NonFiniteGuardHook', max_skipped_steps=3)]
env_cfg = dict(cudnn_benchmark=False,
               mp_cfg=dict(mp_start_method='fork', opencv_num_threads=0),
               # no backend: it follows the device (nccl with CUDA, gloo
               # without; iabev_plugin/engine/distributed.py)
               dist_cfg=dict())
log_processor = dict(type='mmengine.LogProcessor', window_size=50, by_epoch=True)
log_level = 'INFO'
load_from = None
resume = False
randomness = dict(seed=0)
