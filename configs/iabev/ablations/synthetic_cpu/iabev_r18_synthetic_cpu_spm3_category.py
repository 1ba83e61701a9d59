# Table 4 on the demo world, #3: category-specific decoders (CD), no instance
# ALIAS (old name, kept for one release): the config is iabev-2key-spm3-category_r18_secondfpn_1xb2-1000it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm3-category_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
