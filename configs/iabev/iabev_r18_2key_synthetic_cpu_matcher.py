# The IA-BEV CPU config with the stereo-matcher levers of issue 20 on
# ALIAS (old name, kept for one release): the config is iabev-2key-matcher_r18_secondfpn_1xb2-1000it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./iabev-2key-matcher_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
