# nuScenes, two key frames (T, T-1), 6 cameras, BEVDepth's 256x704 input and
# augmentations.  Model configs inherit this with `_base_` and may override the
# variables below (e.g. `data_root`, `instances2d_source`).
#
# Data preparation:
#   iabev create-data nuscenes --root data/nuscenes --out data/nuscenes
#       -> data/nuscenes/nuscenes_infos_{train,val}.pkl
#   iabev convert-instances SEGMENTOR_RESULTS.json --images COCO_IMAGES.json
#       -> data/nuscenes/instances2d/segmentor.json (the paper's 2D instances)
dataset_type = 'iabev.NuScenesTemporalDataset'
data_root = 'data/nuscenes/'
train_ann_file = 'nuscenes_infos_train.pkl'
val_ann_file = 'nuscenes_infos_val.pkl'

class_names = [
    'car', 'truck', 'construction_vehicle', 'bus', 'trailer', 'barrier',
    'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone'
]
metainfo = dict(classes=class_names)
cameras = [
    'CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_FRONT_LEFT', 'CAM_BACK',
    'CAM_BACK_LEFT', 'CAM_BACK_RIGHT'
]
num_cams = len(cameras)
input_size = (256, 704)           # (H, W) of the network input

# 2D instances for the InstanceParser: 'segmentor' (an off-the-shelf instance
# segmentor's output, as in the paper) or 'gt_projection' (projected GT boxes;
# an oracle, so only meant for training / analysis, not for reported results).
instances2d_source = 'segmentor'
instances2d_file = 'instances2d/segmentor.json'

# BEVDepth's augmentation (ida_aug_conf / bda_aug_conf) for 1600x900 images.
ida_aug_conf = dict(
    final_dim=input_size,
    resize_lim=(0.386, 0.55),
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

train_dataset = dict(
    type=dataset_type,
    data_root=data_root,
    ann_file=train_ann_file,
    cameras=cameras,
    metainfo=metainfo,
    pipeline=train_pipeline,
    use_valid_flag=True,
    filter_empty_gt=True,
    test_mode=False)
# The paper's main results train with CBGS (its ablations without):
# `train_dataloader = dict(dataset={{_base_.cbgs_train_dataset}})`.
cbgs_train_dataset = dict(type='iabev.CBGSDataset', dataset=train_dataset,
                          seed=0)
val_dataset = dict(
    type=dataset_type,
    data_root=data_root,
    ann_file=val_ann_file,
    cameras=cameras,
    metainfo=metainfo,
    pipeline=test_pipeline,
    test_mode=True)

train_dataloader = dict(
    batch_size=8,
    num_workers=4,
    persistent_workers=True,
    sampler=dict(type='mmengine.DefaultSampler', shuffle=True),
    collate_fn=dict(type='mmengine.pseudo_collate'),
    dataset=train_dataset)
val_dataloader = dict(
    batch_size=1,
    num_workers=4,
    persistent_workers=True,
    drop_last=False,
    sampler=dict(type='mmengine.DefaultSampler', shuffle=False),
    collate_fn=dict(type='mmengine.pseudo_collate'),
    dataset=val_dataset)
test_dataloader = val_dataloader

val_evaluator = [
    dict(type='iabev.NuScenesDetectionMetric', _scope_='iabev',
         ann_file=data_root + val_ann_file,
         data_root=data_root,
         classes=class_names),
    dict(type='iabev.DepthMetric', _scope_='iabev'),
]
test_evaluator = val_evaluator
