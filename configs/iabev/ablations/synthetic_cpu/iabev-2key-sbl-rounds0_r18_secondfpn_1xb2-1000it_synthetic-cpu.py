# Table 5 on the demo world: SBL with 0 rounds.  The stereo module is built
# but matches nothing (no matcher; its stereo logits are zero), so with the
# default 'product' fusion the depth is the mono depth: the baseline without
# stereo matching (the paper: '0 rounds stands for the baseline method').
_base_ = ['./iabev-2key-sbl-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
model = dict(stereo=dict(rounds=0, num_hypotheses=[]))   # one count per round
