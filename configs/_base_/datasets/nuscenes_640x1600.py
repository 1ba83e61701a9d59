# nuScenes at 640x1600 (the paper's test-set resolution): the 256x704 dataset
# config with the image-augmentation size and resize range of BEVDepth's
# 640x1600 config (bev_depth_lss_r50_640x1600_128x128_24e_2key.py:17, the
# 512x1408 range; docs/official_recipe.md discusses it).
_base_ = ['./nuscenes.py']

input_size = (640, 1600)
ida_aug_conf = dict(final_dim=input_size, resize_lim=(0.772, 1.10),
                    bot_pct_lim=(0.0, 0.0), rot_lim=(-5.4, 5.4), rand_flip=True)
bda_aug_conf = dict(rot_lim=(-22.5, 22.5), scale_lim=(0.95, 1.05),
                    flip_dx_ratio=0.5, flip_dy_ratio=0.5)
instances2d = dict(source={{_base_.instances2d_source}},
                   file={{_base_.instances2d_file}},
                   data_root={{_base_.data_root}}, classes={{_base_.class_names}})
train_pipeline = [
    dict(type='iabev.LoadMultiViewImages'),
    dict(type='iabev.LoadLidarPoints', load_dim=5, use_dims=(0, 1, 2, 3, 4)),
    dict(type='iabev.ImageAug3D', **ida_aug_conf),
    dict(type='iabev.BEVAug', **bda_aug_conf),
    dict(type='iabev.PointsToDepthMaps', min_depth=1.0),
    dict(type='iabev.LoadInstances2D', **instances2d),
    dict(type='iabev.PackTemporalInputs'),
]
test_pipeline = [
    dict(type='iabev.LoadMultiViewImages'),
    dict(type='iabev.LoadLidarPoints', load_dim=5, use_dims=(0, 1, 2, 3, 4)),
    dict(type='iabev.ImageAug3D', **ida_aug_conf, test_mode=True),
    dict(type='iabev.BEVAug', **bda_aug_conf, test_mode=True),
    dict(type='iabev.PointsToDepthMaps', min_depth=1.0),
    dict(type='iabev.LoadInstances2D', **instances2d),
    dict(type='iabev.PackTemporalInputs'),
]
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
