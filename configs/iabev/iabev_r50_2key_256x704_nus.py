# IA-BEV R50, 2 key frames, 256x704, nuScenes, the paper's ablation setup
# (24 epochs, no CBGS, no EMA): Table 3, row 4, SPM + SBL (0.367 mAP /
# 0.461 NDS).  The BEVDepth baseline with only the depth components and
# losses swapped.  The main-results setup (Table 1):
# iabev_r50_2key_256x704_20e_cbgs_ema_nus.py.
_base_ = ['../bevdepth/bevdepth_r50_2key_256x704_nus.py']

stereo_channels = 64
model = dict(
    type='IABEV',
    # stride-4 features for temporal stereo (first backbone stage, projected)
    img_neck=dict(return_stereo_feat=True, stereo_in_index=0,
                  stereo_channels=stereo_channels),
    # Structural Priors Mining: the shared DepthNet + 6 category decoders
    depth_net=dict(_delete_=True, type='StructuralPriorsDepthNet',
                   depth_net={{_base_.model.depth_net}},
                   num_groups=6, decoder_mode='category',
                   use_box_embedding=True),
    instance_parser=dict(type='InstanceParser', stride={{_base_.feat_stride}},
                         score_thr=0.3),
    # Self-Boosting Learning: 2 rounds, 12 then 20 hypotheses (paper)
    stereo=dict(type='SelfBoostingStereo', in_channels=stereo_channels,
                depth_bins={{_base_.depth_bins}}, rounds=2,
                num_hypotheses=[12, 20, 20], sigma_thr=1.0),
    # lambda_3 = 0.5, lambda_4 = 2.0 (detection 1.0, depth CE 3.0 in the base)
    instance_depth_loss=dict(type='InstanceDepthLoss',
                             depth_bins={{_base_.depth_bins}},
                             loss_abs_weight=0.5, loss_rel_weight=2.0),
)
