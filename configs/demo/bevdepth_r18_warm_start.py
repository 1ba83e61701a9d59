# The demo's warm start (`iabev demo`): the CPU BEVDepth config trained from
# scratch on the pre-training world at twice its learning rate, which learns
# more in the demo's short warm start (chosen on the pre-training world's
# val split, never the demo world's: benchmarks/results/demo_schedule_search.json,
# README "The demo").  Iterations and schedule (linear warm-up, cosine decay)
# are set by `iabev demo` (iabev_plugin/apis/demo.py).  The two arms
# fine-tune from it with their own configs (lr 2e-3), the same for both.
_base_ = ['../bevdepth/bevdepth_r18_2key_synthetic_cpu.py']

warm_start_lr = 4e-3
optim_wrapper = dict(optimizer=dict(lr=warm_start_lr))
