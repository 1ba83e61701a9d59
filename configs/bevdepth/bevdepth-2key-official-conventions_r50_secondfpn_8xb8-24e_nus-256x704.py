# BEVDepth R50 2key 256x704 with BEVDepth's own geometry conventions, to run
# official BEVDepth checkpoints once converted (official numbers: 0.3304 mAP /
# 0.4355 NDS for bev_depth_lss_r50_256x704_128x128_24e_2key, docstring of that
# file).  A model trained from scratch is consistent with either convention;
# this config only matters for weights trained by the official code.  The
# differences, each with its official file and line: docs/official_recipe.md
# ("Geometry conventions").
#   iabev test configs/bevdepth/bevdepth-2key-official-conventions_r50_secondfpn_8xb8-24e_nus-256x704.py CONVERTED.pth
_base_ = ['./bevdepth-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']

model = dict(
    # BEVDepth feeds BGR: PIL's RGB through mmcv.imnormalize(to_rgb=True)
    data_preprocessor=dict(bgr_to_rgb=False),
    # depth at bin lower edges, linspace pixels, its ida convention, truncation
    view_transformer=dict(conventions='bevdepth_official'),
    # its DepthNet builds every sweep's camera descriptor from the key frame
    camera_params_frame='key',
)
# the key frame's ego frame instead of the LiDAR frame (before any
# augmentation); predictions go back through the sample's bev2lidar
ego_frame = dict(type='iabev.BEVDepthEgoFrame')
pack = dict(type='iabev.PackTemporalInputs',
            meta_keys=('sample_idx', 'token', 'scene_token', 'scene_name',
                       'timestamp', 'prev_is_self', 'cam_names', 'img_paths',
                       'lidar_path', 'lidar2ego', 'ego2global', 'lidar2global',
                       'ori_shape', 'img_aug_params', 'bev2lidar'))
train_pipeline = (_base_.train_pipeline[:2] + [ego_frame]
                  + _base_.train_pipeline[2:-1] + [pack])
test_pipeline = (_base_.test_pipeline[:2] + [ego_frame]
                 + _base_.test_pipeline[2:-1] + [pack])
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
