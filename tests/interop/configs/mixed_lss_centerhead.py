# An mmdet3d config (default scope 'mmdet3d') that takes IA-BEV's four
# components from the plugin, with unscoped children inside them, for a small
# mmdet3d-side LSS detector (tests/interop/test_mmdet3d.py registers
# `InteropLSSDetector` in mmdet3d's MODELS).  Its box head is mmdet3d's own
# CenterHead with the six nuScenes tasks, heads and losses of mmdet3d's
# CenterPoint base, shrunk for the CPU: 16 channels, a 32 x 32 head grid of
# 3.2 m cells (voxel 0.8 m x out_size_factor 4) that our LSS grid matches.
_base_ = ['mmdet3d::_base_/models/centerpoint_pillar02_second_secfpn_nus.py']
default_scope = 'mmdet3d'
custom_imports = dict(imports=['iabev_plugin'], allow_failed_imports=False)

depth_bins = [2.0, 58.0, 4.0]            # 14 bins
voxel_size = [0.8, 0.8, 8]
point_cloud_range = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
bev = dict(x=[-51.2, 51.2, 3.2], y=[-51.2, 51.2, 3.2], z=[-5.0, 3.0, 8.0])
feat_channels, context_channels, head_channels = 16, 8, 16

model = dict(
    _delete_=True,                       # the LiDAR CenterPoint goes
    type='InteropLSSDetector',
    img_channels=feat_channels,
    bev_channels=head_channels,
    # IA-BEV's four components, children unscoped
    instance_parser=dict(type='iabev.InstanceParser', stride=16, score_thr=0.3),
    depth_net=dict(
        type='iabev.StructuralPriorsDepthNet',
        depth_net=dict(type='DepthNet', in_channels=feat_channels,
                       mid_channels=16, context_channels=context_channels,
                       depth_channels=14),
        num_groups=6, decoder_mode='category'),
    stereo=dict(type='iabev.SelfBoostingStereo', in_channels=8,
                depth_bins=depth_bins, rounds=2, num_hypotheses=[6, 10],
                sigma_thr=1.0, num_groups=4, conv_channels=[4]),
    instance_depth_loss=dict(type='iabev.InstanceDepthLoss',
                             depth_bins=depth_bins),
    view_transformer=dict(type='iabev.LSSViewTransformer', bev=bev,
                          depth_bins=depth_bins, feat_stride=16),
    # mmdet3d's CenterHead (default scope), configured from the base
    bbox_head=dict(
        type='CenterHead',
        in_channels=head_channels,
        tasks={{_base_.model.pts_bbox_head.tasks}},
        common_heads={{_base_.model.pts_bbox_head.common_heads}},
        share_conv_channel=head_channels,
        bbox_coder=dict(type='CenterPointBBoxCoder',
                        pc_range=point_cloud_range[:2],
                        post_center_range=[-61.2, -61.2, -10.0, 61.2, 61.2,
                                           10.0],
                        max_num=100, score_threshold=0.0, out_size_factor=4,
                        voxel_size=voxel_size[:2], code_size=9),
        separate_head=dict(type='SeparateHead', init_bias=-2.19,
                           final_kernel=3, head_conv=head_channels),
        loss_cls={{_base_.model.pts_bbox_head.loss_cls}},
        loss_bbox={{_base_.model.pts_bbox_head.loss_bbox}},
        norm_bbox=True),
    train_cfg=dict(pts=dict(grid_size=[128, 128, 1], voxel_size=voxel_size,
                            point_cloud_range=point_cloud_range,
                            out_size_factor=4, dense_reg=1,
                            gaussian_overlap=0.1, max_objs=100, min_radius=2,
                            code_weights={{_base_.model.train_cfg.pts.code_weights}})),
    test_cfg=dict(pts=dict(post_center_limit_range=[-61.2, -61.2, -10.0, 61.2,
                                                    61.2, 10.0],
                           max_per_img=100, max_pool_nms=False,
                           min_radius={{_base_.model.test_cfg.pts.min_radius}},
                           score_threshold=0.0, pc_range=point_cloud_range[:2],
                           out_size_factor=4, voxel_size=voxel_size[:2],
                           nms_type='circle', pre_max_size=1000,
                           post_max_size=20, nms_thr=0.2)),
)
