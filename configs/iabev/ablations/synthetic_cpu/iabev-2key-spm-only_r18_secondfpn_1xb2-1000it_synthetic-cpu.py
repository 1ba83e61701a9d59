# Table 3 on the demo world, row 2: SPM only (no stereo).
_base_ = ['../../iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(stereo=None, img_neck=dict(return_stereo_feat=False))
