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
# merged into the base's ida_aug_conf (the other values are BEVDepth's)
ida_aug_conf = dict(resize_lim=(0.386 / 0.44, 0.55 / 0.44))
# The base pipelines with this resize range and data root.
__steps = {'iabev.ImageAug3D': ida_aug_conf,
           'iabev.LoadInstances2D': dict(data_root=data_root)}
train_pipeline = [dict(t, **__steps.get(t.type, {}))
                  for t in _base_.train_pipeline]
test_pipeline = [dict(t, **__steps.get(t.type, {}))
                 for t in _base_.test_pipeline]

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
    dict(type='iabev.NuScenesDetectionMetric', _scope_='iabev',
         ann_file=data_root + 'nuscenes_infos_val.pkl', data_root=data_root,
         classes=_base_.class_names),
    dict(type='iabev.DepthMetric', _scope_='iabev', constant_baseline=True),
]
test_evaluator = val_evaluator
