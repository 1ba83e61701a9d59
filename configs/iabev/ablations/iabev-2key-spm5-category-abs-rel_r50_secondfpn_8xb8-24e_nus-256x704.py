# Table 4, #5: CD + absolute + relative instance depth losses (= SPM only).
_base_ = ['./iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704.py']
