# Table 4, #3: category-specific decoders (CD), no instance losses.
# ALIAS (old name, kept for one release): the config is iabev-2key-spm3-category_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm3-category_r50_secondfpn_8xb8-24e_nus-256x704.py']
