# Table 4 on the demo world, #5: CD + absolute + relative instance depth losses
# (= SPM only).
_base_ = ['./iabev-2key-spm-only_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']
