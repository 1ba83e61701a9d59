# Table 3, row 2: SPM only (no stereo).
# ALIAS (old name, kept for one release): the config is iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
