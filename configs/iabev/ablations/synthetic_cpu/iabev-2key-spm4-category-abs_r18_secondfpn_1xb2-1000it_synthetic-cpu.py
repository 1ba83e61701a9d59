# Table 4 on the demo world, #4: CD + absolute instance depth loss.
_base_ = ['./iabev-2key-spm-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(instance_depth_loss=dict(loss_rel_weight=0.0))
