# Small IA-BEV for a 2-core CPU on the synthetic world (the demo): the CPU
# ALIAS (old name, kept for one release): the config is iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
