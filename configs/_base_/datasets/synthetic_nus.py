# The synthetic nuScenes world rendered by `iabev make-synthetic` (CI, demo,
# tutorials): same pipeline as real nuScenes, but the images are rendered at
# the network input size (256x704), so the resize range is BEVDepth's relative
# to its test-time resize (0.386 / 0.44, 0.55 / 0.44) and test time needs no
# resize.  The world ships a simulated segmentor output, used by default.
#
#   iabev make-synthetic --out data/synthetic
#   iabev create-data nuscenes --root data/synthetic --out data/synthetic
_base_ = ['./nuscenes.py']

data_root = 'data/synthetic/'
input_size = (256, 704)
instances2d_source = 'segmentor'
instances2d_file = 'instances2d/segmentor.json'
class_names = [
    'car', 'truck', 'construction_vehicle', 'bus', 'trailer', 'barrier',
    'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone'
]

ida_aug_conf = dict(
    final_dim=input_size,
    resize_lim=(0.386 / 0.44, 0.55 / 0.44),
    bot_pct_lim=(0.0, 0.0),
    rot_lim=(-5.4, 5.4),
    rand_flip=True)
bda_aug_conf = dict(
    rot_lim=(-22.5, 22.5),
    scale_lim=(0.95, 1.05),
    flip_dx_ratio=0.5,
    flip_dy_ratio=0.5)

train_pipeline = [
    dict(type='iabev.LoadMultiViewImages'),
    dict(type='iabev.LoadLidarPoints', load_dim=5, use_dims=(0, 1, 2, 3, 4)),
    dict(type='iabev.ImageAug3D', **ida_aug_conf),
    dict(type='iabev.BEVAug', **bda_aug_conf),
    dict(type='iabev.PointsToDepthMaps', min_depth=1.0),
    dict(type='iabev.LoadInstances2D', source=instances2d_source,
         file=instances2d_file, data_root=data_root, classes=class_names),
    dict(type='iabev.PackTemporalInputs'),
]
test_pipeline = [
    dict(type='iabev.LoadMultiViewImages'),
    dict(type='iabev.LoadLidarPoints', load_dim=5, use_dims=(0, 1, 2, 3, 4)),
    dict(type='iabev.ImageAug3D', **ida_aug_conf, test_mode=True),
    dict(type='iabev.BEVAug', **bda_aug_conf, test_mode=True),
    dict(type='iabev.PointsToDepthMaps', min_depth=1.0),  # for DepthMetric
    dict(type='iabev.LoadInstances2D', source=instances2d_source,
         file=instances2d_file, data_root=data_root, classes=class_names),
    dict(type='iabev.PackTemporalInputs'),
]

train_dataset = dict(data_root=data_root, pipeline=train_pipeline)
cbgs_train_dataset = dict(dataset=dict(data_root=data_root,
                                       pipeline=train_pipeline))
val_dataset = dict(data_root=data_root, pipeline=test_pipeline)
train_dataloader = dict(batch_size=2, num_workers=2,
                        dataset=dict(data_root=data_root,
                                     pipeline=train_pipeline))
val_dataloader = dict(batch_size=1, num_workers=2,
                      dataset=dict(data_root=data_root,
                                   pipeline=test_pipeline))
test_dataloader = val_dataloader
val_evaluator = [
    dict(type='iabev.NuScenesDetectionMetric',
         ann_file=data_root + 'nuscenes_infos_val.pkl', data_root=data_root,
         classes=class_names),
    dict(type='iabev.DepthMetric', constant_baseline=True),
]
test_evaluator = val_evaluator
