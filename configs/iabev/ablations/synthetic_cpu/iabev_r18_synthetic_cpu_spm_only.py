# Table 3 on the demo world, row 2: SPM only (no stereo).
_base_ = ['../../iabev_r18_2key_synthetic_cpu.py']
model = dict(stereo=None, img_neck=dict(return_stereo_feat=False))
