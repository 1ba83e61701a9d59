# The demo's BEVDepth: the CPU BEVDepth config with a light centre head.
# Every regression branch of the six task heads (reg, height, dim, rot, vel)
# is its final 3x3 convolution alone, without the hidden 32-channel 3x3
# convolution; the heatmap branches keep theirs.  Why: in the demo's short
# schedules the full head's 36 hidden convolutions (72 % of its 391 k
# parameters) are slow to learn and cost a quarter of the step.  Measured on
# the pre-training world (seed 23; chosen there, not on the demo world's
# val), 600 iterations from scratch, float32, 2 threads, AVX2:
# mAP 0.048 / NDS 0.139 against 0.014 / 0.116 with the full head, in 503
# against 593 s (benchmarks/results/demo_schedule_search_lighthead.json).
# The full head (BEVDepth's, the fidelity protocol's) stays one switch away:
# `iabev demo --head full`.
_base_ = ['./bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py']

light_common_heads = dict(reg=(2, 1), height=(1, 1), dim=(3, 1), rot=(2, 1),
                          vel=(2, 1))
model = dict(bbox_head=dict(common_heads=light_common_heads))
