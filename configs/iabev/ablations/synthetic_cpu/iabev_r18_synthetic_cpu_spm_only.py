# Table 3 on the demo world, row 2: SPM only (no stereo).
# ALIAS (old name, kept for one release): the config is iabev-2key-spm-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
