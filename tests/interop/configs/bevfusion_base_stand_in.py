# Stand-in for mmdetection3d's
# projects/BEVFusion/configs/bevfusion_lidar-cam_voxel0075_second_secfpn_8xb4-cyclic-20e_nus-3d.py
# (projects/ is not in the mmdet3d wheel): its default scope and the camera
# branch's view transform, as BEVFusion configures it for nuScenes, and the
# names the example reads (data root, classes, the pipelines' ImageAug3D and
# Pack3DDetInputs steps).
default_scope = 'mmdet3d'
custom_imports = dict(imports=['projects.BEVFusion.bevfusion'],
                      allow_failed_imports=False)
model = dict(
    type='BEVFusion',
    view_transform=dict(
        type='DepthLSSTransform',
        in_channels=256,
        out_channels=80,
        image_size=[256, 704],
        feature_size=[32, 88],
        xbound=[-54.0, 54.0, 0.3],
        ybound=[-54.0, 54.0, 0.3],
        zbound=[-10.0, 10.0, 20.0],
        dbound=[1.0, 60.0, 0.5],
        downsample=2),
    fusion_layer=dict(type='ConvFuser', in_channels=[80, 256],
                      out_channels=256))
data_root = 'data/nuscenes/'
class_names = ['car', 'truck', 'construction_vehicle', 'bus', 'trailer',
               'barrier', 'motorcycle', 'bicycle', 'pedestrian',
               'traffic_cone']
_pack = dict(type='Pack3DDetInputs', keys=['img', 'points'],
             meta_keys=['cam2img', 'lidar2img', 'img_aug_matrix'])
train_pipeline = [dict(type='LoadAnnotations3D', with_bbox_3d=True),
                  dict(type='ImageAug3D', final_dim=[256, 704]), _pack]
test_pipeline = [dict(type='ImageAug3D', final_dim=[256, 704]), _pack]
train_dataloader = dict(dataset=dict(dataset=dict(pipeline=train_pipeline)))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
