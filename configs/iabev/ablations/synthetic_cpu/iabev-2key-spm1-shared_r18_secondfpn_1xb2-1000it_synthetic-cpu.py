# Table 4 on the demo world, #1: the shared depth decoder only (= the
# baseline's DepthNet; with no stereo and no instance losses the model is
# BEVDepth: same parameters, same depth).
_base_ = ['./iabev-2key-spm-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(depth_net=dict(decoder_mode='shared'), instance_depth_loss=None)
