# Table 4 on the demo world, #2: parallel decoders that all see every object
# ALIAS (old name, kept for one release): the config is iabev-2key-spm2-parallel_r18_secondfpn_1xb2-1000it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm2-parallel_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
