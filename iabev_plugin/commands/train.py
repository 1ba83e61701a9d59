"""``iabev train CONFIG``: train with mmengine's Runner."""
from __future__ import annotations

import argparse
import os.path as osp
from typing import Optional

from iabev_plugin.utils.config import CfgOptionsAction
from iabev_plugin.engine.console import add_verbose_argument, set_verbose


def add_parser(sub) -> None:
    p = sub.add_parser('train', help='train a detector from a config file')
    p.add_argument('config')
    p.add_argument('--work-dir', help='where logs and checkpoints go '
                   '(default: work_dirs/<config name>)')
    p.add_argument('--resume', nargs='?', const='auto', default=None,
                   help='resume from CKPT, or from the latest checkpoint in '
                   'the work dir when no path is given')
    p.add_argument('--amp', action='store_true', help='mixed precision')
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction,
                   help='override config keys, e.g. train_cfg.max_iters=10')
    p.add_argument('--launcher', choices=['none', 'pytorch', 'slurm', 'mpi'],
                   default='none', help='distributed launcher (torchrun: pytorch)')
    add_strict_argument(p)
    p.add_argument('--force', action='store_true',
                   help='train in a work dir that holds the checkpoints of '
                   'another config\'s run (they are overwritten); without '
                   'it such a work dir is refused')
    add_verbose_argument(p)
    p.set_defaults(func=run)


def add_strict_argument(p) -> None:
    """``--strict`` (default) / ``--no-strict`` (alias ``--allow-partial``)."""
    p.add_argument('--strict', action=argparse.BooleanOptionalAction,
                   default=True,
                   help='a checkpoint (load_from, --resume, test) whose keys '
                   'differ from the model\'s is an error (default); '
                   '--no-strict loads the matching weights and warns')
    p.add_argument('--allow-partial', dest='strict', action='store_false',
                   help='the same as --no-strict')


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
        wrapper.type = 'mmengine.AmpOptimWrapper'
        for key in ('enabled', 'device_type'):   # AutocastOptimWrapper's own
            wrapper.pop(key, None)
    else:
        wrapper.type = 'iabev.AutocastOptimWrapper'
        wrapper.dtype = 'auto'


def latest_checkpoint(work_dir: str) -> str:
    """The checkpoint ``--resume`` (no path) continues from: the one the work
    dir's ``last_checkpoint`` names.

    Raises:
        FileNotFoundError: no checkpoint there (mmengine would log "resumed
            from None" and train from scratch), or ``last_checkpoint`` names
            a file that is gone.
    """
    from mmengine.runner.checkpoint import find_latest_checkpoint
    latest = find_latest_checkpoint(work_dir) if osp.isdir(work_dir) else None
    if not latest:
        raise FileNotFoundError(
            f'--resume: no checkpoint to resume from in work dir {work_dir} '
            '(no last_checkpoint file); pass --resume CKPT, or train without '
            '--resume to start from scratch')
    if not osp.isfile(latest):
        raise FileNotFoundError(
            f'--resume: {osp.join(work_dir, "last_checkpoint")} names '
            f'checkpoint {latest}, which does not exist')
    return latest


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401  (registers modules and the safe loader)
    set_verbose(args.verbose)   # bars; mmengine's dumps to the log file
    from ..engine.distributed import prepare_distributed
    from iabev_plugin.utils.config import (build_runner, check_train_schedule,
                                           load_config)
    from iabev_plugin.utils.validation import (check_input_file,
                                               check_output_dir, is_url)

    cfg = load_config(args.config, args.cfg_options, args.work_dir)
    check_output_dir(cfg.work_dir, 'work dir')
    check_train_schedule(cfg)
    cfg.launcher = args.launcher
    cfg.load_strict = args.strict
    prepare_distributed(cfg)  # torchrun: backend by device (gloo on CPU)
    if args.amp:
        apply_amp(cfg)
    if args.resume == 'auto':
        cfg.resume, cfg.load_from = True, latest_checkpoint(cfg.work_dir)
    elif args.resume is not None:
        check_input_file(args.resume, '--resume: checkpoint')
        cfg.resume, cfg.load_from = True, args.resume
    elif cfg.get('load_from') and not is_url(cfg.load_from):
        check_input_file(cfg.load_from, 'load_from: checkpoint')
    from ..engine.work_dir import claim_work_dir
    # the checkpoints of another run are not overwritten (a config inside
    # the work dir is not dumped over: CheckedRunner.dump_config)
    claim_work_dir(cfg, args.config, resume=bool(cfg.get('resume')),
                   force=args.force)
    runner = build_runner(cfg)
    runner.train()
    return 0
