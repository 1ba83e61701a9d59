# IA-BEV ConvNeXt-B, 640x1600, nuScenes, with BEVDepth's official 24-epoch
# ALIAS (old name, kept for one release): the config is iabev-2key_convnext-b_secondfpn_32xb2-24e_nus-640x1600.py;
# see README "Config names".
_base_ = ['./iabev-2key_convnext-b_secondfpn_32xb2-24e_nus-640x1600.py']
