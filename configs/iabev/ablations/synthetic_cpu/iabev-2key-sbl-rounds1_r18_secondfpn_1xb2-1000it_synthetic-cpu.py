# Table 5 on the demo world: SBL with 1 round (12 hypotheses).
_base_ = ['./iabev-2key-sbl-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(stereo=dict(rounds=1, num_hypotheses=[12]))   # one count per round
