# The paper's main-results setup (Sec. 4.2: "20 epochs using both CBGS and
# ALIAS (old name, kept for one release): the config is bevdepth-2key_convnext-b_secondfpn_16xb4-cbgs-ema-20e_nus-512x1408.py;
# see README "Config names".
_base_ = ['./bevdepth-2key_convnext-b_secondfpn_16xb4-cbgs-ema-20e_nus-512x1408.py']
