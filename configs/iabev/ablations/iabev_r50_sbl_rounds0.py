# Table 5: SBL with 0 round(s) (0 = no stereo; the paper's default is 2).
_base_ = ['./iabev_r50_sbl_only.py']
model = dict(stereo=dict(rounds=0, num_hypotheses=[]))   # one count per round
