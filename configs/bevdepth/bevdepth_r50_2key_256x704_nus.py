# The paper's ablation setup (Tables 3-5: 24 epochs, no CBGS, no EMA, no
# ALIAS (old name, kept for one release): the config is bevdepth-2key_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./bevdepth-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']
