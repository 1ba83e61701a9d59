# TINY IA-BEV for the end-to-end tests (tests/models/detectors/test_iabev.py):
# the tiny BEVDepth test config with the IA-BEV delta swapped in exactly
# as configs/iabev/iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py swaps it into the R50
# baseline (configs/_base_/models/iabev.py), at tiny widths.  Not a model to train.
#
# Data: as the parent, from IABEV_TINY_DATA_ROOT / IABEV_TINY_INFO_ROOT
# (see configs/tests/bevdepth_tiny_synthetic.py).
_base_ = ['./bevdepth_tiny_synthetic.py']

stereo_channels = 8        # stride-4 stereo features (the R50 config: 64)
stereo_groups = 4          # group-wise correlation groups (R50: 8)
stereo_conv_channels = [4, 4]   # sparse matcher widths (R50: 16, 16)
# The IA-BEV delta (../_base_/models/iabev.py) at tiny widths.
import runpy  # noqa: E402

__iabev = runpy.run_path('{{ fileDirname }}/../_base_/models/iabev.py')
model = __iabev['iabev_model'](
    _base_, stereo_channels=stereo_channels,
    stereo=dict(num_groups=stereo_groups, conv_channels=stereo_conv_channels))
