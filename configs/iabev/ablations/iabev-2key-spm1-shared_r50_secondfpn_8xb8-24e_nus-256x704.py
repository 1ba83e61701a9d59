# Table 4, #1: the shared depth decoder only (= the baseline's DepthNet).
_base_ = ['./iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(depth_net=dict(decoder_mode='shared'), instance_depth_loss=None)
