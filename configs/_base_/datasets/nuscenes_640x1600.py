# nuScenes at 640x1600 (the paper's test-set resolution): the 256x704 dataset
# config with the image-augmentation size and resize range of BEVDepth's
# 640x1600 config (bev_depth_lss_r50_640x1600_128x128_24e_2key.py:17, the
# 512x1408 range; docs/official_recipe.md discusses it).
_base_ = ['./nuscenes.py']

input_size = (640, 1600)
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
