Collections:
  - Name: IA-BEV
    Metadata:
      Training Data: nuScenes
      Architecture: [BEVDepth, Structural Priors Mining, Self-Boosting Learning]
    Paper:
      Title: 'Instance-aware Multi-Camera 3D Object Detection with Structural Priors Mining and Self-Boosting Learning'
      Venue: AAAI 2024
    README: README.md

# Results are the paper's (ia-bev_aaai24.tex); no weights of ours are
# published, so no Weights entries.
Models:
  - Name: iabev-2key_r50_secondfpn_8xb8-cbgs-ema-20e_nus-256x704
    In Collection: IA-BEV
    Config: configs/iabev/iabev-2key_r50_secondfpn_8xb8-cbgs-ema-20e_nus-256x704.py
    Metadata:
      Backbone: ResNet-50
      Input Size: 256x704
      Epochs: 20
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes val
        Metrics: {mAP: 0.4, mATE: 0.557, mASE: 0.275, mAOE: 0.449, mAVE: 0.347, mAAE: 0.209, NDS: 0.516}
        # paper Table 1 (nuScenes val, 20 epochs CBGS + EMA)
  - Name: iabev-2key_convnext-b_secondfpn_16xb4-cbgs-ema-20e_nus-512x1408
    In Collection: IA-BEV
    Config: configs/iabev/iabev-2key_convnext-b_secondfpn_16xb4-cbgs-ema-20e_nus-512x1408.py
    Metadata:
      Backbone: ConvNeXt-B
      Input Size: 512x1408
      Epochs: 20
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes val
        Metrics: {mAP: 0.493, mATE: 0.493, mASE: 0.259, mAOE: 0.364, mAVE: 0.336, mAAE: 0.207, NDS: 0.581}
        # paper Table 1 (nuScenes val, 20 epochs CBGS + EMA)
  - Name: iabev-2key_convnext-b_secondfpn_32xb2-cbgs-ema-20e_nus-640x1600
    In Collection: IA-BEV
    Config: configs/iabev/iabev-2key_convnext-b_secondfpn_32xb2-cbgs-ema-20e_nus-640x1600.py
    Metadata:
      Backbone: ConvNeXt-B
      Input Size: 640x1600
      Epochs: 20
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes test
        Metrics: {mAP: 0.545, mATE: 0.407, mASE: 0.248, mAOE: 0.343, mAVE: 0.294, mAAE: 0.133, NDS: 0.63}
        # paper Table 2 (nuScenes test, 20 epochs CBGS + EMA)
  - Name: iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704
    In Collection: IA-BEV
    Config: configs/iabev/iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py
    Metadata:
      Backbone: ResNet-50
      Input Size: 256x704
      Epochs: 24
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes val
        Metrics: {mAP: 0.367, mATE: 0.658, mAVE: 0.486, NDS: 0.461}
        # paper Table 3 (ablation, R50 256x704), row 4: SPM + SBL
  - Name: iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704
    In Collection: IA-BEV
    Config: configs/iabev/ablations/iabev-2key-spm-only_r50_secondfpn_8xb8-24e_nus-256x704.py
    Metadata:
      Backbone: ResNet-50
      Input Size: 256x704
      Epochs: 24
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes val
        Metrics: {mAP: 0.345, mATE: 0.671, mAVE: 0.521, NDS: 0.443}
        # paper Table 3 (ablation, R50 256x704), row 2: SPM only
  - Name: iabev-2key-sbl-only_r50_secondfpn_8xb8-24e_nus-256x704
    In Collection: IA-BEV
    Config: configs/iabev/ablations/iabev-2key-sbl-only_r50_secondfpn_8xb8-24e_nus-256x704.py
    Metadata:
      Backbone: ResNet-50
      Input Size: 256x704
      Epochs: 24
    Results:
      - Task: 3D Object Detection
        Dataset: nuScenes val
        Metrics: {mAP: 0.354, mATE: 0.667, mAVE: 0.512, NDS: 0.446}
        # paper Table 3 (ablation, R50 256x704), row 3: SBL only
  - Name: iabev-2key_convnext-b_secondfpn_16xb4-24e_nus-512x1408
    In Collection: IA-BEV
    Config: configs/iabev/iabev-2key_convnext-b_secondfpn_16xb4-24e_nus-512x1408.py
    Metadata:
      Backbone: ConvNeXt-B
      Input Size: 512x1408
      Epochs: 24
    # the 24-epoch schedule at this size: no number in the paper
    Results:
      []
  - Name: iabev-2key_convnext-b_secondfpn_32xb2-24e_nus-640x1600
    In Collection: IA-BEV
    Config: configs/iabev/iabev-2key_convnext-b_secondfpn_32xb2-24e_nus-640x1600.py
    Metadata:
      Backbone: ConvNeXt-B
      Input Size: 640x1600
      Epochs: 24
    # the 24-epoch schedule at this size: no number in the paper
    Results:
      []
