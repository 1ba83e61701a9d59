"""The fidelity protocol: the paper's ablation tables (Table 3: SPM / SBL on
BEVDepth; Table 4: the SPM designs; Table 5: SBL rounds; and the readings of
docs/readings.md) on a synthetic world, from a common warm start, at equal
budget, over several seeds.

``iabev ablate`` runs :func:`run_ablation`:

1. **Worlds.**  A *pre-training* world and an *evaluation* world, rendered
   from their own generation parameters (seed, scenes, samples per scene):
   the warm start never sees the evaluation world.
2. **Warm start.**  BEVDepth (its CPU config and schedule) is trained on the
   pre-training world once; the checkpoint is cached under the pre-training
   world's folder (with a ``warm_start.json`` record), so later runs, of any
   mode and arm group, reuse it.
3. **Arms.**  An arm is a config, or a config plus cfg overrides (a
   variant).  Named groups (:data:`GROUPS`): ``table3`` (default:
   ``baseline`` = BEVDepth, ``spm_only``, ``sbl_only``, ``iabev``),
   ``table4`` (the SPM rows #1-#5), ``table5`` (SBL rounds 0-3) and
   ``readings`` (IA-BEV with its default readings and with each non-default
   one).  Every arm starts from the warm-start checkpoint (``load_from``;
   IA-BEV loads every BEVDepth weight, the SPM decoders are zero-initialised
   residuals, so every arm starts exactly where BEVDepth does) and trains
   ``iters`` iterations with the same batch, learning rate and schedule, once
   per seed.
4. **Evaluation.**  Each run is evaluated once, after training:

   * mode ``'final'`` (default): fine-tuned on the evaluation world's train
     split, evaluated on its val split.  No default is chosen on these
     numbers.
   * mode ``'select'`` (``select=True``): the *selection split*.  The last
     ``holdout_scenes`` train scenes (by name) are held out: every arm
     fine-tunes on the other train scenes (``nuscenes_infos_train_fit_hN.pkl``)
     and is evaluated on the held-out ones
     (``nuscenes_infos_train_holdout_hN.pkl``), both written into the world's
     folder from ``nuscenes_infos_train.pkl`` (:func:`write_selection_split`).
     Val is never loaded, so readings and designs can be chosen on these
     numbers and the final table stays untouched by the choice.  A select
     run has its own work dir, state and result file (``fidelity_select*``)
     and refuses a work dir or result file of the other mode.

   Both metrics read their ground truth from what the test dataloader and
   evaluator are pointed at: the detection metric (numpy backend, the one
   the CPU configs use) takes its GT boxes from the evaluator's ``ann_file``
   infos, the depth metric its LiDAR depth from the test samples' pipeline.
5. **Gradient diagnostics.**  Every run carries a
   :class:`~iabev_plugin.engine.diagnostics.GradientDiagnosticsHook` every
   ``max(1, iters // 4)`` iterations (and at iteration 1); its
   :func:`~iabev_plugin.engine.diagnostics.summarize` is kept per run.

Progress is printed per run; every finished run is written to
``work_dir/ablation_state.json`` at once, so an interrupted ablation resumes
where it stopped (a run interrupted midway is trained again).  The result
(``out``) holds, per arm, the lists over seeds of ``NDS``, ``mAP``,
``AbsRel`` and ``fg_AbsRel`` under ``arms.<name>``, the wall-clock training
seconds, the gradient diagnostics of every seed, and the protocol (mode,
split, worlds, iterations, seeds, arms, readings of the paper).
"""
from __future__ import annotations

import copy
import json
import os.path as osp
import pickle
import re
import statistics
from pathlib import Path
from typing import (Any, Dict, List, Mapping, Optional, Sequence, Tuple,
                    Union)

from iabev_plugin.utils import atomic_paths, atomic_write

# An arm: a config path, or dict(config=PATH, cfg_options={KEY: VALUE}).
ArmSpec = Union[str, Dict[str, Any]]

BASELINE_CONFIG = ('configs/bevdepth/'
                   'bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py')
IABEV_CONFIG = ('configs/iabev/'
                'iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py')
_CPU_ABLATIONS = 'configs/iabev/ablations/synthetic_cpu/'


def _cpu_ablation(name: str) -> str:
    """The CPU ablation config of arm ``name`` (``'spm1_shared'`` ->
    ``.../iabev-2key-spm1-shared_r18_secondfpn_1xb2-1000it_synthetic-cpu.py``;
    the old ``iabev_r18_synthetic_cpu_<name>.py`` files are aliases)."""
    return (_CPU_ABLATIONS + f"iabev-2key-{name.replace('_', '-')}"
            '_r18_secondfpn_1xb2-1000it_synthetic-cpu.py')


# Table 3 (the default group)
ARMS: Dict[str, ArmSpec] = {
    'baseline': BASELINE_CONFIG,
    'spm_only': _cpu_ablation('spm_only'),
    'sbl_only': _cpu_ablation('sbl_only'),
    'iabev': IABEV_CONFIG,
}
# Table 4: #1 the shared decoder only (= BEVDepth's DepthNet, no stereo, no
# instance loss: the baseline), #2 parallel decoders (PD), #3 category
# decoders (CD), #4 CD + L_abs, #5 CD + L_abs + L_rel (= SPM only)
TABLE4_ARMS: Dict[str, ArmSpec] = {
    name: _cpu_ablation(name)
    for name in ('spm1_shared', 'spm2_parallel', 'spm3_category',
                 'spm4_category_abs', 'spm5_category_abs_rel')}
# Table 5: SBL only with 0-3 rounds (0: the stereo module matches nothing and
# adds zero logits, i.e. the baseline without stereo matching; 2 = SBL only)
TABLE5_ARMS: Dict[str, ArmSpec] = {
    f'sbl_rounds{r}': _cpu_ablation(f'sbl_rounds{r}') for r in range(4)}


def variant(config: str, **cfg_options: Any) -> Dict[str, Any]:
    """An arm that is ``config`` with the dotted ``cfg_options`` applied."""
    return dict(config=config, cfg_options=dict(cfg_options))


# IA-BEV with its default readings (the reference row) and with each
# non-default reading of docs/readings.md
READING_ARMS: Dict[str, ArmSpec] = {
    'iabev': IABEV_CONFIG,
    'fusion_prob_sum': variant(IABEV_CONFIG,
                               **{'model.stereo_fusion': 'prob_sum'}),
    'fusion_logit_sum': variant(IABEV_CONFIG,
                                **{'model.stereo_fusion': 'logit_sum'}),
    # the configs' L_rel is 'instance_offset' (chosen on held-out scenes,
    # docs/readings.md); the printed formula is the alternative now
    'rel_as_printed': variant(
        IABEV_CONFIG,
        **{'model.instance_depth_loss.rel_reading': 'as_printed'}),
    'loss_unit_bin': variant(IABEV_CONFIG,
                             **{'model.instance_depth_loss.unit': 'bin'}),
    'sigma_step': variant(IABEV_CONFIG, **{'model.stereo.sigma_unit': 'step'}),
    'stereo_both_frames': variant(IABEV_CONFIG,
                                  **{'model.stereo_frames': 'both'}),
    'cost_cell_mean': variant(IABEV_CONFIG,
                              **{'model.stereo.cost_sampling': 'cell_mean'}),
}
GROUPS: Dict[str, Dict[str, ArmSpec]] = {
    'table3': ARMS, 'table4': TABLE4_ARMS, 'table5': TABLE5_ARMS,
    'readings': READING_ARMS}
# every named arm (a name means the same arm in every group)
ALL_ARMS: Dict[str, ArmSpec] = {name: spec for group in GROUPS.values()
                                for name, spec in group.items()}

PRETRAIN_WORLD = dict(seed=23, num_scenes=10, samples_per_scene=20,
                      image_size=(128, 352))
EVAL_WORLD = dict(seed=0, num_scenes=10, samples_per_scene=20,
                  image_size=(128, 352))
METRICS = {'NDS': 'NuScenes/NDS', 'mAP': 'NuScenes/mAP',
           'AbsRel': 'depth/AbsRel', 'fg_AbsRel': 'depth/fg_AbsRel'}
MODES = ('final', 'select')
HOLDOUT_SCENES = 2         # default of the selection split
TRAIN_INFO = 'nuscenes_infos_train.pkl'
WARM_START_RECORD = 'warm_start.json'
# bars of the plot: the first four are the Table 3 colours of earlier plots
_COLOURS = ['#888888', '#4c72b0', '#55a868', '#c44e52', '#8172b2', '#ccb974',
            '#64b5cd', '#da8bc3', '#8c8c8c', '#937860', '#dd8452', '#1f77b4']


def moving_share_tag(share: Any) -> str:
    """Folder-name tag of a moving share: the preset's name, or the
    ``class=share`` pairs of a dict (sorted by class)."""
    if isinstance(share, str):
        return share
    return '-'.join(f'{k}{float(v):g}' for k, v in sorted(dict(share).items()))


def world_root(base: str, world: Dict[str, Any]) -> str:
    """The folder of a world, named by its generation parameters (a world
    with a ``moving_share`` gets it in the name: ``..._ms-nuscenes-mini``)."""
    h, w = world['image_size']
    name = (f"synthetic_s{world['seed']}_{world['num_scenes']}x"
            f"{world['samples_per_scene']}_{h}x{w}")
    if world.get('moving_share') is not None:
        name += f"_ms-{moving_share_tag(world['moving_share'])}"
    return osp.join(base, name)


def ensure_moving_share_world(root: str, world: Dict[str, Any],
                              progress: bool = True) -> None:
    """Render the world with its ``moving_share`` (a preset name or
    ``{class: share}``) and write its infos unless they are there; a folder
    holding a world of other parameters is refused."""
    from iabev_plugin.datasets.converters import create_nuscenes_infos
    from iabev_plugin.datasets.synthetic import make_synthetic_world
    from iabev_plugin.datasets.synthetic.moving_share import \
        resolve_moving_share
    from iabev_plugin.utils.validation import read_json
    meta_path = Path(root) / 'synthetic_world.json'
    shares = resolve_moving_share(world['moving_share'])
    version = 'v1.0-trainval'
    if meta_path.is_file():
        meta = read_json(meta_path, 'synthetic world file')
        wanted = dict(seed=world['seed'], num_scenes=world['num_scenes'],
                      samples_per_scene=world['samples_per_scene'],
                      image_size=[int(v) for v in world['image_size']],
                      moving_share=shares)
        differ = {k: (meta.get(k), v) for k, v in wanted.items()
                  if not isinstance(meta, dict) or meta.get(k) != v}
        if differ:
            raise ValueError(f'{root} holds a synthetic world of other '
                             f'parameters: {differ}; remove it or pick '
                             'another --data-dir')
    else:
        print(f'[ablate] rendering {root} (moving share '
              f'{moving_share_tag(world["moving_share"])}) ...', flush=True)
        make_synthetic_world(root, num_scenes=world['num_scenes'],
                             samples_per_scene=world['samples_per_scene'],
                             image_size=tuple(world['image_size']),
                             seed=world['seed'], version=version,
                             progress=progress,
                             moving_share=world['moving_share'])
    if not all((Path(root) / f'nuscenes_infos_{s}.pkl').is_file()
               for s in ('train', 'val')):
        create_nuscenes_infos(root, version, root, progress=progress)


# ------------------------------------------------------------------- arms
def arm_config(spec: ArmSpec) -> Tuple[str, Dict[str, Any]]:
    """``(config, cfg_options)`` of an arm."""
    if isinstance(spec, str):
        return spec, {}
    if isinstance(spec, Mapping) and isinstance(spec.get('config'), str) \
            and set(spec) <= {'config', 'cfg_options'} and \
            isinstance(spec.get('cfg_options') or {}, Mapping):
        return spec['config'], dict(spec.get('cfg_options') or {})
    raise ValueError('ablate: an arm is a config path or dict(config=PATH, '
                     f'cfg_options={{KEY: VALUE}}), got {spec!r}')


# An old config name kept for one release (README, "Config names"): a file
# whose only statement inherits the renamed config next to it.
_ALIAS_MARK = '# ALIAS (old name'
_ALIAS_BASE = re.compile(r"^_base_ = \['\./(?P<target>[^']+)'\]$", re.M)


def canonical_config(path: Any) -> Any:
    """The config an old-name alias stands for (the same path form: an alias
    ``configs/iabev/iabev_r18_2key_synthetic_cpu.py`` ->
    ``configs/iabev/iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py``);
    anything else, or a file that cannot be read, unchanged.  State and
    cache records written under the old names still match their runs."""
    if not isinstance(path, str):
        return path
    from iabev_plugin.utils.packaged_configs import resolve_config_path
    try:
        with open(resolve_config_path(path)) as f:
            text = f.read()
    except (OSError, ValueError):
        return path
    match = _ALIAS_BASE.search(text) if _ALIAS_MARK in text else None
    return osp.join(osp.dirname(path), match['target']) if match else path


def _canonical_arm(spec: Any) -> Any:
    if isinstance(spec, Mapping) and 'config' in spec:
        return dict(spec, config=canonical_config(spec['config']))
    return canonical_config(spec)


def _canonical_protocol(protocol: Mapping[str, Any]) -> Dict[str, Any]:
    """``protocol`` with every config path an alias stands for replaced by
    its target (what two protocols are compared by)."""
    out = dict(protocol)
    if isinstance(out.get('arms'), Mapping):
        out['arms'] = {k: _canonical_arm(v) for k, v in out['arms'].items()}
    if 'warm_start_config' in out:
        out['warm_start_config'] = canonical_config(out['warm_start_config'])
    return out


def _label_of(arms: Dict[str, ArmSpec]) -> str:
    """The first group that holds all of ``arms`` (same specs), else
    ``'custom'``; names the default work dir and result file."""
    for name, group in GROUPS.items():
        if all(group.get(a) == s for a, s in arms.items()):
            return name
    return 'custom'


def resolve_arms(arms: Union[None, str, Sequence[str], Mapping[str, ArmSpec]]
                 ) -> Tuple[str, Dict[str, ArmSpec]]:
    """``(label, name -> arm)`` of group names and arm names (in order,
    groups expanded, repeats once), of a ``name -> arm`` mapping, or of None
    (``table3``).

    Raises:
        ValueError: an unknown group or arm name (the message lists both), a
            malformed arm, nothing selected.
    """
    if arms is None:
        return 'table3', dict(ARMS)
    if isinstance(arms, Mapping):
        out = dict(arms)
        for spec in out.values():
            arm_config(spec)
    else:
        tokens = [arms] if isinstance(arms, str) else list(arms)
        out = {}
        for token in tokens:
            if token in GROUPS:
                out.update(GROUPS[token])
            elif token in ALL_ARMS:
                out[token] = ALL_ARMS[token]
            else:
                raise ValueError(
                    f'--arms: unknown {token!r}; expected a group '
                    f'({", ".join(GROUPS)}) or arm names '
                    f'({", ".join(ALL_ARMS)})')
        if len(tokens) == 1 and tokens[0] in GROUPS:
            return tokens[0], out
    if not out:
        raise ValueError('--arms: give at least one group or arm')
    return _label_of(out), out


def default_paths(label: str = 'table3', select: bool = False
                  ) -> Tuple[str, str]:
    """``(out, work_dir)`` of a group and mode: ``fidelity.json`` /
    ``work_dirs/ablate`` for the final Table 3, with ``_select`` and
    ``_<group>`` suffixes otherwise."""
    suffix = ('_select' if select else '') + \
        ('' if label == 'table3' else f'_{label}')
    return (f'benchmarks/results/fidelity{suffix}.json',
            f'work_dirs/ablate{suffix}')


def _check_arm(name: str, spec: ArmSpec,
               cfg_options: Optional[Dict[str, Any]],
               parsed: Optional[Dict[str, Any]] = None) -> None:
    """The arm's config exists and parses, and its overrides (and the
    common ones) name keys it has: before hours of training, not after.
    ``parsed``: config path -> parsed config, shared by the arms of a run."""
    from iabev_plugin.utils.config import check_overrides, read_config
    from iabev_plugin.utils.validation import check_input_file
    config, options = arm_config(spec)
    parsed = {} if parsed is None else parsed
    if config not in parsed:
        check_input_file(config, f'config of arm {name}')
        parsed[config] = read_config(config)
    cfg = parsed[config]
    try:
        check_overrides(cfg, {**options, **(cfg_options or {})})
    except KeyError as err:
        raise KeyError(f'arm {name} ({config}): {err.args[0]}') from err


# ----------------------------------------------------- the selection split
def scene_split(infos: Mapping[str, Any], holdout_scenes: int,
                name: str = TRAIN_INFO) -> Tuple[List[str], List[str]]:
    """``(fit scenes, held-out scenes)`` of an info file: its scenes sorted
    by name, the last ``holdout_scenes`` held out.

    Raises:
        ValueError: ``holdout_scenes`` < 1, or it leaves no scene to fit.
    """
    scenes = sorted({info['scene_name'] for info in infos['data_list']})
    if len(scenes) < 2:
        raise ValueError(
            f'--holdout-scenes {holdout_scenes}: {name} holds {len(scenes)} '
            'train scene(s); a selection split needs at least 2 (one held '
            'out, one left to fine-tune on)')
    if isinstance(holdout_scenes, bool) or \
            not isinstance(holdout_scenes, int) or \
            not 1 <= holdout_scenes < len(scenes):
        raise ValueError(
            f'--holdout-scenes {holdout_scenes}: {name} holds {len(scenes)} '
            f'train scenes; expected 1 .. {len(scenes) - 1} held-out scenes '
            '(at least one must be left to fine-tune on)')
    k = len(scenes) - holdout_scenes
    return scenes[:k], scenes[k:]


def subset_infos(infos: Mapping[str, Any], scenes: Sequence[str], role: str,
                 source: str = TRAIN_INFO) -> Dict[str, Any]:
    """The infos of whole ``scenes`` (file order kept), re-indexed:
    ``sample_idx`` and ``prev_idx`` point into the subset; ``metainfo`` gains
    ``subset = dict(source, role, scenes)``.

    Raises:
        ValueError: a sample's previous key frame is not in the subset (its
            scene is split across files).
    """
    keep = set(scenes)
    data_list = infos['data_list']
    chosen = [i for i, info in enumerate(data_list)
              if info['scene_name'] in keep]
    new_index = {old: new for new, old in enumerate(chosen)}
    out = []
    for new, old in enumerate(chosen):
        info = copy.deepcopy(data_list[old])
        info['sample_idx'] = new
        prev = info['prev_idx']
        if prev != -1:
            if prev not in new_index:
                raise ValueError(
                    f'{source}: data_list[{old}] (scene {info["scene_name"]}) '
                    f'has its previous key frame data_list[{prev}] outside '
                    f'the {role} scenes')
            info['prev_idx'] = new_index[prev]
        out.append(info)
    metainfo = dict(infos['metainfo'],
                    subset=dict(source=source, role=role, scenes=list(scenes)))
    return {'metainfo': metainfo, 'data_list': out}


def split_files(holdout_scenes: int) -> Tuple[str, str]:
    """``(fit, holdout)`` info file names of a split of ``holdout_scenes``
    (named by the count, so that selection runs of two counts on one world
    never rewrite each other's files)."""
    return (f'nuscenes_infos_train_fit_h{int(holdout_scenes)}.pkl',
            f'nuscenes_infos_train_holdout_h{int(holdout_scenes)}.pkl')


def write_selection_split(root: str, holdout_scenes: int = HOLDOUT_SCENES
                          ) -> Dict[str, Any]:
    """Write the fit and holdout info files (:func:`split_files`) into the
    world folder ``root`` from its :data:`TRAIN_INFO` (:func:`scene_split`);
    both renamed together, and left untouched when they already hold this
    split.

    Returns:
        the split: file names (relative to ``root``), scene names and sample
        counts of both parts.
    """
    from iabev_plugin.datasets.converters.infos import load_infos
    train_path = Path(root) / TRAIN_INFO
    infos = load_infos(train_path)
    fit, holdout = scene_split(infos, holdout_scenes, str(train_path))
    fit_file, holdout_file = split_files(holdout_scenes)
    parts = {fit_file: subset_infos(infos, fit, 'fit'),
             holdout_file: subset_infos(infos, holdout, 'holdout')}
    blobs = {n: pickle.dumps(p, protocol=pickle.HIGHEST_PROTOCOL)
             for n, p in parts.items()}
    paths = [Path(root) / n for n in parts]
    if not all(p.is_file() and p.read_bytes() == blobs[p.name]
               for p in paths):
        with atomic_paths(paths) as tmps:
            for tmp, path in zip(tmps, paths):
                tmp.write_bytes(blobs[path.name])
    return dict(source=TRAIN_INFO, fit_file=fit_file,
                holdout_file=holdout_file,
                num_holdout_scenes=int(holdout_scenes), fit_scenes=fit,
                holdout_scenes=holdout,
                fit_samples=len(parts[fit_file]['data_list']),
                holdout_samples=len(parts[holdout_file]['data_list']))


def _dataset_of(loader: Any, key: str) -> Any:
    """The dataset dict of a dataloader config that holds the ``ann_file``
    (through wrappers such as CBGS)."""
    ds = loader.get('dataset') if isinstance(loader, Mapping) else None
    while isinstance(ds, Mapping) and 'ann_file' not in ds and \
            isinstance(ds.get('dataset'), Mapping):
        ds = ds['dataset']
    if not isinstance(ds, Mapping) or 'ann_file' not in ds:
        raise KeyError(f'{key}: no dataset with an ann_file to point at the '
                       'selection split')
    return ds


def point_ann_files(cfg: Any, data_root: str, train: Optional[str] = None,
                    test: Optional[str] = None) -> None:
    """Fine-tune on ``train`` and evaluate on ``test`` (info files relative to
    ``data_root``): ``train`` -> the train dataloader's dataset; ``test`` ->
    the val and test dataloaders' datasets and every val / test evaluator
    that has an ``ann_file`` (the detection metric's GT)."""
    root = data_root.rstrip('/') + '/'
    if train is not None:
        _dataset_of(cfg.train_dataloader, 'train_dataloader').ann_file = train
    if test is None:
        return
    for key in ('val_dataloader', 'test_dataloader'):
        if cfg.get(key):
            _dataset_of(cfg[key], key).ann_file = test
    for key in ('val_evaluator', 'test_evaluator'):
        evaluators = cfg.get(key)
        if not evaluators:
            continue
        for ev in (evaluators if isinstance(evaluators, (list, tuple))
                   else [evaluators]):
            if not isinstance(ev, Mapping):
                continue
            if ev.get('backend') == 'devkit':
                # the devkit reads its GT from the database by split name
                # (eval_set), not from the ann_file: it would score val
                raise ValueError(
                    f'{key}: {ev.get("type")} with backend=\'devkit\' takes '
                    "its GT by split name (eval_set), so it cannot score the "
                    "held-out train scenes; use backend='numpy' (GT from the "
                    'ann_file) for --select')
            if 'ann_file' in ev:
                ev['ann_file'] = root + test


# ------------------------------------------------------------------- runs
def grad_interval(iters: int) -> int:
    """Interval of the gradient diagnostics of a run of ``iters``."""
    return max(1, int(iters) // 4)


def _train_and_test(config: str, work_dir: str, data_root: str, seed: int,
                    iters: Optional[int], load_from: Optional[str],
                    cfg_options: Optional[Dict[str, Any]] = None,
                    ann_files: Optional[Dict[str, str]] = None
                    ) -> Dict[str, Any]:
    """Train ``config`` (``iters`` iterations with the fine-tuning schedule,
    or its own schedule when None), test once; metrics, timings, sample
    counts, readings, gradient diagnostics and the thread count.

    ``ann_files``: ``dict(train=..., test=...)`` info files relative to
    ``data_root`` (:func:`point_ann_files`); None keeps the config's (train
    / val).
    """
    from iabev_plugin.apis.training import train_then_test

    def prepare(cfg):
        if ann_files:
            point_ann_files(cfg, data_root, ann_files.get('train'),
                            ann_files.get('test'))

    runner, result = train_then_test(
        config, work_dir, data_root, seed=seed, iters=iters,
        load_from=load_from, cfg_options=cfg_options, prepare=prepare,
        grad_diagnostics_interval=lambda max_iters: grad_interval(max_iters))
    result.update(train_samples=len(runner.train_dataloader.dataset),
                  test_samples=len(runner.test_dataloader.dataset),
                  readings=_readings(runner.cfg), levers=_levers(runner.cfg))
    return result


def _readings(cfg) -> Dict[str, Any]:
    """The paper readings a model config uses (docs/readings.md)."""
    model = cfg.model
    stereo = model.get('stereo') or {}
    inst = model.get('instance_depth_loss') or {}
    parser = model.get('instance_parser') or {}
    return dict(
        stereo_fusion=model.get('stereo_fusion', 'product') if stereo else None,
        sigma_unit=stereo.get('sigma_unit', 'metre') if stereo else None,
        cost=stereo.get('cost', 'group_correlation') if stereo else None,
        cost_sampling=stereo.get('cost_sampling', 'centre') if stereo else None,
        stereo_frames=model.get('stereo_frames', 'current') if stereo else None,
        rel_reading=inst.get('rel_reading', 'as_printed') if inst else None,
        loss_unit=inst.get('unit', 'metre') if inst else None,
        loss_weights=[inst.get('loss_abs_weight'), inst.get('loss_rel_weight')]
        if inst else None,
        overlap=parser.get('overlap', 'box_bottom') if parser else None)


def _levers(cfg) -> Dict[str, Any]:
    """The issue-20 switches a model config uses (all off in the shipped
    configs but the ``*_matcher`` one; docs/readings.md)."""
    model = cfg.model
    stereo = model.get('stereo') or {}
    inst = model.get('instance_depth_loss') or {}
    depth = model.get('depth_net') or {}
    return dict(
        stereo_loss=(model.get('stereo_loss') or {}).get('loss_weight')
        if model.get('stereo_loss') else None,
        stereo_moving_speed=model.get('stereo_moving_speed'),
        joint_frame_encoding=bool(model.get('joint_frame_encoding', False)),
        min_baseline=stereo.get('min_baseline', 0.0) if stereo else None,
        hypothesis_spacing=stereo.get('hypothesis_spacing', 'uniform')
        if stereo else None,
        num_hypotheses=list(stereo.get('num_hypotheses', [])) or None,
        normalize=bool(stereo.get('normalize', False)) if stereo else None,
        loss_penalty=inst.get('penalty', 'square') if inst else None,
        instance_grad_stop=depth.get('instance_grad_stop', 'none')
        if depth.get('type') == 'StructuralPriorsDepthNet' else None,
        instance_loss_balance=(model.get('instance_loss_balance') or {}
                               ).get('ratio'))


def _checkpoint_exists(path: str) -> bool:
    return osp.isfile(path)


def _load_state(path: str) -> Dict[str, Any]:
    if not osp.isfile(path):
        return {}
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f'{path}: unreadable ablation state ({err}); delete '
                         'it to start the ablation again') from err


def _save_state(path: str, state: Dict[str, Any]) -> None:
    with atomic_write(path) as f:
        json.dump(state, f, indent=1)


def _mode_of(protocol: Mapping[str, Any]) -> str:
    # states and results written before the selection split are 'final'
    return protocol.get('mode', 'final')


def _check_out_mode(out: str, mode: str) -> None:
    """Refuse to overwrite a result file of the other mode (a select table
    must never replace, or be taken for, the final val table)."""
    if not osp.isfile(out):
        return
    try:
        with open(out) as f:
            old = json.load(f)
    except (OSError, ValueError):
        return                      # not a result file we can read: as before
    protocol = old.get('protocol') if isinstance(old, dict) else None
    if isinstance(protocol, dict) and _mode_of(protocol) != mode:
        raise ValueError(
            f'--out {out}: holds the {_mode_of(protocol)!r} table; a {mode!r} '
            'run writes its own result file (pick another --out)')


def _check_protocol(state_path: str, old: Optional[Mapping[str, Any]],
                    protocol: Mapping[str, Any]) -> None:
    """Refuse a work dir whose state holds runs of another protocol (of the
    other mode, or other worlds, arms, iterations, seeds, split, ...).
    ``protocol`` without ``split`` is compared without it (the split is only
    known once the world is rendered)."""
    if old is None:
        return
    old = dict(old, mode=_mode_of(old))
    if old['mode'] != protocol['mode']:
        raise ValueError(f'{state_path}: holds runs of the {old["mode"]!r} '
                         f'protocol; a {protocol["mode"]!r} run needs its own '
                         '--work-dir')
    # a run recorded under an old config name (an alias) is the same run
    old = _canonical_protocol(old)
    new = _canonical_protocol(json.loads(json.dumps(protocol)))
    if 'split' not in new:
        old.pop('split', None)
    if old != new:
        differ = sorted(k for k in set(old) | set(new)
                        if old.get(k) != new.get(k))
        raise ValueError(f'{state_path}: holds runs of another protocol '
                         f'(differs in {", ".join(differ)}: {old}); use '
                         'another --work-dir')


def _warm_start(warm_dir: str, config: str, pretrain_iters: Optional[int],
                pre_root: str, state: Dict[str, Any]) -> Dict[str, Any]:
    """The warm start: the state's, else the record cached in ``warm_dir``
    (written by any earlier ablation of this pre-training world), else
    trained now.  The record is (re)written so later runs find it."""
    record_path = osp.join(warm_dir, WARM_START_RECORD)
    wanted = dict(config=config, pretrain_iters=pretrain_iters)
    # a record of an old config name (an alias of ``config``) matches too
    warm = state.get('warm_start')
    if not (warm and _checkpoint_exists(warm['checkpoint'])):
        cached = _load_state(record_path)
        result = cached.get('result') if isinstance(cached, dict) else None
        if isinstance(result, dict) and 'checkpoint' in result and \
                canonical_config(cached.get('config')) == \
                canonical_config(config) and \
                cached.get('pretrain_iters') == pretrain_iters and \
                _checkpoint_exists(result['checkpoint']):
            warm = result
            print(f'[ablate] warm start: {warm["checkpoint"]} (cached)',
                  flush=True)
        else:
            print(f'[ablate] warm start: BEVDepth on {pre_root}', flush=True)
            # iters None: the BEVDepth CPU config's own schedule
            warm = _train_and_test(config, warm_dir, pre_root, seed=0,
                                   iters=pretrain_iters, load_from=None)
    if osp.abspath(warm['checkpoint']).startswith(osp.abspath(warm_dir)) \
            and not osp.isfile(record_path):
        _save_state(record_path, dict(wanted, result=warm))
    return warm


def summarize(runs: Dict[str, Dict[str, Any]], arms: Sequence[str],
              seeds: Sequence[int]) -> Dict[str, Dict[str, Any]]:
    """Per arm: the lists over seeds of every metric, their mean and sample
    std (0 for one seed), the training seconds and the gradient diagnostics
    (None for runs made before they were recorded)."""
    out: Dict[str, Dict[str, Any]] = {}
    for arm in arms:
        done = [runs[f'{arm}/seed{s}'] for s in seeds
                if f'{arm}/seed{s}' in runs]
        row: Dict[str, Any] = dict(seeds=[r['seed'] for r in done],
                                   train_seconds=[r['train_seconds']
                                                  for r in done])
        for name, key in METRICS.items():
            values = [r['metrics'][key] for r in done]
            row[name] = values
            row[f'{name}_mean'] = statistics.fmean(values) if values else None
            row[f'{name}_std'] = statistics.stdev(values) \
                if len(values) > 1 else 0.0
        row['grad_diagnostics'] = [r.get('grad_diagnostics') for r in done]
        out[arm] = row
    return out


def dominant_gradient(diag: Optional[Mapping[str, Any]]
                      ) -> Optional[Tuple[str, str, float]]:
    """``(loss, module group, mean norm)`` of the largest mean per-loss,
    per-group gradient norm of a :func:`diagnostics.summarize` result."""
    norms = (diag or {}).get('mean_grad_norm') or {}
    cells = [(loss, group, float(v)) for loss, row in norms.items()
             for group, v in row.items()]
    return max(cells, key=lambda c: c[2]) if cells else None


def format_table(arms: Dict[str, Dict[str, Any]],
                 caption: Optional[str] = None) -> str:
    """Markdown table: mean ± sample std over seeds; the clip factor and the
    largest gradient (loss -> module group) of the first seed."""
    lines = [caption, ''] if caption else []
    lines += ['| arm | seeds | NDS | mAP | AbsRel | fg AbsRel | train s '
              '| clip (seed 1) | largest grad (seed 1) |',
              '|---|---|---|---|---|---|---|---|---|']
    for name, row in arms.items():
        if not row['seeds']:
            continue
        cells = [f"{row[f'{m}_mean']:.4f} ± {row[f'{m}_std']:.4f}"
                 for m in METRICS]
        secs = statistics.fmean(row['train_seconds'])
        diag = (row.get('grad_diagnostics') or [None])[0]
        top = dominant_gradient(diag)
        clip = f"{diag['mean_clip_factor']:.3f}" \
            if diag and 'mean_clip_factor' in diag else '–'
        grad = f'{top[0]} → {top[1]} {top[2]:.3g}' if top else '–'
        lines.append(f"| {name} | {len(row['seeds'])} | " + ' | '.join(cells)
                     + f' | {secs:.0f} | {clip} | {grad} |')
    return '\n'.join(lines)


def plot(arms: Dict[str, Dict[str, Any]], path: str,
         title: Optional[str] = None) -> str:
    """Bars of the mean per arm with the seed spread (± sample std) and the
    single seeds as dots, one panel per metric; any number of arms."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    names = [n for n, r in arms.items() if r['seeds']]
    colours = [_COLOURS[i % len(_COLOURS)] for i in range(len(names))]
    panel_w = max(4.0, 1.0 + 0.55 * len(names))
    fig, axes = plt.subplots(1, len(METRICS),
                             figsize=(panel_w * len(METRICS), 3.4))
    rotation = 20 if len(names) <= 4 else 45
    for ax, metric in zip(axes, METRICS):
        means = [arms[n][f'{metric}_mean'] for n in names]
        stds = [arms[n][f'{metric}_std'] for n in names]
        ax.bar(range(len(names)), means, yerr=stds, capsize=4, color=colours)
        for i, n in enumerate(names):
            ax.plot([i] * len(arms[n][metric]), arms[n][metric], 'k.', ms=4)
        ax.set_xticks(range(len(names)), names, rotation=rotation,
                      ha='right' if rotation > 20 else 'center', fontsize=8)
        lower = ' (lower is better)' if 'AbsRel' in metric else ''
        ax.set_title(metric + lower, fontsize=10)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_write(path, mode='wb') as f:
        fig.savefig(f, format='png', dpi=110)
    plt.close(fig)
    return path


def run_ablation(out: Optional[str] = None,
                 work_dir: Optional[str] = None,
                 data_dir: str = 'data',
                 pretrain_world: Optional[Dict[str, Any]] = None,
                 eval_world: Optional[Dict[str, Any]] = None,
                 pretrain_iters: Optional[int] = None,
                 iters: int = 400,
                 seeds: Sequence[int] = (0, 1, 2),
                 arms: Union[None, str, Sequence[str],
                             Mapping[str, ArmSpec]] = None,
                 warm_start_config: str = BASELINE_CONFIG,
                 cfg_options: Optional[Dict[str, Any]] = None,
                 select: bool = False,
                 holdout_scenes: int = HOLDOUT_SCENES,
                 progress: bool = True,
                 moving_share: Any = None) -> Dict[str, Any]:
    """Run the protocol (module docstring); returns what it writes to ``out``.

    Args:
        out: result JSON; the table goes next to it as ``.md``, the plot as
            ``.png``.  Default :func:`default_paths` of the arms' group and
            the mode (``benchmarks/results/fidelity.json`` for the final
            Table 3, ``fidelity_select.json`` for its selection split, ...).
        work_dir: runs and the resumable state; default as ``out``
            (``work_dirs/ablate``, ``work_dirs/ablate_select``, ...).
        data_dir: where the worlds are rendered (and the warm start cached).
        pretrain_world, eval_world: generation parameters (``seed``,
            ``num_scenes``, ``samples_per_scene``, ``image_size``); defaults
            :data:`PRETRAIN_WORLD`, :data:`EVAL_WORLD`.
        pretrain_iters: warm-start iterations; None = the BEVDepth CPU
            config's own schedule.
        iters: fine-tuning iterations of every arm (equal budget).
        seeds: one run per arm and seed.
        arms: group / arm names, or ``name -> arm`` (:func:`resolve_arms`);
            default the ``table3`` group.
        warm_start_config: the BEVDepth config of the warm start.
        cfg_options: overrides applied to every arm (after the arm's own).
        select: the selection split (fine-tune on the train scenes minus
            ``holdout_scenes``, evaluate on those; never on val).
        holdout_scenes: held-out train scenes of ``select``.
        moving_share: the share of moving annotations per class of *both*
            worlds (each still its own seed): a preset name
            (``'nuscenes-mini'``) or ``{class: share}``
            (:mod:`iabev_plugin.datasets.synthetic.moving_share`); recorded
            in both worlds' parameters and folder names.  None: the worlds'
            own shares (and the world dicts stay as before).
    """
    from iabev_plugin.apis.demo import ensure_synthetic_dataset
    from iabev_plugin.utils.validation import (check_input_file,
                                               check_output_dir,
                                               check_output_file)
    mode = 'select' if select else 'final'
    label, arms = resolve_arms(arms)
    default_out, default_work = default_paths(label, select)
    out = default_out if out is None else out
    work_dir = default_work if work_dir is None else work_dir
    check_output_file(out, '--out')
    check_output_dir(work_dir, '--work-dir')
    check_output_dir(data_dir, '--data-dir')
    pre = dict(PRETRAIN_WORLD, **(pretrain_world or {}))
    ev = dict(EVAL_WORLD, **(eval_world or {}))
    if moving_share is not None:
        from iabev_plugin.datasets.synthetic.moving_share import \
            resolve_moving_share
        resolve_moving_share(moving_share, '--moving-share')  # fails early
        share = moving_share if isinstance(moving_share, str) \
            else dict(moving_share)
        pre['moving_share'] = ev['moving_share'] = share
    if (pre['seed'], pre['num_scenes']) == (ev['seed'], ev['num_scenes']):
        raise ValueError('ablate: the pre-training world must differ from the '
                         f'evaluation world (both seed {ev["seed"]})')
    if iters < 1:
        raise ValueError(f'ablate: --iters must be >= 1, got {iters}')
    if not seeds:
        raise ValueError('ablate: --seeds: give at least one seed')
    if select and (isinstance(holdout_scenes, bool) or
                   not isinstance(holdout_scenes, int) or holdout_scenes < 1):
        raise ValueError(f'ablate: --holdout-scenes must be >= 1, got '
                         f'{holdout_scenes}')
    check_input_file(warm_start_config, 'config of the warm start')
    parsed: Dict[str, Any] = {}
    for name, spec in arms.items():
        _check_arm(name, spec, cfg_options, parsed)
    _check_out_mode(out, mode)
    seeds = [int(s) for s in seeds]
    pre_root, ev_root = world_root(data_dir, pre), world_root(data_dir, ev)
    state_path = osp.join(work_dir, 'ablation_state.json')
    state = _load_state(state_path)
    old = state.get('protocol')

    protocol: Dict[str, Any] = dict(
        mode=mode, pretrain_world=pre, eval_world=ev,
        pretrain_iters=pretrain_iters, iters=iters, seeds=seeds, arms=arms,
        warm_start_config=warm_start_config, cfg_options=cfg_options or {})
    _check_protocol(state_path, old, protocol)      # before any rendering

    def ensure(root: str, world: Dict[str, Any]) -> None:
        if world.get('moving_share') is not None:
            ensure_moving_share_world(root, world, progress)
            return
        ensure_synthetic_dataset(root, world['num_scenes'],
                                 world['samples_per_scene'],
                                 world['image_size'], world['seed'], progress)
    # the evaluation world and its split first: a split that cannot be made
    # fails before the pre-training world is rendered
    ensure(ev_root, ev)
    ann_files = None
    if select:
        split = write_selection_split(ev_root, holdout_scenes)
        protocol['split'] = split
        _check_protocol(state_path, old, protocol)
        ann_files = dict(train=split['fit_file'], test=split['holdout_file'])
        print(f'[ablate] selection split of {ev_root}: fine-tune on '
              f'{split["fit_samples"]} samples of {split["fit_scenes"]}, '
              f'evaluate on {split["holdout_samples"]} of '
              f'{split["holdout_scenes"]} (never on val)', flush=True)
    ensure(pre_root, pre)
    Path(work_dir).mkdir(parents=True, exist_ok=True)
    state['protocol'] = protocol
    runs: Dict[str, Any] = state.setdefault('runs', {})

    warm_dir = osp.join(pre_root, 'warm_start_bevdepth'
                        + (f'_{pretrain_iters}' if pretrain_iters else ''))
    warm = _warm_start(warm_dir, warm_start_config, pretrain_iters, pre_root,
                       state)
    if state.get('warm_start') != warm:
        state['warm_start'] = warm
        _save_state(state_path, state)
    total = len(arms) * len(seeds)
    for i, (arm, seed) in enumerate((a, s) for s in seeds for a in arms):
        key = f'{arm}/seed{seed}'
        if key in runs:
            continue
        config, options = arm_config(arms[arm])
        print(f'[ablate] run {i + 1}/{total} ({mode}): {arm}, seed {seed}, '
              f'{iters} iterations from {warm["checkpoint"]}', flush=True)
        result = _train_and_test(config, osp.join(work_dir, arm,
                                                  f'seed{seed}'),
                                 ev_root, seed, iters, warm['checkpoint'],
                                 {**options, **(cfg_options or {})} or None,
                                 ann_files=ann_files)
        result.update(arm=arm, seed=seed)
        runs[key] = result
        _save_state(state_path, state)
        _write_outputs(out, protocol, state, arms, seeds)
        m = result['metrics']
        print(f'[ablate] {key}: NDS {m[METRICS["NDS"]]:.4f}, mAP '
              f'{m[METRICS["mAP"]]:.4f}, fg AbsRel '
              f'{m[METRICS["fg_AbsRel"]]:.4f} '
              f'({result["train_seconds"]:.0f} s)', flush=True)

    result = _write_outputs(out, protocol, state, arms, seeds)
    print('\n' + format_table(result['arms'], _caption(protocol)), flush=True)
    return result


def _caption(protocol: Mapping[str, Any]) -> Optional[str]:
    """The table's first line in select mode (None in final mode: the final
    table stays as it was)."""
    if _mode_of(protocol) != 'select':
        return None
    split = protocol['split']
    return (f"Selection split (not val): fine-tuned on train scenes "
            f"{', '.join(split['fit_scenes'])} ({split['fit_samples']} "
            f"samples), evaluated on held-out train scenes "
            f"{', '.join(split['holdout_scenes'])} "
            f"({split['holdout_samples']} samples).")


def _write_outputs(out: str, protocol: Dict[str, Any], state: Dict[str, Any],
                   arms: Dict[str, ArmSpec], seeds: Sequence[int]
                   ) -> Dict[str, Any]:
    """The result JSON, table and plot of the runs finished so far (written
    after every run, so a partial ablation is readable too)."""
    runs, warm = state.get('runs', {}), state['warm_start']
    summary = summarize(runs, list(arms), seeds)
    readings = {arm: runs[f'{arm}/seed{s}']['readings']
                for arm in arms for s in seeds[:1] if f'{arm}/seed{s}' in runs}
    result = dict(protocol=protocol, readings=readings,
                  complete=len(runs) == len(arms) * len(seeds),
                  warm_start=dict(metrics=warm['metrics'],
                                  train_seconds=warm['train_seconds'],
                                  grad_diagnostics=warm.get(
                                      'grad_diagnostics')),
                  arms=summary,
                  # per run: which loss drives which module group, and the
                  # intra-op thread count it trained with
                  grad_diagnostics={k: r.get('grad_diagnostics')
                                    for k, r in runs.items()},
                  cpu_threads={k: r.get('cpu_threads')
                               for k, r in runs.items()})
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as f:
        json.dump(result, f, indent=1)
    caption = _caption(protocol)
    with atomic_write(osp.splitext(out)[0] + '.md') as f:
        f.write(format_table(summary, caption) + '\n')
    if runs:
        plot(summary, osp.splitext(out)[0] + '.png',
             'selection split (held-out train scenes)' if caption else None)
    return result
