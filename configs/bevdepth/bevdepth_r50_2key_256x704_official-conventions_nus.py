# BEVDepth R50 2key 256x704 with BEVDepth's own geometry conventions, to run
# ALIAS (old name, kept for one release): the config is bevdepth-2key-official-conventions_r50_secondfpn_8xb8-24e_nus-256x704.py;
# see README "Config names".
_base_ = ['./bevdepth-2key-official-conventions_r50_secondfpn_8xb8-24e_nus-256x704.py']
