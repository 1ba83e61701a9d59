"""``iabev test CONFIG CKPT``: evaluate a checkpoint on the test split."""
from __future__ import annotations

import argparse

from iabev_plugin.utils.config import CfgOptionsAction
from .train import add_strict_argument
from iabev_plugin.engine.console import add_verbose_argument, set_verbose

DEFAULT_SCORE_THR = 0.3   # mmdet3d's test.py default for pictures


def add_parser(sub) -> None:
    p = sub.add_parser('test', help='evaluate a checkpoint')
    p.add_argument('config')
    p.add_argument('checkpoint')
    p.add_argument('--work-dir')
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction)
    p.add_argument('--launcher', choices=['none', 'pytorch', 'slurm', 'mpi'],
                   default='none')
    p.add_argument('--out', metavar='RESULTS.pkl',
                   help='also write every sample\'s predictions (boxes, '
                   'scores, labels as numpy) to this pickle file')
    p.add_argument('--show-dir', metavar='DIR',
                   help='draw every test sample (cameras + BEV, depth: the '
                   'demo\'s pictures) into DIR')
    p.add_argument('--score-thr', type=float, default=DEFAULT_SCORE_THR,
                   metavar='T', help='predictions drawn by --show-dir: score '
                   f'>= T (default {DEFAULT_SCORE_THR})')
    add_strict_argument(p)
    add_verbose_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401
    set_verbose(args.verbose)   # bars; mmengine's dumps to the log file
    from ..engine.distributed import prepare_distributed
    from iabev_plugin.utils.config import build_runner, load_config
    from iabev_plugin.utils.validation import check_input_file, check_output_dir

    check_input_file(args.checkpoint, 'checkpoint')
    cfg = load_config(args.config, args.cfg_options, args.work_dir)
    check_output_dir(cfg.work_dir, 'work dir')
    cfg.launcher = args.launcher
    cfg.load_strict = args.strict
    prepare_distributed(cfg)  # torchrun: backend by device (gloo on CPU)
    cfg.load_from = args.checkpoint
    if args.out:
        add_dump_results(cfg, args.out)
    if args.show_dir:
        enable_show_dir(cfg, args.show_dir, args.score_thr)
    runner = build_runner(cfg)
    metrics = runner.test()
    print_metrics(metrics)
    return 0


def add_dump_results(cfg, out: str) -> None:
    """``--out``: a :class:`~iabev_plugin.evaluation.DumpDetResults` after
    the config's test metrics.

    Raises:
        ValueError: ``out`` is not a ``.pkl`` / ``.pickle`` file.
        FileNotFoundError: its folder does not exist.
    """
    import os.path as osp

    from iabev_plugin.evaluation.dump_results import SUFFIXES
    if not out.endswith(SUFFIXES):
        raise ValueError(f'--out: expected a {SUFFIXES} file, got {out!r}')
    folder = osp.dirname(osp.abspath(out))
    if not osp.isdir(folder):
        raise FileNotFoundError(f'--out: folder {folder} does not exist')
    evaluators = cfg.get('test_evaluator') or []
    if isinstance(evaluators, dict):
        evaluators = [evaluators]
    cfg.test_evaluator = list(evaluators) + [dict(
        type='iabev.DumpDetResults', _scope_='iabev',
        out_file_path=osp.abspath(out))]


def enable_show_dir(cfg, show_dir: str, score_thr: float) -> None:
    """``--show-dir`` / ``--score-thr``: the visualization hook draws every
    test sample into ``show_dir`` with our visualizer."""
    import os.path as osp
    if not 0.0 <= score_thr <= 1.0:
        raise ValueError(f'--score-thr: expected a score in [0, 1], got '
                         f'{score_thr}')
    hooks = cfg.get('default_hooks') or {}
    hook = dict(hooks.get('visualization') or
                dict(type='iabev.BEVVisualizationHook'))
    hook.update(draw=True, test_out_dir=osp.abspath(show_dir),
                score_thr=score_thr)
    hooks['visualization'] = hook
    cfg.default_hooks = hooks
    visualizer = cfg.get('visualizer') or {}
    if str(visualizer.get('type', '')).rpartition('.')[2] != \
            'BEVDetLocalVisualizer':
        cfg.visualizer = dict(type='iabev.BEVDetLocalVisualizer',
                              vis_backends=[dict(
                                  type='mmengine.LocalVisBackend')])


def print_metrics(metrics: dict) -> None:
    """One metric a line, aligned."""
    if not metrics:
        return
    width = max(len(k) for k in metrics)
    print('-' * (width + 12))
    for key, value in metrics.items():
        shown = f'{value:.4f}' if isinstance(value, float) else str(value)
        print(f'{key:<{width}}  {shown}')
    print('-' * (width + 12))
