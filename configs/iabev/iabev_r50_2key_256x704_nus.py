# IA-BEV R50, 2 key frames, 256x704, nuScenes, the paper's ablation setup
# ALIAS (old name, kept for one release): the config is iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']
