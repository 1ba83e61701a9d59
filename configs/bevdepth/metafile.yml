Collections:
  - Name: BEVDepth
    Metadata:
      Training Data: nuScenes
      Architecture: [LSS, DepthNet, CenterHead]
    Paper:
      Title: 'BEVDepth: Acquisition of Reliable Depth for Multi-view 3D Object Detection'
      Venue: AAAI 2023
    README: README.md

# The numbers are the ones the IA-BEV paper reports for BEVDepth
# (ia-bev_aaai24.tex); no weights of ours are published.
Models:
  - Name: bevdepth-2key_r50_secondfpn_8xb8-cbgs-ema-20e_nus-256x704
    In Collection: BEVDepth
    Config: configs/bevdepth/bevdepth-2key_r50_secondfpn_8xb8-cbgs-ema-20e_nus-256x704.py
    Metadata:
      Backbone: ResNet-50
      Input Size: 256x704
      Epochs: 20
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes val
        Metrics: {mAP: 0.351, mATE: 0.639, mASE: 0.267, mAOE: 0.479, mAVE: 0.428, mAAE: 0.198, NDS: 0.475}
        # paper Table 1 (nuScenes val, 20 epochs CBGS + EMA)
  - Name: bevdepth-2key_convnext-b_secondfpn_16xb4-cbgs-ema-20e_nus-512x1408
    In Collection: BEVDepth
    Config: configs/bevdepth/bevdepth-2key_convnext-b_secondfpn_16xb4-cbgs-ema-20e_nus-512x1408.py
    Metadata:
      Backbone: ConvNeXt-B
      Input Size: 512x1408
      Epochs: 20
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes val
        Metrics: {mAP: 0.462, mATE: 0.54, mASE: 0.254, mAOE: 0.355, mAVE: 0.379, mAAE: 0.2, NDS: 0.558}
        # paper Table 1 (nuScenes val, 20 epochs CBGS + EMA)
  - Name: bevdepth-2key_convnext-b_secondfpn_32xb2-cbgs-ema-20e_nus-640x1600
    In Collection: BEVDepth
    Config: configs/bevdepth/bevdepth-2key_convnext-b_secondfpn_32xb2-cbgs-ema-20e_nus-640x1600.py
    Metadata:
      Backbone: ConvNeXt-B
      Input Size: 640x1600
      Epochs: 20
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes test
        Metrics: {mAP: 0.52, mATE: 0.445, mASE: 0.243, mAOE: 0.352, mAVE: 0.347, mAAE: 0.127, NDS: 0.609}
        # paper Table 2 (nuScenes test, 20 epochs CBGS + EMA)
  - Name: bevdepth-2key_r50_secondfpn_8xb8-24e_nus-256x704
    In Collection: BEVDepth
    Config: configs/bevdepth/bevdepth-2key_r50_secondfpn_8xb8-24e_nus-256x704.py
    Metadata:
      Backbone: ResNet-50
      Input Size: 256x704
      Epochs: 24
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes val
        Metrics: {mAP: 0.33, mATE: 0.7, mAVE: 0.552, NDS: 0.425}
        # paper Table 3 (ablation, R50 256x704), row 1: baseline
  - Name: bevdepth-2key-official-conventions_r50_secondfpn_8xb8-24e_nus-256x704
    In Collection: BEVDepth
    Config: configs/bevdepth/bevdepth-2key-official-conventions_r50_secondfpn_8xb8-24e_nus-256x704.py
    Metadata:
      Backbone: ResNet-50
      Input Size: 256x704
      Epochs: 24
    # BEVDepth's own frustum conventions, for its official checkpoints: no number in the paper
    Results:
      []
