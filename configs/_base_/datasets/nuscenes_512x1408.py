# nuScenes at 512x1408 (BEVDepth's ConvNeXt-B resolution): the 256x704 dataset
# config with the image-augmentation size and resize range doubled.
_base_ = ['./nuscenes.py']

input_size = (512, 1408)
# merged into the base's ida_aug_conf (the other values are BEVDepth's)
ida_aug_conf = dict(final_dim=input_size, resize_lim=(0.772, 1.10))
# The base pipelines with this ImageAug3D (its other steps are shared).
train_pipeline = [dict(t, **ida_aug_conf) if t.type == 'iabev.ImageAug3D' else t
                  for t in _base_.train_pipeline]
test_pipeline = [dict(t, **ida_aug_conf) if t.type == 'iabev.ImageAug3D' else t
                 for t in _base_.test_pipeline]
train_dataset = dict(pipeline=train_pipeline)
cbgs_train_dataset = dict(dataset=dict(pipeline=train_pipeline))
val_dataset = dict(pipeline=test_pipeline)
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
