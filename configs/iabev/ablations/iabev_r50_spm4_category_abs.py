# Table 4, #4: CD + absolute instance depth loss.
# ALIAS (old name, kept for one release): the config is iabev-2key-spm4-category-abs_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm4-category-abs_r50_secondfpn_8xb8-24e_nus-256x704.py']
