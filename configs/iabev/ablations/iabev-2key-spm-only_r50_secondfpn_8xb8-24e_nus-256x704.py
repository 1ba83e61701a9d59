# Table 3, row 2: SPM only (no stereo).
_base_ = ['../iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(stereo=None, img_neck=dict(return_stereo_feat=False))
