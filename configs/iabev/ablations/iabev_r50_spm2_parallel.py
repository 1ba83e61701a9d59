# Table 4, #2: parallel decoders that all see every object (PD), no losses.
# ALIAS (old name, kept for one release): the config is iabev-2key-spm2-parallel_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm2-parallel_r50_secondfpn_8xb8-24e_nus-256x704.py']
