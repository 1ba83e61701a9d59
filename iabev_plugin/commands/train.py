"""``iabev train CONFIG``: train with mmengine's Runner."""
from __future__ import annotations

import argparse
import os.path as osp
from typing import Optional

from mmengine.config import DictAction


def add_parser(sub) -> None:
    p = sub.add_parser('train', help='train a detector from a config file')
    p.add_argument('config')
    p.add_argument('--work-dir', help='where logs and checkpoints go '
                   '(default: work_dirs/<config name>)')
    p.add_argument('--resume', nargs='?', const='auto', default=None,
                   help='resume from CKPT, or from the latest checkpoint in '
                   'the work dir when no path is given')
    p.add_argument('--amp', action='store_true', help='mixed precision')
    p.add_argument('--cfg-options', nargs='+', action=DictAction,
                   help='override config keys, e.g. train_cfg.max_iters=10')
    p.add_argument('--launcher', choices=['none', 'pytorch', 'slurm', 'mpi'],
                   default='none', help='distributed launcher (torchrun: pytorch)')
    p.set_defaults(func=run)


def apply_amp(cfg, cuda: Optional[bool] = None) -> None:
    """``--amp``: mmengine's ``AmpOptimWrapper`` (float16 + loss scaling) on a
    GPU, our ``AutocastOptimWrapper`` elsewhere (mmengine's refuses to run
    without an accelerator) with ``dtype='auto'``: bfloat16 only on a CPU that
    runs it natively, float32 on one that would emulate it
    (:mod:`iabev_plugin.engine.precision`)."""
    import torch
    cuda = torch.cuda.is_available() if cuda is None else cuda
    wrapper = cfg.optim_wrapper
    if cuda:
        wrapper.type = 'AmpOptimWrapper'
        for key in ('enabled', 'device_type'):   # AutocastOptimWrapper's own
            wrapper.pop(key, None)
    else:
        wrapper.type = 'AutocastOptimWrapper'
        wrapper.dtype = 'auto'


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401  (registers modules and the safe loader)
    from ..engine.distributed import prepare_cpu_distributed
    from iabev_plugin.utils.config import build_runner, load_config

    cfg = load_config(args.config, args.cfg_options, args.work_dir)
    cfg.launcher = args.launcher
    prepare_cpu_distributed(cfg)  # torchrun on a CPU-only machine (gloo)
    if args.amp:
        apply_amp(cfg)
    if args.resume == 'auto':
        cfg.resume, cfg.load_from = True, None
    elif args.resume is not None:
        if not osp.isfile(args.resume):
            raise FileNotFoundError(f'--resume: checkpoint {args.resume!r} '
                                    'does not exist')
        cfg.resume, cfg.load_from = True, args.resume
    runner = build_runner(cfg)
    runner.train()
    return 0
