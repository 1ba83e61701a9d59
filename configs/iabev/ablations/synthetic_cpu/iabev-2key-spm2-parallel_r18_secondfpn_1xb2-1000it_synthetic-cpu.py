# Table 4 on the demo world, #2: parallel decoders that all see every object
# (PD), no instance losses.
_base_ = ['./iabev-2key-spm-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(depth_net=dict(decoder_mode='parallel'), instance_depth_loss=None)
