"""The demo: render the synthetic world, train, evaluate, draw.

``iabev demo`` (``make demo``) runs :func:`run_demo`: it renders a small
synthetic nuScenes world if ``data_root`` has none, writes its info files,
trains the CPU config with mmengine's Runner, evaluates on the synthetic val
split (nuScenes detection metrics and depth metrics, with the constant-depth
reference) and writes pictures and ``demo_summary.json`` into the work dir.
"""
from __future__ import annotations

import json
import os.path as osp
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from iabev_plugin.utils import atomic_write

DEFAULT_CONFIG = 'configs/iabev/iabev_r18_2key_synthetic_cpu.py'
BASELINE_CONFIG = 'configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py'
DEFAULT_WORLD = dict(num_scenes=10, samples_per_scene=20, image_size=(128, 352),
                     seed=0)
NUM_PICTURES = 2           # val samples drawn into the work dir
PICTURE_SCORE_THR = 0.3    # predictions drawn above this score

# Keys printed in the summary table, in this order.
SUMMARY_KEYS = (
    'NuScenes/mAP', 'NuScenes/NDS', 'NuScenes/mATE', 'NuScenes/mASE',
    'NuScenes/mAOE', 'NuScenes/mAVE', 'NuScenes/mAAE',
    'depth/AbsRel', 'depth/SqRel', 'depth/RMSE', 'depth/log10', 'depth/SILog',
    'depth/fg_AbsRel', 'depth/fg_RMSE', 'depth/const_AbsRel',
    'depth/const_fg_AbsRel')


def ensure_synthetic_dataset(data_root: str, num_scenes: int,
                             samples_per_scene: int, image_size: Sequence[int],
                             seed: int, progress: bool = True) -> Path:
    """Render the world and write its infos unless they are already there."""
    from iabev_plugin.datasets.converters import create_nuscenes_infos
    from iabev_plugin.datasets.synthetic import make_synthetic_world

    from iabev_plugin.utils.validation import check_output_dir, read_json

    root = check_output_dir(data_root, '--data-root')
    version = 'v1.0-trainval'
    if (root / 'synthetic_world.json').is_file():
        meta = read_json(root / 'synthetic_world.json', 'synthetic world file')
        wanted = dict(num_scenes=num_scenes, samples_per_scene=samples_per_scene,
                      image_size=[int(v) for v in image_size], seed=seed)
        differ = {k: (meta.get(k), v) for k, v in wanted.items()
                  if not isinstance(meta, dict) or meta.get(k) != v}
        if differ:
            shown = ', '.join(f'{k} {a} (asked for {b})'
                              for k, (a, b) in differ.items())
            raise ValueError(
                f'--data-root {root} holds a synthetic world of other '
                f'parameters: {shown}; pick another --data-root, or re-render '
                'it with `iabev make-synthetic --overwrite`')
    else:
        if root.exists() and any(root.iterdir()):
            raise ValueError(
                f'--data-root {root} exists but holds no synthetic world '
                '(synthetic_world.json); pick another --data-root')
        print(f'[demo] rendering the synthetic world into {root} ...', flush=True)
        make_synthetic_world(root, num_scenes=num_scenes,
                             samples_per_scene=samples_per_scene,
                             image_size=tuple(image_size), seed=seed,
                             version=version, progress=progress)
    if not all((root / f'nuscenes_infos_{s}.pkl').is_file()
               for s in ('train', 'val')):
        print(f'[demo] writing info files into {root} ...', flush=True)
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


def _draw_pictures(runner, out_dir: Path, num: int) -> List[Path]:
    """BEV, cameras with projected predictions, predicted vs LiDAR depth."""
    import torch
    from mmengine.dataset import pseudo_collate

    from iabev_plugin.visualization import (draw_bev, draw_depth_comparison,
                                            draw_multiview, save_image)
    from iabev_plugin.visualization.common import stack_horizontal

    model = runner.model
    model.eval()
    dataset = runner.test_dataloader.dataset
    written = []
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
    return written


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


def _grad_diagnostics_of(runner) -> Dict[str, Any]:
    from iabev_plugin.engine.diagnostics import (GradientDiagnosticsHook,
                                                 summarize)
    for hook in runner.hooks:
        if isinstance(hook, GradientDiagnosticsHook):
            return summarize(hook.history)
    return {}


def train_and_evaluate(config: str, work_dir: str, data_root: str,
                       cfg_options: Optional[Dict[str, Any]] = None
                       ) -> Dict[str, Any]:
    """Train ``config`` on the synthetic world, test it, draw; the summary."""
    from iabev_plugin.utils.config import build_runner, load_config

    t_start = time.time()
    cfg = load_config(config, cfg_options, work_dir)
    set_data_root(cfg, cfg.get('data_root', data_root), data_root)
    # Evaluate once, after training (the test pass below), not twice.
    cfg.train_cfg.val_interval = cfg.train_cfg.max_iters + 1
    # which loss drives which module group (one extra forward / backward per
    # loss term every 200 iterations; training itself is unchanged)
    cfg.custom_hooks = list(cfg.get('custom_hooks', [])) + [
        dict(type='iabev.GradientDiagnosticsHook', interval=200)]
    runner = build_runner(cfg)
    runner.train()
    t_train = time.time()
    metrics = runner.test()
    t_test = time.time()
    pictures = _draw_pictures(runner, Path(work_dir), NUM_PICTURES)
    summary = dict(
        config=config, data_root=data_root, work_dir=work_dir,
        model=cfg.model.type, max_iters=cfg.train_cfg.max_iters,
        seed=cfg.get('randomness', {}).get('seed'),
        precision=_precision_of(runner),
        grad_diagnostics=_grad_diagnostics_of(runner),
        seconds=dict(train=t_train - t_start, test=t_test - t_train),
        metrics={k: float(v) for k, v in metrics.items()},
        pictures=[str(p) for p in pictures])
    with atomic_write(osp.join(work_dir, 'demo_summary.json')) as f:
        json.dump(summary, f, indent=2)
    return summary


def print_comparison(summaries: Sequence[Dict[str, Any]],
                     keys: Sequence[str] = SUMMARY_KEYS) -> None:
    """Side-by-side table of several demo runs."""
    names = [s['model'] for s in summaries]
    print('\n  ' + ' ' * 24 + ''.join(f'{n:>12}' for n in names))
    for key in keys:
        if all(key in s['metrics'] for s in summaries):
            row = ''.join(f"{s['metrics'][key]:12.4f}" for s in summaries)
            print(f'  {key:<24}{row}')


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
             progress: bool = True) -> Dict[str, Any]:
    """Render (if needed), train, evaluate and draw; returns the summary.

    With ``compare`` the baseline config is trained too, on the same data
    with the same seed and ``cfg_options``, each with its own config's
    schedule (the CPU configs: BEVDepth 1600 iterations, IA-BEV 1000, about
    the same training time), into ``work_dir/baseline``, and both are
    printed side by side.
    """
    from iabev_plugin.utils.validation import check_input_file, check_output_dir

    # Bad paths fail now, not after minutes of rendering.
    check_output_dir(work_dir, '--work-dir')
    for cfg_file in (config, baseline_config) if compare else (config,):
        check_input_file(cfg_file, 'config file')
    t_start = time.time()
    ensure_synthetic_dataset(data_root, num_scenes, samples_per_scene,
                             image_size, seed, progress)
    t_data = time.time()
    runs = [train_and_evaluate(config, work_dir, data_root, cfg_options)]
    if compare:
        runs.insert(0, train_and_evaluate(
            baseline_config, osp.join(work_dir, 'baseline'), data_root,
            cfg_options))
    total = time.time() - t_start
    for run in runs:
        print_summary(f"{run['model']} ({osp.basename(run['config'])}, "
                      f"{run['max_iters']} iterations, train "
                      f"{run['seconds']['train']:.0f} s)", run['metrics'])
        print(f"  pictures: {', '.join(run['pictures'])}")
    if compare:
        print_comparison(runs)
    summary = dict(runs=runs, seconds=dict(data=t_data - t_start, total=total))
    with atomic_write(osp.join(work_dir, 'demo_runs.json')) as f:
        json.dump(summary, f, indent=2)
    print(f'\n[demo] done in {total:.0f} s (data {t_data - t_start:.0f} s)')
    return summary
