# Table 5 on the demo world: SBL with 0 rounds.  The stereo module is built
# ALIAS (old name, kept for one release): the config is iabev-2key-sbl-rounds0_r18_secondfpn_1xb2-1000it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./iabev-2key-sbl-rounds0_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
