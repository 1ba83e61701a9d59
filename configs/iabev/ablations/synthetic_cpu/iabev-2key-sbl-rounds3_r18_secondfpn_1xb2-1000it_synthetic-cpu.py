# Table 5 on the demo world: SBL with 3 rounds (12, 20, 20 hypotheses).
_base_ = ['./iabev-2key-sbl-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(stereo=dict(rounds=3, num_hypotheses=[12, 20, 20]))   # one count per round
