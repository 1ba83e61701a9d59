# Table 5 on the demo world: SBL with 2 rounds (12, 20 hypotheses; the paper's
# default, = SBL only).
_base_ = ['./iabev-2key-sbl-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(stereo=dict(rounds=2))
