# IA-BEV ConvNeXt-B, 512x1408, nuScenes, with BEVDepth's official 24-epoch
# ALIAS (old name, kept for one release): the config is iabev-2key_convnext-b_secondfpn_16xb4-24e_nus-512x1408.py;
# see README "Config names".
_base_ = ['./iabev-2key_convnext-b_secondfpn_16xb4-24e_nus-512x1408.py']
