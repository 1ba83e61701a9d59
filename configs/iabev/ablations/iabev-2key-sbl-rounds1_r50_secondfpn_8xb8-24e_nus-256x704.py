# Table 5: SBL with 1 round(s) (0 = no stereo; the paper's default is 2).
_base_ = ['./iabev-2key-sbl-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
model = dict(stereo=dict(rounds=1, num_hypotheses=[12]))   # one count per round
