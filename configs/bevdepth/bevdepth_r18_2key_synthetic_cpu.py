# Small BEVDepth for a 2-core CPU on the synthetic world (the demo's baseline):
# ALIAS (old name, kept for one release): the config is bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py;
# see README "Config names".
_base_ = ['./bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py']
