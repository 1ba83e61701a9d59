# Table 5: SBL with 1 round(s) (0 = no stereo; the paper's default is 2).
_base_ = ['./iabev_r50_sbl_only.py']
model = dict(stereo=dict(rounds=1, num_hypotheses=[12]))   # one count per round
