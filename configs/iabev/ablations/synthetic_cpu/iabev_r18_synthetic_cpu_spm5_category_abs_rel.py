# Table 4 on the demo world, #5: CD + absolute + relative instance depth losses
# ALIAS (old name, kept for one release): the config is iabev-2key-spm5-category-abs-rel_r18_secondfpn_1xb2-1000it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm5-category-abs-rel_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
