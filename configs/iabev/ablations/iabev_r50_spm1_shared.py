# Table 4, #1: the shared depth decoder only (= the baseline's DepthNet).
# ALIAS (old name, kept for one release): the config is iabev-2key-spm1-shared_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm1-shared_r50_secondfpn_8xb8-24e_nus-256x704.py']
