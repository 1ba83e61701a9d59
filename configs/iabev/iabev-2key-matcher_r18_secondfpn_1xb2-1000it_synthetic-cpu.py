# The IA-BEV CPU config with the stereo-matcher levers of issue 20 on (every
# lever is a switch that is off in the parent config; docs/readings.md,
# "Stereo matcher levers"):
#  a. stereo_loss: the matcher's distribution of every round is supervised by
#     the LiDAR depth of the object pixels (two-hot cross-entropy), not only
#     through the fused depth;
#  b. min_baseline: no stereo for images whose camera did not move (a scene's
#     first frame uses T as T-1; read from the poses, so also at inference);
#     stereo_moving_speed: in training, no stereo on objects whose GT box
#     moves (the static-world warp is wrong there; inference reads no GT);
#  c. round 0: 32 hypotheses uniform in inverse depth (about equal image
#     steps; 12 uniform ones are 5 m apart, a median 2 stereo cells off the
#     true match); matching features: 32 channels, L2-normalised (cosine)
#     correlation, and T and T-1 encoded in one call (one batch-norm call).
_base_ = ['./iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py']

stereo_channels = 32
model = dict(
    img_neck=dict(stereo_channels=stereo_channels),
    stereo=dict(in_channels=stereo_channels, num_groups=8, normalize=True,
                hypothesis_spacing='inverse', num_hypotheses=[32, 20],
                min_baseline=0.5),
    stereo_loss=dict(type='iabev.StereoMatchingLoss',
                     depth_bins=_base_.model.stereo.depth_bins,
                     loss_weight=1.0),
    stereo_moving_speed=0.3,
    joint_frame_encoding=True)
