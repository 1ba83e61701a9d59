# Table 3, row 3: SBL only (the shared DepthNet, no SPM decoders / instance losses).
# ALIAS (old name, kept for one release): the config is iabev-2key-sbl-only_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./iabev-2key-sbl-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
