"""Every config parses; the paper's models build with the expected number of
parameters; IA-BEV configs differ from their BEVDepth parents only in the
depth components; the ablation configs set the switches of their rows."""
import copy
from pathlib import Path

import pytest
import torch
from mmengine.config import Config
from mmengine.registry import DefaultScope

import iabev_plugin  # noqa: F401  (registers the modules)
from iabev_plugin.registry import MODELS

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / 'configs'
# configs/mmdet3d/ inherit mmdet3d's own configs (its repository's projects/),
# which no wheel ships: tests/interop covers them where mmdet3d is present
ALL_CONFIGS = sorted(p.relative_to(CONFIGS).as_posix()
                     for p in CONFIGS.rglob('*.py')
                     if p.relative_to(CONFIGS).parts[0] != 'mmdet3d')
IABEV_R50 = 'iabev/iabev_r50_2key_256x704_nus.py'
BEVDEPTH_R50 = 'bevdepth/bevdepth_r50_2key_256x704_nus.py'
# (IA-BEV config, its BEVDepth parent)
IABEV_PAIRS = [
    (IABEV_R50, BEVDEPTH_R50),
    # the main-results setup (Tables 1-2)
    ('iabev/iabev_r50_2key_256x704_20e_cbgs_ema_nus.py',
     'bevdepth/bevdepth_r50_2key_256x704_20e_cbgs_ema_nus.py'),
    ('iabev/iabev_convnext-b_2key_512x1408_20e_cbgs_ema_nus.py',
     'bevdepth/bevdepth_convnext-b_2key_512x1408_20e_cbgs_ema_nus.py'),
    ('iabev/iabev_convnext-b_2key_640x1600_20e_cbgs_ema_nus.py',
     'bevdepth/bevdepth_convnext-b_2key_640x1600_20e_cbgs_ema_nus.py'),
    ('iabev/iabev_r18_2key_synthetic_cpu.py',
     'bevdepth/bevdepth_r18_2key_synthetic_cpu.py'),
    ('tests/iabev_tiny_synthetic.py', 'tests/bevdepth_tiny_synthetic.py'),
    # the demo's light-head pair
    ('iabev/iabev-2key-lighthead_r18_secondfpn_1xb2-1000it_synthetic-cpu.py',
     'bevdepth/'
     'bevdepth-2key-lighthead_r18_secondfpn_1xb2-1600it_synthetic-cpu.py'),
]
# The only model keys IA-BEV may change (prefixes of flattened keys) and the
# config variables it may add (sizes of the stereo branch).
IABEV_MODEL_KEYS = ('model.type', 'model.img_neck.return_stereo_feat',
                    'model.img_neck.stereo_in_index',
                    'model.img_neck.stereo_channels', 'model.depth_net',
                    'model.instance_parser', 'model.stereo',
                    'model.instance_depth_loss')
IABEV_VARIABLES = ('stereo_channels', 'stereo_groups', 'stereo_conv_channels')
# The CPU demo config may also shorten the schedule (an IA-BEV step costs
# more on 2 cores; the demo has a 15-minute budget), and nothing else.
SCHEDULE_KEYS = ('max_iters', 'param_scheduler', 'train_cfg.max_iters',
                 'train_cfg.val_interval', 'default_hooks.checkpoint.interval')
CPU_DEMO_IABEVS = (
    'iabev/iabev_r18_2key_synthetic_cpu.py',
    'iabev/iabev-2key-lighthead_r18_secondfpn_1xb2-1000it_synthetic-cpu.py')
# the demo's light-head configs and the full-head configs they change
LIGHT_HEAD_PAIRS = [
    ('bevdepth/bevdepth-2key-lighthead_r18_secondfpn_1xb2-1600it_'
     'synthetic-cpu.py',
     'bevdepth/bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py'),
    ('iabev/iabev-2key-lighthead_r18_secondfpn_1xb2-1000it_synthetic-cpu.py',
     'iabev/iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py'),
]

# Parameter counts in closed form (BEVDepth R50 widths of
# configs/_base_/models/bevdepth_r50.py).
RESNET50_TRUNK = 23_508_032      # torchvision resnet50 (25 557 032) minus fc
MID, BINS, BOX_DIM, KERNEL = 512, 112, 2, 3
SPM_DECODER = ((BOX_DIM * MID + MID)                  # box embedding Linear
               + 2 * (MID * MID + MID)                # SE reduce / expand
               + (MID * BINS * KERNEL ** 2 + BINS))   # 3x3 conv to logits
STEREO_PROJ = 256 * 64 + 2 * 64                       # 1x1 conv + BN
SBL_GROUPS, SBL_WIDTH, SBL_K3 = 8, 16, 27             # matcher 3x3x3 convs
# two bias-free convs + BN, then a bias-free conv to one logit (a bias would
# cancel in the softmax over the hypotheses)
SBL_MATCHER = (SBL_GROUPS * SBL_WIDTH * SBL_K3 + 2 * SBL_WIDTH
               + SBL_WIDTH * SBL_WIDTH * SBL_K3 + 2 * SBL_WIDTH
               + SBL_WIDTH * SBL_K3)
BEVDEPTH_R50_RANGE = (70e6, 80e6)

ABLATIONS = 'iabev/ablations/'
# file -> (phrase its first comment line must contain, switches):
# (decoder_mode, stereo rounds (None = no stereo), stereo features,
#  loss_abs_weight, loss_rel_weight (None = no instance loss))
MAIN_SWITCHES = ('category', 2, True, 0.5, 2.0)
ABLATION_SWITCHES = {
    'iabev_r50_spm_only.py': ('Table 3, row 2: SPM only',
                              ('category', None, False, 0.5, 2.0)),
    'iabev_r50_sbl_only.py': ('Table 3, row 3: SBL only',
                              ('shared', 2, True, None, None)),
    'iabev_r50_spm1_shared.py': ('Table 4, #1',
                                 ('shared', None, False, None, None)),
    'iabev_r50_spm2_parallel.py': ('Table 4, #2',
                                   ('parallel', None, False, None, None)),
    'iabev_r50_spm3_category.py': ('Table 4, #3',
                                   ('category', None, False, None, None)),
    'iabev_r50_spm4_category_abs.py': ('Table 4, #4',
                                       ('category', None, False, 0.5, 0.0)),
    'iabev_r50_spm5_category_abs_rel.py': ('Table 4, #5',
                                           ('category', None, False, 0.5,
                                            2.0)),
    **{f'iabev_r50_sbl_rounds{r}.py': (f'Table 5: SBL with {r} round',
                                       ('shared', r, True, None, None))
       for r in range(4)},
}
SWITCH_KEYS = ('model.depth_net.decoder_mode', 'model.stereo',
               'model.img_neck.return_stereo_feat',
               'model.instance_depth_loss')


def _load(rel: str) -> Config:
    return Config.fromfile(str(CONFIGS / rel))


def flatten(tree, prefix: str = '') -> dict:
    """Nested dicts -> ``{'a.b.c': leaf}``; lists become tuples (leaves)."""
    if isinstance(tree, dict):
        out = {}
        for key, value in tree.items():
            name = f'{prefix}.{key}' if prefix else str(key)
            if isinstance(value, dict) and value:
                out.update(flatten(value, name))
            else:
                out[name] = _leaf(value)
        return out
    return {prefix: _leaf(tree)}


def _leaf(value):
    if isinstance(value, (list, tuple)):
        return tuple(_leaf(v) for v in value)
    if isinstance(value, dict):
        return tuple(sorted(flatten(value).items()))
    return value


def _flat_config(rel: str, drop_instances: bool = False) -> dict:
    cfg = _load(rel).to_dict()
    if drop_instances:
        cfg = _without_instances(cfg)
    return flatten(cfg)


def _is_instances_step(node) -> bool:
    return isinstance(node, dict) and \
        str(node.get('type', '')).split('.')[-1] == 'LoadInstances2D'


def _without_instances(node):
    """The config tree without LoadInstances2D steps (BEVDepth's pipelines
    may leave out the 2D instances that IA-BEV's add)."""
    if isinstance(node, dict):
        return {k: _without_instances(v) for k, v in node.items()
                if not _is_instances_step(v)}
    if isinstance(node, (list, tuple)):
        return type(node)(_without_instances(v) for v in node
                          if not _is_instances_step(v))
    return node


def _pipelines(cfg: Config) -> list:
    loaders = [cfg.get(f'{split}_dataloader')
               for split in ('train', 'val', 'test')]
    datasets = [loader.dataset for loader in loaders if loader]
    # through the CBGS wrapper of the main-results configs
    datasets = [ds.dataset if 'pipeline' not in ds else ds for ds in datasets]
    return [ds.pipeline for ds in datasets]


def _differing(a: dict, b: dict) -> set:
    return {k for k in set(a) | set(b) if a.get(k, '<missing>') !=
            b.get(k, '<missing>')}


def switches(cfg: Config) -> tuple:
    model = cfg.model
    loss = model.get('instance_depth_loss')
    stereo = model.get('stereo')
    return (model.depth_net.get('decoder_mode'),
            None if stereo is None else stereo.rounds,
            bool(model.img_neck.get('return_stereo_feat', False)),
            None if loss is None else loss.loss_abs_weight,
            None if loss is None else loss.loss_rel_weight)


@pytest.fixture(scope='module')
def scope():
    with DefaultScope.overwrite_default_scope('iabev'):
        yield


# ------------------------------------------------------------------ tests --
def test_the_config_tree_is_the_expected_one():
    # a config added later gets parsed below; this pins the paper's set
    for rel in (IABEV_R50, BEVDEPTH_R50, *[ABLATIONS + f for f in
                                          ABLATION_SWITCHES]):
        assert rel in ALL_CONFIGS, rel
    assert len(ALL_CONFIGS) >= 26


@pytest.mark.parametrize('rel', ALL_CONFIGS)
def test_every_config_parses(rel):
    cfg = _load(rel)
    train_cfg = cfg.get('train_cfg') or {}
    if train_cfg.get('type') == 'iabev.IterBasedTrainLoop' and \
            cfg.get('train_dataloader'):
        # mmengine 0.10's iteration loop restarts a DefaultSampler's
        # dataloader at every epoch end and sleeps 2 s there
        assert cfg.train_dataloader.sampler.type.split('.')[-1] == \
            'InfiniteSampler', rel
    if rel.startswith('_base_/') and 'model' not in cfg:
        return   # a dataset / schedule / runtime fragment: parsed is enough
    assert cfg.model.type in ('iabev.BEVDepth', 'iabev.IABEV'), rel
    if cfg.model.type == 'iabev.IABEV':
        assert cfg.model.depth_net.type == 'iabev.StructuralPriorsDepthNet'
        assert cfg.model.instance_parser.stride == \
            cfg.model.view_transformer.get('feat_stride', 16)
        if cfg.model.get('stereo') is not None:
            assert cfg.model.img_neck.return_stereo_feat
            assert cfg.model.stereo.in_channels == \
                cfg.model.img_neck.stereo_channels
            assert tuple(cfg.model.stereo.depth_bins) == \
                tuple(cfg.model.view_transformer.depth_bins)
        if cfg.model.get('instance_depth_loss') is not None:
            assert tuple(cfg.model.instance_depth_loss.depth_bins) == \
                tuple(cfg.model.view_transformer.depth_bins)


def _num_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_r50_models_build_with_the_expected_parameter_counts(scope):
    bevdepth = MODELS.build(_load(BEVDEPTH_R50).model)
    iabev = MODELS.build(_load(IABEV_R50).model)
    assert type(bevdepth).__name__ == 'BEVDepth'
    assert type(iabev).__name__ == 'IABEV'
    n_bev, n_ia = _num_params(bevdepth), _num_params(iabev)
    # BEVDepth R50 (with the DCN in the depth net): 76.4 M parameters
    assert BEVDEPTH_R50_RANGE[0] < n_bev < BEVDEPTH_R50_RANGE[1], n_bev
    assert _num_params(bevdepth.img_backbone) == RESNET50_TRUNK
    # IA-BEV = BEVDepth + 6 SPM decoders + the stereo projection + the
    # SBL matcher, exactly (the parser and the losses have no weights)
    assert _num_params(iabev.img_backbone) == RESNET50_TRUNK
    assert _num_params(iabev.instance_parser) == 0
    assert _num_params(iabev.instance_depth_loss) == 0
    assert _num_params(iabev.stereo) == SBL_MATCHER
    assert _num_params(iabev.depth_net.decoders) == 6 * SPM_DECODER
    assert _num_params(iabev.depth_net.depth_net) == \
        _num_params(bevdepth.depth_net)
    assert n_ia - n_bev == 6 * SPM_DECODER + STEREO_PROJ + SBL_MATCHER
    print(f'\nparameters: BEVDepth R50 {n_bev / 1e6:.2f} M, IA-BEV R50 '
          f'{n_ia / 1e6:.2f} M (+{(n_ia - n_bev) / 1e6:.2f} M)')


@pytest.mark.parametrize('iabev_rel,bevdepth_rel', IABEV_PAIRS)
def test_iabev_differs_from_its_bevdepth_parent_only_in_depth_parts(
        iabev_rel, bevdepth_rel):
    ia = _flat_config(iabev_rel, drop_instances=True)
    base = _flat_config(bevdepth_rel, drop_instances=True)
    changed = _differing(ia, base)
    assert changed, 'the configs are identical'
    allowed = IABEV_VARIABLES + (
        SCHEDULE_KEYS if iabev_rel in CPU_DEMO_IABEVS else ())
    outside = {k for k in changed
               if not k.startswith(IABEV_MODEL_KEYS) and k not in allowed}
    assert not outside, sorted(outside)
    if iabev_rel in CPU_DEMO_IABEVS:
        cfg = _load(iabev_rel)
        assert cfg.train_cfg.max_iters == cfg.max_iters == \
            cfg.param_scheduler[-1].end == cfg.default_hooks.checkpoint.interval
    assert ia['model.type'] == 'iabev.IABEV' and base['model.type'] == 'iabev.BEVDepth'
    # SPM wraps the parent's DepthNet unchanged
    cfg_ia, cfg_base = _load(iabev_rel), _load(bevdepth_rel)
    assert cfg_ia.model.depth_net.depth_net.to_dict() == \
        cfg_base.model.depth_net.to_dict()
    assert switches(cfg_ia) == MAIN_SWITCHES
    assert cfg_ia.model.depth_net.num_groups == 6
    # every IA-BEV pipeline loads the 2D instances once, before packing
    for pipeline in _pipelines(cfg_ia):
        steps = [str(t['type']).split('.')[-1] for t in pipeline]
        assert steps.count('LoadInstances2D') == 1, steps
        assert steps.index('LoadInstances2D') < steps.index(
            'PackTemporalInputs'), steps
    assert list(cfg_ia.model.stereo.num_hypotheses[:2]) == [12, 20]   # L0, L1


@pytest.mark.parametrize('light_rel,full_rel', LIGHT_HEAD_PAIRS)
def test_light_head_configs_change_only_the_regression_branches(
        light_rel, full_rel, scope):
    light, full = _flat_config(light_rel), _flat_config(full_rel)
    changed = _differing(light, full)
    assert changed and all(k.startswith(('light_common_heads.',
                                         'model.bbox_head.common_heads.'))
                           for k in changed), sorted(changed)
    heads = _load(light_rel).model.bbox_head.common_heads
    assert {k: tuple(v) for k, v in heads.items()} == dict(
        reg=(2, 1), height=(1, 1), dim=(3, 1), rot=(2, 1), vel=(2, 1))
    # built: the heatmap branches keep their hidden convolution, every
    # regression branch is its final 3x3 convolution alone (32 -> channels)
    head = MODELS.build(_load(light_rel).model.bbox_head)
    full_head = MODELS.build(_load(full_rel).model.bbox_head)
    for task, full_task in zip(head.task_heads, full_head.task_heads):
        for name, channels in (('reg', 2), ('height', 1), ('dim', 3),
                               ('rot', 2), ('vel', 2)):
            convs = [m for m in getattr(task, name).modules()
                     if isinstance(m, torch.nn.Conv2d)]
            assert [(c.in_channels, c.out_channels, c.kernel_size)
                    for c in convs] == [(32, channels, (3, 3))], name
            assert len([m for m in getattr(full_task, name).modules()
                        if isinstance(m, torch.nn.Conv2d)]) == 2
        assert _num_params(task.heatmap) == _num_params(full_task.heatmap)
    assert _num_params(head) < 0.35 * _num_params(full_head)


@pytest.mark.parametrize('rel', [
    'iabev/iabev_convnext-b_2key_512x1408_nus.py',
    'iabev/iabev_convnext-b_2key_640x1600_nus.py',
    'iabev/iabev_convnext-b_2key_512x1408_20e_cbgs_ema_nus.py',
    'iabev/iabev_convnext-b_2key_640x1600_20e_cbgs_ema_nus.py'])
def test_convnext_configs_use_the_r50_iabev_components(rel):
    ia, ref = _flat_config(rel), _flat_config(IABEV_R50)
    for prefix in ('model.depth_net', 'model.instance_parser', 'model.stereo',
                   'model.instance_depth_loss', 'model.view_transformer',
                   'model.bbox_head', 'model.depth_loss'):
        sub = {k: v for k, v in ia.items() if k.startswith(prefix)}
        sub_ref = {k: v for k, v in ref.items() if k.startswith(prefix)}
        assert sub == sub_ref, prefix
    assert ia['model.img_backbone.type'] == 'iabev.ConvNeXt'
    assert ia['model.img_backbone.arch'] == 'base'


@pytest.mark.parametrize('name', sorted(ABLATION_SWITCHES))
def test_ablation_sets_exactly_the_switches_of_its_row(name):
    phrase, expected = ABLATION_SWITCHES[name]
    first_line = (CONFIGS / ABLATIONS / name).read_text().splitlines()[0]
    assert phrase in first_line, first_line
    cfg = _load(ABLATIONS + name)
    assert cfg.model.type == 'iabev.IABEV'
    assert switches(cfg) == expected
    # nothing but the switches differs from the full IA-BEV R50 config
    changed = _differing(_flat_config(ABLATIONS + name),
                         _flat_config(IABEV_R50))
    outside = {k for k in changed if not k.startswith(SWITCH_KEYS)}
    assert not outside, sorted(outside)
    if expected[1] is None:   # no stereo: no stereo features either
        assert cfg.model.stereo is None


def test_ablations_cover_the_paper_tables():
    rows = {switches(_load(ABLATIONS + n)) for n in ABLATION_SWITCHES}
    # Table 5 rounds 0-3 over SBL only; Table 4's five SPM designs
    assert {r[1] for r in rows if r[0] == 'shared' and r[2]} == {0, 1, 2, 3}
    assert {(r[0], r[3], r[4]) for r in rows if r[1] is None} == {
        ('shared', None, None), ('parallel', None, None),
        ('category', None, None), ('category', 0.5, 0.0),
        ('category', 0.5, 2.0)}


CPU_ABLATIONS = {
    'synthetic_cpu/iabev_r18_synthetic_cpu_spm_only.py':
        ('Table 3 on the demo world, row 2: SPM only',
         ('category', None, False, 0.5, 2.0)),
    'synthetic_cpu/iabev_r18_synthetic_cpu_sbl_only.py':
        ('Table 3 on the demo world, row 3: SBL only',
         ('shared', 2, True, None, None)),
    # Table 4 / Table 5 on the demo world (the rows of ABLATION_SWITCHES)
    **{f'synthetic_cpu/iabev_r18_synthetic_cpu_{name[len("iabev_r50_"):]}':
       (phrase.replace('Table 4', 'Table 4 on the demo world')
        .replace('Table 5:', 'Table 5 on the demo world:'), row)
       for name, (phrase, row) in ABLATION_SWITCHES.items()
       if name.startswith(('iabev_r50_spm', 'iabev_r50_sbl_rounds'))
       and name != 'iabev_r50_spm_only.py'},
}


@pytest.mark.parametrize('name', sorted(CPU_ABLATIONS))
def test_cpu_ablation_changes_only_its_switches(name):
    phrase, expected = CPU_ABLATIONS[name]
    assert phrase in (CONFIGS / ABLATIONS / name).read_text().splitlines()[0]
    cfg = _load(ABLATIONS + name)
    assert switches(cfg) == expected
    changed = _differing(_flat_config(ABLATIONS + name),
                         _flat_config('iabev/iabev_r18_2key_synthetic_cpu.py'))
    outside = {k for k in changed if not k.startswith(SWITCH_KEYS)}
    assert not outside, sorted(outside)
