# Table 3, row 3: SBL only (the shared DepthNet, no SPM decoders / instance losses).
_base_ = ['../iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(depth_net=dict(decoder_mode='shared'), instance_depth_loss=None)
