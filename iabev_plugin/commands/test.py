"""``iabev test CONFIG CKPT``: evaluate a checkpoint on the test split."""
from __future__ import annotations

import argparse

from iabev_plugin.utils.config import CfgOptionsAction
from .train import add_strict_argument
from iabev_plugin.engine.console import add_verbose_argument, set_verbose


def add_parser(sub) -> None:
    p = sub.add_parser('test', help='evaluate a checkpoint')
    p.add_argument('config')
    p.add_argument('checkpoint')
    p.add_argument('--work-dir')
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction)
    p.add_argument('--launcher', choices=['none', 'pytorch', 'slurm', 'mpi'],
                   default='none')
    add_strict_argument(p)
    add_verbose_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401
    set_verbose(args.verbose)   # bars; mmengine's dumps to the log file
    from ..engine.distributed import prepare_cpu_distributed
    from iabev_plugin.utils.config import build_runner, load_config
    from iabev_plugin.utils.validation import check_input_file, check_output_dir

    check_input_file(args.checkpoint, 'checkpoint')
    cfg = load_config(args.config, args.cfg_options, args.work_dir)
    check_output_dir(cfg.work_dir, 'work dir')
    cfg.launcher = args.launcher
    cfg.load_strict = args.strict
    prepare_cpu_distributed(cfg)  # torchrun on a CPU-only machine (gloo)
    cfg.load_from = args.checkpoint
    runner = build_runner(cfg)
    metrics = runner.test()
    print_metrics(metrics)
    return 0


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
