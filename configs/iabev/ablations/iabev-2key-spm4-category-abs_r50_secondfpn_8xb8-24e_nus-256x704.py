# Table 4, #4: CD + absolute instance depth loss.
_base_ = ['./iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(instance_depth_loss=dict(loss_rel_weight=0.0))
