# IA-BEV's change to a BEVDepth model (the paper's SPM + SBL and their loss),
# written once for every IA-BEV config.  An IA-BEV config inherits its
# BEVDepth parent and runs this file:
#
#   _base_ = ['../bevdepth/bevdepth-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']
#   import runpy
#   __iabev = runpy.run_path('{{ fileDirname }}/../_base_/models/iabev.py')
#   stereo_channels = 64
#   model = __iabev['iabev_model'](_base_, stereo_channels=stereo_channels)
#
# Why a function and not a `_base_` file: the delta wraps the parent's DepthNet
# in SPM (`_delete_=True` replaces the depth net's dict, so the parent's
# DepthNet has to be written back in) and reads the parent's depth bins and
# feature stride.  A `_base_` file beside the parent cannot read the parent's
# values, a second `model` among the `_base_` files is a duplicate key, and a
# `_base_` file's own variables would stay in every config below it.  mmengine
# drops functions, modules and names starting with '__' from a config, so
# neither `runpy`, `__iabev` nor this function ends up in the config: the
# result is exactly the dict the config used to spell out.
# (Loaded as a config by itself, this file is empty.)


def iabev_model(base, stereo_channels=64, shared_depth_net=None, **model):
    """The IA-BEV `model` delta on the BEVDepth parent config `base`.

    base: the IA-BEV config's `_base_` (its `model.depth_net`, `depth_bins`
        and `feat_stride` are read).
    stereo_channels: width of the stride-4 stereo features (neck output =
        SBL input).
    shared_depth_net: SPM's shared depth net; default the parent's
        `model.depth_net` unchanged (a BEVDepth checkpoint then loads into
        IA-BEV exactly).
    **model: further `model` keys of the config; a dict merges one level into
        the delta's dict of the same key (e.g. `stereo=dict(num_groups=4)`,
        `img_neck=dict(in_channels=...)`), anything else is set.
    """
    delta = dict(
        type='iabev.IABEV',
        # stride-4 features for temporal stereo (first backbone stage,
        # projected)
        img_neck=dict(return_stereo_feat=True, stereo_in_index=0,
                      stereo_channels=stereo_channels),
        # Structural Priors Mining: the shared DepthNet + 6 category decoders
        depth_net=dict(_delete_=True, type='iabev.StructuralPriorsDepthNet',
                       depth_net=(base.model.depth_net
                                  if shared_depth_net is None
                                  else shared_depth_net),
                       num_groups=6, decoder_mode='category',
                       use_box_embedding=True),
        instance_parser=dict(type='iabev.InstanceParser', stride=base.feat_stride,
                             score_thr=0.3),
        # Self-Boosting Learning: 2 rounds, 12 then 20 hypotheses (paper);
        # one count per round
        stereo=dict(type='iabev.SelfBoostingStereo', in_channels=stereo_channels,
                    depth_bins=base.depth_bins, rounds=2,
                    num_hypotheses=[12, 20], sigma_thr=1.0),
        # lambda_3 = 0.5, lambda_4 = 2.0 (detection 1.0 and depth BCE 3.0 are
        # the parent's).  L_rel as offsets from the instance depth: the
        # reading chosen on held-out training scenes (docs/readings.md); the
        # printed formula is rel_reading='as_printed'
        instance_depth_loss=dict(type='iabev.InstanceDepthLoss',
                                 depth_bins=base.depth_bins,
                                 loss_abs_weight=0.5, loss_rel_weight=2.0,
                                 rel_reading='instance_offset'),
    )
    for key, value in model.items():
        if isinstance(value, dict) and isinstance(delta.get(key), dict):
            delta[key] = dict(delta[key], **value)
        else:
            delta[key] = value
    return delta
