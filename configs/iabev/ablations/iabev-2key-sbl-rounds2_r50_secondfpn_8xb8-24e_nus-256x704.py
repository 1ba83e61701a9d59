# Table 5: SBL with 2 round(s) (0 = no stereo; the paper's default is 2).
_base_ = ['./iabev-2key-sbl-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(stereo=dict(rounds=2))
