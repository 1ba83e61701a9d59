# Table 4 on the demo world, #3: category-specific decoders (CD), no instance
# losses.
_base_ = ['./iabev-2key-spm-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(instance_depth_loss=None)
