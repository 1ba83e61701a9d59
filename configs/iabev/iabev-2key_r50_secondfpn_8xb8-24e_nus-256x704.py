# IA-BEV R50, 2 key frames, 256x704, nuScenes, the paper's ablation setup
# (24 epochs, no CBGS, no EMA): Table 3, row 4, SPM + SBL (0.367 mAP /
# 0.461 NDS).  The BEVDepth baseline with only the depth components and
# losses swapped.  The main-results setup (Table 1):
# iabev-2key_r50_secondfpn_8xb8-cbgs-ema-20e_nus-256x704.py.
_base_ = ['../bevdepth/bevdepth-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']

import runpy  # noqa: E402  (the IA-BEV delta, below)

# The BEVDepth model with the IA-BEV delta (../_base_/models/iabev.py: SPM
# around the parent's DepthNet, the InstanceParser, SBL with 2 rounds of 12
# and 20 hypotheses, the instance depth losses, stride-4 stereo features).
__iabev = runpy.run_path('{{ fileDirname }}/../_base_/models/iabev.py')
stereo_channels = 64
model = __iabev['iabev_model'](_base_, stereo_channels=stereo_channels)
