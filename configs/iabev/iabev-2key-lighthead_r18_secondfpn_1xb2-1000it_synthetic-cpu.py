# The demo's IA-BEV: the CPU IA-BEV config with the light centre head of
# `../bevdepth/bevdepth-2key-lighthead_r18_secondfpn_1xb2-1600it_synthetic-cpu.py`
# (regression branches without their hidden convolution; why and what it
# measured: there), so that it loads that BEVDepth warm start weight for
# weight.
_base_ = ['./iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']

light_common_heads = dict(reg=(2, 1), height=(1, 1), dim=(3, 1), rot=(2, 1),
                          vel=(2, 1))
model = dict(bbox_head=dict(common_heads=light_common_heads))
