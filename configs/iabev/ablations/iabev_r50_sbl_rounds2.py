# Table 5: SBL with 2 round(s) (0 = no stereo; the paper's default is 2).
# ALIAS (old name, kept for one release): the config is iabev-2key-sbl-rounds2_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key-sbl-rounds2_r50_secondfpn_8xb8-24e_nus-256x704.py']
