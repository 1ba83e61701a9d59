# BEVFusion's camera branch with IA-BEV's depth, no LiDAR: the camera-only
# variant of ./bevfusion_iabev_view_transform.py that trains on pure PyTorch
# (mmcv-lite, BEVFusion's extension modules unbuilt).  Swin-T backbone,
# GeneralizedLSSFPN neck, iabev.BEVFusionViewTransform (our DepthNet inside
# SPM, pure PyTorch Lift-Splat), BEVFusion's SECOND / SECONDFPN BEV decoder
# and TransFusion head, its schedule and camera pipeline.
#
# Run as the lidar-cam example (an mmdetection3d v1.4.0 checkout at
# MMDET3D_ROOT, e.g. `make mmdet3d-checkout`; nuScenes-format data under
# data/nuscenes/ of the working directory):
#   MMDET3D_ROOT=/path/to/mmdetection3d PYTHONPATH=/path/to/mmdetection3d \
#       python -m iabev_plugin.compat.mmcv_lite \
#       /path/to/mmdetection3d/tools/train.py \
#       /path/to/iabev-plugin/examples/mmdet3d/bevfusion-cam_iabev_view_transform.py
#
# What differs from BEVFusion's camera + LiDAR config, and why:
# * iabev.BEVFusionCameraOnly: BEVFusion 1.4.0's detector always builds and
#   runs its LiDAR branch (compiled voxelisation / sparse convolutions); this
#   subclass builds the camera modules only and feeds the camera BEV (80
#   channels, no fuser) to the decoder.
# * no point loading, BEVFusionGlobalRotScaleTrans, PointsRangeFilter or
#   PointShuffle (mmdet3d's GlobalRotScaleTrans needs points).
# * the assigner's IoU: BboxOverlapsNearest3D (axis-aligned BEV IoU of the
#   nearest orientation, pure PyTorch) for BboxOverlaps3D, whose rotated IoU
#   is a compiled mmcv op.
# * the Swin-T backbone is not initialised from BEVFusion's URL (no code may
#   download at run time): give `load_from` or a local init_cfg.
_base_ = ['./bevfusion_iabev_view_transform.py']

input_modality = dict(use_lidar=False, use_camera=True)
custom_imports = dict(imports=['iabev_plugin.compat.bevfusion_ops',
                               'projects.BEVFusion.bevfusion', 'iabev_plugin',
                               'iabev_plugin.compat.bevfusion_camera'],
                      allow_failed_imports=False)

model = dict(
    _delete_=True,
    type='iabev.BEVFusionCameraOnly',
    data_preprocessor=dict(
        type='Det3DDataPreprocessor',
        mean=[123.675, 116.28, 103.53],
        std=[58.395, 57.12, 57.375],
        bgr_to_rgb=False),
    img_backbone=dict(_base_.model.img_backbone, init_cfg=None),
    img_neck=_base_.model.img_neck,
    view_transform=_base_.model.view_transform,
    pts_backbone=dict(_base_.model.pts_backbone,
                      in_channels=_base_.model.view_transform.out_channels),
    pts_neck=_base_.model.pts_neck,
    bbox_head=dict(
        _base_.model.bbox_head,
        train_cfg=dict(
            _base_.model.bbox_head.train_cfg,
            assigner=dict(
                _base_.model.bbox_head.train_cfg.assigner,
                iou_calculator=dict(type='BboxOverlapsNearest3D',
                                    coordinate='lidar')))))

POINT_STEPS = ('LoadPointsFromFile', 'LoadPointsFromMultiSweeps',
               'BEVFusionGlobalRotScaleTrans', 'PointsRangeFilter',
               'PointShuffle')


def _camera_only(pipeline):
    """The pipeline without its point steps; packs no 'points'."""
    out = []
    for step in pipeline:
        if step['type'] in POINT_STEPS:
            continue
        if step['type'] == 'Pack3DDetInputs':
            step = dict(step, keys=[k for k in step['keys'] if k != 'points'])
        out.append(step)
    return out


train_pipeline = _camera_only(_base_.train_pipeline)
test_pipeline = _camera_only(_base_.test_pipeline)
train_dataloader = dict(dataset=dict(dataset=dict(pipeline=train_pipeline,
                                                  modality=input_modality)))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline,
                                   modality=input_modality))
test_dataloader = val_dataloader
