# Table 4, #3: category-specific decoders (CD), no instance losses.
_base_ = ['./iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(instance_depth_loss=None)
