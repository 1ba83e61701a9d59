# Table 5 on the demo world: SBL with 3 rounds (12, 20, 20 hypotheses).
# ALIAS (old name, kept for one release): the config is iabev-2key-sbl-rounds3_r18_secondfpn_1xb2-1000it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./iabev-2key-sbl-rounds3_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
