# BEVDepth R50, two key frames, 256x704, 128x128 BEV (the paper's baseline row;
# BEVDepth's official bev_depth_lss_r50_256x704_128x128_24e_2key values).
bev_grid = dict(x=[-51.2, 51.2, 0.8], y=[-51.2, 51.2, 0.8], z=[-5.0, 3.0, 8.0])
depth_bins = [2.0, 58.0, 0.5]          # 112 bins
context_channels = 80
num_frames = 2
feat_stride = 16

model = dict(
    type='iabev.BEVDepth',
    num_frames=num_frames,
    prev_frame_no_grad=True,
    data_preprocessor=dict(type='iabev.BEVDataPreprocessor',
                           mean=[123.675, 116.28, 103.53],
                           std=[58.395, 57.12, 57.375], bgr_to_rgb=True),
    img_backbone=dict(type='iabev.ResNet', depth=50, out_indices=(0, 1, 2, 3),
                      frozen_stages=0, norm_eval=False,
                      # a local torchvision checkpoint when you have one:
                      # init_cfg=dict(type='mmengine.Pretrained', checkpoint='/path/resnet50.pth')
                      init_cfg=None),
    img_neck=dict(type='iabev.SECONDFPN', in_channels=[256, 512, 1024, 2048],
                  upsample_strides=[0.25, 0.5, 1, 2],
                  out_channels=[128, 128, 128, 128]),
    depth_net=dict(type='iabev.DepthNet', in_channels=512, mid_channels=512,
                   context_channels=context_channels,
                   depth_bins=depth_bins),
    view_transformer=dict(type='iabev.LSSViewTransformer', bev=bev_grid,
                          depth_bins=depth_bins, feat_stride=feat_stride),
    bev_encoder=dict(
        type='iabev.BEVEncoder',
        trunk=dict(type='iabev.BEVResNet', in_channels=context_channels * num_frames,
                   base_channels=context_channels * num_frames),
        neck=dict(type='iabev.SECONDFPN',
                  in_channels=[context_channels * num_frames, 160, 320, 640],
                  upsample_strides=[1, 2, 4, 8],
                  out_channels=[64, 64, 64, 64])),
    bbox_head=dict(
        type='iabev.CenterHead', in_channels=256,
        bbox_coder=dict(type='iabev.CenterPointBBoxCoder', bev=bev_grid,
                        post_center_range=[-61.2, -61.2, -10.0, 61.2, 61.2, 10.0],
                        max_num=500, score_threshold=0.1),
        loss_cls=dict(type='iabev.GaussianFocalLoss', reduction='mean', loss_weight=1.0),
        loss_bbox=dict(type='iabev.L1Loss', reduction='mean', loss_weight=0.25)),
    depth_loss=dict(type='iabev.DepthBCELoss', loss_weight=3.0, depth_bins=depth_bins,
                    downsample=feat_stride),
)
