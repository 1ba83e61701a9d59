# Table 4, #5: CD + absolute + relative instance depth losses (= SPM only).
# ALIAS (old name, kept for one release): the config is iabev-2key-spm5-category-abs-rel_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm5-category-abs-rel_r50_secondfpn_8xb8-24e_nus-256x704.py']
