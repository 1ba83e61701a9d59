"""The demo: render the synthetic worlds, train, evaluate, draw.

``iabev demo`` (``make demo``) runs :func:`run_demo`, by default the fidelity
protocol (``iabev ablate``) in miniature: it renders a small synthetic
nuScenes world (the demo world) and a second one of another seed (the
pre-training world) if they are not there, writes their info files, trains a
BEVDepth warm start on the pre-training world once (cached under it), then
fine-tunes BEVDepth and IA-BEV from it at an equal budget on the demo world,
evaluates each once on the demo world's val split (nuScenes detection metrics
and depth metrics, with the constant-depth reference), prints them side by
side and writes pictures, ``demo_summary.json`` per run and
``demo_runs.json`` into the work dir.  ``--from-scratch`` trains one config
(or, with ``--compare``, both) from scratch with its own schedule instead.
"""
from __future__ import annotations

import json
import os.path as osp
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from iabev_plugin.utils import atomic_write

# The demo's two configs by centre head.  'light' (default): regression
# branches without their hidden convolution (learns faster in the demo's
# short schedules and steps faster; chosen on the pre-training world, see the
# light BEVDepth config's header); 'full': BEVDepth's head, the configs of
# the fidelity protocol (`iabev ablate`).
DEMO_CONFIGS = {
    'light': dict(
        iabev='configs/iabev/'
        'iabev-2key-lighthead_r18_secondfpn_1xb2-1000it_synthetic-cpu.py',
        bevdepth='configs/bevdepth/'
        'bevdepth-2key-lighthead_r18_secondfpn_1xb2-1600it_synthetic-cpu.py'),
    'full': dict(
        iabev='configs/iabev/'
        'iabev-2key_r18_secondfpn_1xb2-1000it_synthetic-cpu.py',
        bevdepth='configs/bevdepth/'
        'bevdepth-2key_r18_secondfpn_1xb2-1600it_synthetic-cpu.py'),
}
HEADS = tuple(DEMO_CONFIGS)
HEAD = 'light'
DEFAULT_CONFIG = DEMO_CONFIGS[HEAD]['iabev']
BASELINE_CONFIG = DEMO_CONFIGS[HEAD]['bevdepth']
# the warm start's config; None: the baseline config (a higher learning rate
# for it, 4e-3, learned slower on the pre-training world: README, "The demo")
WARM_START_CONFIG: Optional[str] = None
DEFAULT_WORLD = dict(num_scenes=10, samples_per_scene=20, image_size=(128, 352),
                     seed=0)
NUM_PICTURES = 2           # val samples drawn into the work dir
PICTURE_SCORE_THR = 0.3    # predictions drawn above this score
PICTURE_MATCH_DIST = 2.0   # m: a drawn object "found" (nuScenes' 2 m)
# The protocol in miniature (run_demo): sized so that a first run (both worlds
# rendered, the warm start trained) fits 20 minutes and a second run (worlds
# and warm start cached) 8 minutes on a 2-core AVX2 CPU in float32.  Set by
# that budget, not by results on the demo world's val: the light head's step
# is 0.77x the full head's for BEVDepth, 0.91x for IA-BEV
# (benchmarks/results/train_step_flops_lighthead.json); at the full head's
# times measured on the AMD EPYC (warm start 0.93 s/it, arms 127 s and
# 155 s for 120 iterations, install 70 s, worlds 100 s) a 900-iteration warm
# start and 120 per arm come to about 18 minutes there (README, "The demo").
PRETRAIN_SEED = 23         # the pre-training world: the demo's, another seed
# Where the warm start trains: 'pretrain' (default), a pre-training world of
# another seed (the fidelity protocol in miniature, `iabev ablate`'s design),
# or 'demo', the demo world's own train split (its val scenes stay unseen;
# one world less to render, ~45 s).  Measured (1 seed): 'demo' with 650 warm
# + 150 gave BEVDepth mAP 0.028, 'pretrain' with 800 + 150 gave 0.057: no
# evidence that the demo world's own split learns faster, so the protocol's
# design stays the default (README, "The demo").
WARM_START_WORLDS = ('pretrain', 'demo')
WARM_START_WORLD = 'pretrain'
WARM_START_ITERS = 900
FINE_TUNE_ITERS = 120

# Keys printed in the summary table, in this order.
SUMMARY_KEYS = (
    'NuScenes/mAP', 'NuScenes/NDS', 'NuScenes/mATE', 'NuScenes/mASE',
    'NuScenes/mAOE', 'NuScenes/mAVE', 'NuScenes/mAAE',
    'depth/AbsRel', 'depth/SqRel', 'depth/RMSE', 'depth/log10', 'depth/SILog',
    'depth/fg_AbsRel', 'depth/fg_RMSE', 'depth/const_AbsRel',
    'depth/const_fg_AbsRel')


def check_world_root(data_root: str, num_scenes: int, samples_per_scene: int,
                     image_size: Sequence[int], seed: int,
                     flag: str = '--data-root') -> Path:
    """Refuse a ``data_root`` that holds anything but a synthetic world of
    these parameters (or nothing); nothing is rendered or written.  ``flag``
    names the option in the messages."""
    from iabev_plugin.utils.validation import check_output_dir, read_json

    root = check_output_dir(data_root, flag)
    if (root / 'synthetic_world.json').is_file():
        meta = read_json(root / 'synthetic_world.json', 'synthetic world file')
        # moving_share: None for a world of the default (today's) motion
        wanted = dict(num_scenes=num_scenes, samples_per_scene=samples_per_scene,
                      image_size=[int(v) for v in image_size], seed=seed,
                      moving_share=None)
        differ = {k: (meta.get(k), v) for k, v in wanted.items()
                  if not isinstance(meta, dict) or meta.get(k) != v}
        if differ:
            shown = ', '.join(f'{k} {a} (asked for {b})'
                              for k, (a, b) in differ.items())
            raise ValueError(
                f'{flag} {root} holds a synthetic world of other '
                f'parameters: {shown}; pick another {flag}, or re-render '
                'it with `iabev make-synthetic --overwrite`')
    elif root.exists() and any(root.iterdir()):
        raise ValueError(
            f'{flag} {root} exists but holds no synthetic world '
            f'(synthetic_world.json); pick another {flag}')
    return root


def ensure_synthetic_dataset(data_root: str, num_scenes: int,
                             samples_per_scene: int, image_size: Sequence[int],
                             seed: int, progress: bool = True) -> Path:
    """Render the world and write its infos unless they are already there."""
    from iabev_plugin.datasets.converters import create_nuscenes_infos
    from iabev_plugin.datasets.synthetic import make_synthetic_world

    root = check_world_root(data_root, num_scenes, samples_per_scene,
                            image_size, seed)
    version = 'v1.0-trainval'
    if not (root / 'synthetic_world.json').is_file():
        print(f'[demo] rendering the synthetic world (seed {seed}) into '
              f'{root}', flush=True)
        make_synthetic_world(root, num_scenes=num_scenes,
                             samples_per_scene=samples_per_scene,
                             image_size=tuple(image_size), seed=seed,
                             version=version, progress=progress)
    if not all((root / f'nuscenes_infos_{s}.pkl').is_file()
               for s in ('train', 'val')):
        print(f'[demo] writing the info files of {root}', flush=True)
        create_nuscenes_infos(root, version, root, progress=progress)
    return root


def set_data_root(cfg: Any, old_root: str, new_root: str) -> None:
    """Point every ``data_root`` / ``ann_file`` of a config at ``new_root``."""
    old = old_root.rstrip('/') + '/'
    new = new_root.rstrip('/') + '/'

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == 'data_root' and isinstance(value, str):
                    node[key] = new
                elif key == 'ann_file' and isinstance(value, str) and \
                        value.startswith(old):
                    node[key] = new + value[len(old):]
                else:
                    walk(value)
        elif isinstance(node, (list, tuple)):
            for value in node:
                walk(value)

    walk(cfg._cfg_dict if hasattr(cfg, '_cfg_dict') else cfg)


def _draw_pictures(runner, out_dir: Path, num: int
                   ) -> Tuple[List[Path], List[Dict[str, Any]]]:
    """BEV, cameras with projected predictions, predicted vs LiDAR depth;
    and per drawn sample how many of its ground-truth objects have a drawn
    prediction (:func:`~iabev_plugin.evaluation.centre_matching.
    match_by_centre_distance`: same class, centre within
    ``PICTURE_MATCH_DIST``)."""
    import torch
    from mmengine.dataset import pseudo_collate

    from iabev_plugin.evaluation.centre_matching import \
        match_by_centre_distance

    from iabev_plugin.visualization import (draw_bev, draw_depth_comparison,
                                            draw_multiview, save_image)
    from iabev_plugin.visualization.common import stack_horizontal

    model = runner.model
    model.eval()
    dataset = runner.test_dataloader.dataset
    written, matches = [], []
    bev = runner.cfg.model.view_transformer.bev
    bev_range = (bev['x'][0], bev['y'][0], bev['x'][1], bev['y'][1])
    for i in np.linspace(0, len(dataset) - 1, num).astype(int):
        item = dataset[int(i)]
        with torch.no_grad():
            sample = model.test_step(pseudo_collate([item]))[0]
        pred = sample.pred_instances_3d
        keep = pred.scores_3d >= PICTURE_SCORE_THR
        gt = sample.gt_instances_3d
        # Test-time bda is the identity, so GT (augmented frame) and
        # predictions (un-augmented frame) share one frame.
        matches.append(dict(sample=int(i), score_thr=PICTURE_SCORE_THR,
                            max_dist=PICTURE_MATCH_DIST,
                            **match_by_centre_distance(
                                gt.bboxes_3d, gt.labels_3d,
                                pred.bboxes_3d[keep], pred.labels_3d[keep],
                                pred.scores_3d[keep], PICTURE_MATCH_DIST)))
        imgs = item['inputs']['imgs'][0]
        geometry = {k: sample.geometry[k] for k in sample.geometry.keys()}
        views = draw_multiview(
            imgs, geometry, boxes_3d=gt.bboxes_3d, labels=gt.labels_3d,
            pred_boxes_3d=pred.bboxes_3d[keep], pred_labels=pred.labels_3d[keep],
            pred_scores=pred.scores_3d[keep], channel_order='bgr',
            title=f'val[{i}]: GT solid, predictions dashed (score >= '
                  f'{PICTURE_SCORE_THR})')
        bev_img = draw_bev(gt_boxes=gt.bboxes_3d, gt_labels=gt.labels_3d,
                           pred_boxes=pred.bboxes_3d[keep],
                           pred_labels=pred.labels_3d[keep],
                           pred_scores=pred.scores_3d[keep],
                           bev_range=bev_range, resolution=0.2,
                           title='BEV: GT solid, predictions dashed')
        path = out_dir / f'val{i:03d}_cameras_bev.png'
        save_image(path, stack_horizontal([views, bev_img]))
        written.append(path)
        depth_img = draw_depth_comparison(
            sample.pred_depth, sample.gt_depth, images=imgs,
            channel_order='bgr', title=f'val[{i}]: predicted vs LiDAR depth')
        path = out_dir / f'val{i:03d}_depth.png'
        save_image(path, depth_img)
        written.append(path)
    return written, matches


def print_summary(title: str, metrics: Dict[str, float],
                  keys: Sequence[str] = SUMMARY_KEYS) -> None:
    print(f'\n{title}')
    for key in keys:
        if key in metrics:
            print(f'  {key:<24} {metrics[key]:8.4f}')


def _precision_of(runner) -> Optional[Dict[str, Any]]:
    """The training precision the run used, with the CPU facts it was chosen
    from (None for an optimizer wrapper that does not choose)."""
    choice = getattr(runner.optim_wrapper, 'precision', None)
    return choice.as_dict() if choice is not None else None


def config_digest(config: str, cfg_options: Optional[Dict[str, Any]] = None
                  ) -> str:
    """sha256 of the flattened config (after ``cfg_options``), without its
    work dir: what a cached warm start was trained with."""
    import hashlib

    from iabev_plugin.utils.config import load_config
    cfg = load_config(config, cfg_options, 'work_dir').to_dict()
    cfg.pop('work_dir', None)
    text = json.dumps(cfg, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def train_and_evaluate(config: str, work_dir: str, data_root: str,
                       cfg_options: Optional[Dict[str, Any]] = None, *,
                       seed: Optional[int] = None, iters: Optional[int] = None,
                       load_from: Optional[str] = None,
                       num_pictures: int = NUM_PICTURES) -> Dict[str, Any]:
    """Train ``config`` on the synthetic world, test it once, draw; the
    summary (also written to ``work_dir/demo_summary.json``).

    ``iters`` / ``load_from``: a fine-tuning run
    (:func:`iabev_plugin.apis.training.train_then_test`); None = the config's
    own schedule from scratch.  Gradient diagnostics (one extra forward /
    backward per loss term; training itself is unchanged) are taken every
    200 iterations from scratch, once (at the end) in a fine-tuning run.
    """
    from iabev_plugin.apis.training import train_then_test

    # one backward per loss term each time (IA-BEV: 15 terms, ~8 s on 2 AVX2
    # cores), so a short fine-tune measures once, at its last iteration
    interval = 200 if iters is None else max(1, int(iters))
    runner, result = train_then_test(
        config, work_dir, data_root, seed=seed, iters=iters,
        load_from=load_from, cfg_options=cfg_options,
        grad_diagnostics_interval=interval,
        grad_diagnostics_first_iter=iters is None)
    log_file = getattr(runner.logger, 'log_file', None)
    t0 = time.time()
    pictures, matches = _draw_pictures(runner, Path(work_dir), num_pictures) \
        if num_pictures else ([], [])
    summary = dict(
        config=config, data_root=data_root, work_dir=work_dir,
        model=_unscoped(runner.cfg.model.type), max_iters=result['iters'],
        seed=runner.cfg.get('randomness', {}).get('seed'),
        load_from=load_from, checkpoint=result['checkpoint'],
        precision=_precision_of(runner), cpu_threads=result['cpu_threads'],
        grad_diagnostics=result['grad_diagnostics'],
        seconds=dict(train=result['train_seconds'],
                     test=result['test_seconds'], pictures=time.time() - t0),
        metrics=result['metrics'],
        pictures=[str(p) for p in pictures], picture_matches=matches,
        log_file=log_file)
    with atomic_write(osp.join(work_dir, 'demo_summary.json')) as f:
        json.dump(summary, f, indent=2)
    return summary


def _unscoped(obj_type: Any) -> Any:
    """``'iabev.IABEV'`` -> ``'IABEV'`` (config types are scoped)."""
    if not isinstance(obj_type, str):
        return obj_type
    return obj_type.rpartition('.')[2]


def _cpu_precision(config: str, cfg_options: Optional[Dict[str, Any]]) -> str:
    """The training precision ``config`` gets on this CPU ('auto' chosen
    by the hardware): a warm start trained in bfloat16 is not reused where
    the run would train in float32, and the reverse."""
    from iabev_plugin.engine.precision import select_precision
    from iabev_plugin.utils.config import load_config
    wrapper = load_config(config, cfg_options, 'work_dir').get(
        'optim_wrapper', {})
    dtype = wrapper.get('dtype', 'float32') \
        if _unscoped(wrapper.get('type')) == 'AutocastOptimWrapper' \
        else 'float32'
    return select_precision('cpu', dtype).dtype


def warm_start(pretrain_root: str, config: str, iters: int, seed: int,
               cfg_options: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """The BEVDepth warm start on the pre-training world, trained once and
    cached under that world's folder (``warm_start_bevdepth_<iters>/``).

    The cache is reused only when its record (``demo_warm_start.json``) names the
    same config digest (:func:`config_digest`; not the file name, so a
    config under its old name, an alias, reuses it), iterations, seed and
    training precision on this CPU, and the checkpoint is there; otherwise it is trained again (a stale cache never
    passes for a fresh one)."""
    from iabev_plugin.utils.validation import read_json

    warm_dir = Path(pretrain_root) / f'warm_start_bevdepth_{int(iters)}'
    record_path = warm_dir / 'demo_warm_start.json'
    # matched by content, not by file name: a renamed config (the old names
    # are aliases of the new ones) flattens to the same digest and reuses
    # the cache; any change of what is trained does not
    key = dict(config_digest=config_digest(config, cfg_options),
               iters=int(iters), seed=int(seed),
               precision=_cpu_precision(config, cfg_options))
    if record_path.is_file():
        record = read_json(record_path, 'warm-start record')
        if isinstance(record, dict) and \
                {k: record.get(k) for k in key} == key and \
                osp.isfile(record.get('checkpoint', '')):
            print(f"[demo] warm start: reusing {record['checkpoint']} "
                  f'({iters} iterations of {osp.basename(config)})', flush=True)
            return record
        print(f'[demo] warm start: {record_path} is of another config, '
              'iteration count, seed or precision; training it again',
              flush=True)
    print(f'[demo] warm start: {osp.basename(config)}, {iters} iterations on '
          f'{pretrain_root} (once; cached for later runs)', flush=True)
    from iabev_plugin.apis.training import train_then_test
    from iabev_plugin.engine import console
    # not tested: the demo's budget goes to the two arms
    with console.label('warm start (BEVDepth)'):
        _, result = train_then_test(config, str(warm_dir), pretrain_root,
                                    seed=seed, iters=iters,
                                    cfg_options=cfg_options, test=False)
    record = dict(key, config=osp.basename(config),
                  checkpoint=result['checkpoint'],
                  seconds=dict(train=result['train_seconds']),
                  cpu_threads=result['cpu_threads'])
    with atomic_write(str(record_path)) as f:
        json.dump(record, f, indent=2)
    return dict(record, trained_now=True)


def format_comparison(summaries: Sequence[Dict[str, Any]],
                      keys: Sequence[str] = SUMMARY_KEYS) -> str:
    """Side-by-side table of several demo runs: how each was trained, then
    the metrics every run has (``keys`` order)."""
    names = [s['model'] for s in summaries]
    lines = ['  ' + ' ' * 24 + ''.join(f'{n:>12}' for n in names)]

    def row(label, values):
        lines.append(f'  {label:<24}' + ''.join(f'{v:>12}' for v in values))

    row('iterations', [str(s['max_iters']) for s in summaries])
    row('start', ['scratch' if s.get('load_from') is None else 'warm start'
                  for s in summaries])
    row('train / test s', [f"{s['seconds']['train']:.0f} / "
                           f"{s['seconds']['test']:.0f}" for s in summaries])
    for key in keys:
        if all(key in s['metrics'] for s in summaries):
            row(key, [f"{s['metrics'][key]:.4f}" for s in summaries])
    return '\n'.join(lines)


def print_comparison(summaries: Sequence[Dict[str, Any]],
                     keys: Sequence[str] = SUMMARY_KEYS) -> None:
    """Print :func:`format_comparison`."""
    print('\n' + format_comparison(summaries, keys))


def run_demo(work_dir: str = 'work_dirs/demo',
             data_root: str = 'data/synthetic_demo',
             config: str = DEFAULT_CONFIG,
             cfg_options: Optional[Dict[str, Any]] = None,
             num_scenes: int = DEFAULT_WORLD['num_scenes'],
             samples_per_scene: int = DEFAULT_WORLD['samples_per_scene'],
             image_size: Sequence[int] = DEFAULT_WORLD['image_size'],
             seed: int = DEFAULT_WORLD['seed'],
             compare: bool = False,
             baseline_config: str = BASELINE_CONFIG,
             warm_start_config: Optional[str] = WARM_START_CONFIG,
             progress: bool = True,
             from_scratch: bool = False,
             pretrain_data_root: Optional[str] = None,
             pretrain_seed: int = PRETRAIN_SEED,
             warm_start_world: str = WARM_START_WORLD,
             warm_start_iters: int = WARM_START_ITERS,
             iters: int = FINE_TUNE_ITERS,
             train_seed: int = 0) -> Dict[str, Any]:
    """Render (if needed), train, evaluate and draw; returns the summary.

    **Default: a warm start, then two arms at an equal budget.**  A BEVDepth
    warm start (``warm_start_config``; None, the default:
    ``baseline_config``; ``warm_start_iters`` iterations) is trained once
    and cached under the world it trains on: with ``warm_start_world``
    'pretrain' (default) a *pre-training* world (the demo world's
    parameters with seed ``pretrain_seed``, at ``pretrain_data_root``,
    default ``<data_root>_pretrain``: the fidelity protocol in miniature,
    ``iabev ablate`` at one seed and two arms); with 'demo' the demo world's
    train split.  The default configs are :data:`DEMO_CONFIGS` ``[HEAD]``
    (the light-head pair); then BEVDepth (``baseline_config``) and IA-BEV (``config``) each
    fine-tune ``iters`` iterations from it on the demo world with the same
    batch and schedule (:func:`iabev_plugin.apis.training.fine_tune_schedule`),
    are evaluated once on its val split and printed side by side; both are
    drawn.  Runs go to ``work_dir/bevdepth`` and ``work_dir/iabev``.

    ``from_scratch``: the earlier demo: ``config`` with its own schedule from
    scratch (and with ``compare`` the baseline config too, each with its own
    schedule, into ``work_dir/baseline``).
    """
    from iabev_plugin.utils.validation import check_input_file, check_output_dir

    # Bad paths fail now, not after minutes of rendering.
    check_output_dir(work_dir, '--work-dir')
    warm_start_config = warm_start_config or baseline_config
    for cfg_file in (config, baseline_config) \
            if (compare or not from_scratch) else (config,):
        check_input_file(cfg_file, 'config file')
    if not from_scratch:
        check_input_file(warm_start_config, 'warm-start config file')
    world = dict(num_scenes=num_scenes, samples_per_scene=samples_per_scene,
                 image_size=image_size)
    worlds = [(data_root, seed, '--data-root')]
    if warm_start_world not in WARM_START_WORLDS:
        raise ValueError(f'--warm-start-world {warm_start_world!r}: expected '
                         f'one of {", ".join(WARM_START_WORLDS)}')
    if not from_scratch and warm_start_world == 'demo':
        if min(warm_start_iters, iters) < 1:
            raise ValueError('--warm-start-iters and --iters must be >= 1, got '
                             f'{warm_start_iters} and {iters}')
        pretrain_data_root, pretrain_seed = data_root, seed
    elif not from_scratch:
        if pretrain_seed == seed:
            raise ValueError(
                f'--pretrain-seed {pretrain_seed}: the pre-training world must '
                f'differ from the demo world (--seed {seed})')
        if min(warm_start_iters, iters) < 1:
            raise ValueError('--warm-start-iters and --iters must be >= 1, got '
                             f'{warm_start_iters} and {iters}')
        pretrain_data_root = pretrain_data_root or \
            data_root.rstrip('/') + '_pretrain'
        worlds.append((pretrain_data_root, pretrain_seed,
                       '--pretrain-data-root'))
    for root, world_seed, flag in worlds:
        check_world_root(root, seed=world_seed, flag=flag, **world)
    t_start = time.time()
    for root, world_seed, _ in worlds:
        ensure_synthetic_dataset(root, seed=world_seed, progress=progress,
                                 **world)
    t_data = time.time()
    from iabev_plugin.engine import console
    protocol = None
    if from_scratch:
        runs = [train_and_evaluate(config, work_dir, data_root, cfg_options)]
        if compare:
            runs.insert(0, train_and_evaluate(
                baseline_config, osp.join(work_dir, 'baseline'), data_root,
                cfg_options))
    else:
        warm = warm_start(pretrain_data_root, warm_start_config,
                          warm_start_iters, train_seed, cfg_options)
        runs = []
        for name, shown, arm_config in (('bevdepth', 'BEVDepth', baseline_config),
                                        ('iabev', 'IA-BEV', config)):
            print(f'[demo] {shown}: {iters} iterations from the warm start on '
                  f'{data_root}, then its val split', flush=True)
            with console.label(shown):
                runs.append(train_and_evaluate(
                    arm_config, osp.join(work_dir, name), data_root,
                    cfg_options, seed=train_seed, iters=iters,
                    load_from=warm['checkpoint']))
        protocol = dict(
            warm_start_world=warm_start_world,
            pretrain_world=dict(world, seed=pretrain_seed,
                                data_root=pretrain_data_root),
            eval_world=dict(world, seed=seed, data_root=data_root),
            warm_start=dict(config=warm_start_config, iters=warm_start_iters,
                            checkpoint=warm['checkpoint'],
                            seconds=warm['seconds']),
            iters=iters, seed=train_seed, cfg_options=cfg_options or {})
    total = time.time() - t_start
    print_comparison(runs)
    for run in runs:
        print(f"\n  {run['model']}: {run['config']}")
        if run.get('pictures'):
            print(f"    pictures: {', '.join(run['pictures'])}")
        for m in run.get('picture_matches', []):
            print(f"    val{m['sample']:03d}: {m['matched']} of {m['gt']} "
                  f"objects have a prediction (score >= {m['score_thr']}, "
                  f"same class, centre within {m['max_dist']:g} m); "
                  f"{m['unmatched_predictions']} predictions match none")
        if run.get('log_file'):
            print(f"    log:      {run['log_file']}")
    seconds = dict(data=t_data - t_start, total=total)
    if protocol is not None:
        seconds['warm_start'] = warm['seconds']['train'] \
            if warm.get('trained_now') else 0.0
    summary = dict(runs=runs, protocol=protocol, seconds=seconds)
    runs_file = osp.join(work_dir, 'demo_runs.json')
    with atomic_write(runs_file) as f:
        json.dump(summary, f, indent=2)
    print(f'\n[demo] done in {total:.0f} s (worlds and info files '
          f'{t_data - t_start:.0f} s); summary: {runs_file}')
    return summary
