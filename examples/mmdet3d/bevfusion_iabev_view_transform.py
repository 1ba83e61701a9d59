# BEVFusion (mmdetection3d projects/BEVFusion) with IA-BEV's depth in its
# camera branch: the view transform is swapped for
# iabev.BEVFusionViewTransform running our camera-aware DepthNet inside SPM
# (category-specific decoders on the parsed object pixels) and our pure
# PyTorch Lift-Splat, on BEVFusion's own grid, depths and BEV layout.
# Everything else (Swin image backbone, LiDAR branch, fuser, TransFusion head,
# pipelines, schedule) is BEVFusion's nuScenes camera + LiDAR config.
#
# BEVFusion's projects/ is not in the mmdet3d 1.4.0 wheel (its mmdet3d/.mim holds
# configs/ and tools/ only), so this needs an mmdetection3d v1.4.0 checkout, whose
# root is MMDET3D_ROOT (required: a missing MMDET3D_ROOT is an error, not a
# path next to this file), on PYTHONPATH for the `projects` package:
#   git clone -b v1.4.0 https://github.com/open-mmlab/mmdetection3d "$MMDET3D_ROOT"
#   MMDET3D_ROOT=/path/to/mmdetection3d PYTHONPATH=/path/to/mmdetection3d \
#       python /path/to/mmdetection3d/tools/train.py \
#       /path/to/iabev-plugin/examples/mmdet3d/bevfusion_iabev_view_transform.py
# BEVFusion's LiDAR branch (voxelisation, sparse convolutions) and its bev_pool
# need compiled ops: a full mmcv and BEVFusion's own extension modules
# (`python projects/BEVFusion/setup.py develop` in the checkout).  With
# mmcv-lite (`python -m iabev_plugin.compat.mmcv_lite tools/train.py ...`) and
# the extensions unbuilt (iabev_plugin.compat.bevfusion_ops stands in for
# them), this config builds and runs the camera branch with our view
# transform up to BEVFusion's voxelisation, which raises naming itself
# (tests/interop/test_bevfusion_checkout.py).  Pure PyTorch end to end:
# ./bevfusion-cam_iabev_view_transform.py, the camera-only variant.
# `make mmdet3d-checkout` clones the checkout (GitHub) into third_party/.
_base_ = ['{{$MMDET3D_ROOT:}}/projects/BEVFusion/configs/'
          'bevfusion_lidar-cam_voxel0075_second_secfpn_8xb4-cyclic-20e_nus-3d.py']
# bevfusion_ops first: with BEVFusion's extension modules unbuilt it stands
# in for them (each compiled op raises by name when called); built, it is
# never used
custom_imports = dict(imports=['iabev_plugin.compat.bevfusion_ops',
                               'projects.BEVFusion.bevfusion', 'iabev_plugin',
                               'iabev_plugin.compat.bevfusion_camera'],
                      allow_failed_imports=False)

dbound = [1.0, 60.0, 0.5]     # BEVFusion's: 118 depths 1.0, 1.5, ..., 59.5
model = dict(
    view_transform=dict(
        _delete_=True,
        type='iabev.BEVFusionViewTransform',
        in_channels=256,
        out_channels=80,
        image_size=[256, 704],
        feature_size=[32, 88],
        xbound=[-54.0, 54.0, 0.3],
        ybound=[-54.0, 54.0, 0.3],
        zbound=[-10.0, 10.0, 20.0],
        dbound=dbound,
        downsample=2,
        # children resolve in scope iabev under BEVFusion's default scope
        depth_net=dict(
            type='StructuralPriorsDepthNet',
            depth_net=dict(type='DepthNet', in_channels=256, mid_channels=256,
                           context_channels=80, depth_channels=118),
            num_groups=6, decoder_mode='category'),
        instance_parser=dict(type='InstanceParser', stride=8, score_thr=0.3),
        # our losses, on the converted bins (centres = BEVFusion's depths)
        depth_loss=dict(type='DepthBCELoss', loss_weight=3.0),
        instance_depth_loss=dict(type='InstanceDepthLoss',
                                 loss_abs_weight=0.5, loss_rel_weight=2.0)))

# The 2D instances the instance parser needs: GT boxes projected into the
# augmented images (iabev_plugin.compat.bevfusion_camera), right after
# BEVFusion's ImageAug3D; BEVFusion hands the metainfo to the view
# transform, so they travel as meta key 'instances_2d'.  'token' is the
# sample token our metric scores by.
instances_2d = dict(type='iabev.BEVFusionProjectedInstances2D')
extra_meta_keys = ['instances_2d', 'token']


def _with_instances(pipeline):
    """BEVFusion's pipeline with the instances after ImageAug3D (in test
    mode from the dataset's eval_ann_info) and the extra meta keys."""
    out = []
    for step in pipeline:
        if step['type'] == 'ImageAug3D':
            out += [step, instances_2d]
        elif step['type'] == 'Pack3DDetInputs':
            out.append(dict(step, meta_keys=list(step['meta_keys']) +
                            extra_meta_keys))
        else:
            out.append(step)
    return out


train_pipeline = _with_instances(_base_.train_pipeline)
test_pipeline = _with_instances(_base_.test_pipeline)
train_dataloader = dict(dataset=dict(dataset=dict(pipeline=train_pipeline)))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
# our nuScenes metric: mmdet3d's NuScenesMetric imports mmdet3d.evaluation,
# which needs lyft_dataset_sdk -> opencv-python (clashes with the
# opencv-python-headless pin); ours scores the same nuScenes detection
# metrics from the same info file
val_evaluator = dict(_delete_=True, type='iabev.NuScenesDetectionMetric',
                     _scope_='iabev',
                     ann_file=_base_.data_root + 'nuscenes_infos_val.pkl',
                     classes=_base_.class_names)
test_evaluator = val_evaluator
