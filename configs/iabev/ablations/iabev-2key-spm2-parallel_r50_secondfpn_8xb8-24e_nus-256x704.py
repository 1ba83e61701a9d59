# Table 4, #2: parallel decoders that all see every object (PD), no losses.
_base_ = ['./iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(depth_net=dict(decoder_mode='parallel'), instance_depth_loss=None)
