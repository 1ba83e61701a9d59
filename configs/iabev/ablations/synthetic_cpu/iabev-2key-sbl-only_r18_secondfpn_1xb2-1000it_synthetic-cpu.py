# Table 3 on the demo world, row 3: SBL only (the shared DepthNet, no SPM
# decoders / instance losses).
_base_ = ['../../iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(depth_net=dict(decoder_mode='shared'), instance_depth_loss=None)
