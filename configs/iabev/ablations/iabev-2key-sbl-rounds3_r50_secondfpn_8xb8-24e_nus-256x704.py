# Table 5: SBL with 3 round(s) (0 = no stereo; the paper's default is 2).
_base_ = ['./iabev-2key-sbl-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(stereo=dict(rounds=3, num_hypotheses=[12, 20, 20]))   # one count per round
