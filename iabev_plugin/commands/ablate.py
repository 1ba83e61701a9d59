"""``iabev ablate``: the paper's ablation tables (Table 3 by default, Table 4,
Table 5, the readings) on a synthetic world from a common warm start, on val
(final) or on held-out train scenes (``--select``)
(:mod:`iabev_plugin.apis.ablate`)."""
from __future__ import annotations

import argparse
import os

from iabev_plugin.utils.cli_args import UniqueValues, int_in
from iabev_plugin.utils.config import CfgOptionsAction
from iabev_plugin.engine.console import add_verbose_argument, set_verbose


def _world(p, prefix: str, default: dict) -> None:
    p.add_argument(f'--{prefix}-seed', type=int_in(0),
                   default=default['seed'])
    p.add_argument(f'--{prefix}-scenes', type=int_in(1),
                   default=default['num_scenes'])
    p.add_argument(f'--{prefix}-samples-per-scene', type=int_in(1),
                   default=default['samples_per_scene'])


def add_parser(sub) -> None:
    from iabev_plugin.apis.ablate import (EVAL_WORLD, GROUPS, HOLDOUT_SCENES,
                                          PRETRAIN_WORLD)
    p = sub.add_parser(
        'ablate', help='the ablation tables (Table 3 baseline / SPM only / '
        'SBL only / IA-BEV by default; Table 4, Table 5, the readings) on a '
        'synthetic world: common BEVDepth warm start from another world, '
        'equal budget, several seeds; evaluated on val, or with --select on '
        'held-out train scenes; resumable')
    p.add_argument('--out', default=None,
                   help='result JSON (default benchmarks/results/fidelity'
                   '[_select][_GROUP].json; .md and .png beside it)')
    p.add_argument('--work-dir', default=None,
                   help='runs and the resumable state (default '
                   'work_dirs/ablate[_select][_GROUP])')
    p.add_argument('--data-dir', default='data',
                   help='where the worlds (and the cached warm start) live')
    _world(p, 'pretrain', PRETRAIN_WORLD)
    _world(p, 'eval', EVAL_WORLD)
    p.add_argument('--image-size', type=int_in(16), nargs=2, metavar=('H', 'W'),
                   default=list(EVAL_WORLD['image_size']))
    p.add_argument('--pretrain-iters', type=int_in(1), default=None,
                   help="warm-start iterations (default: the BEVDepth CPU "
                   "config's own schedule)")
    p.add_argument('--iters', type=int_in(1), default=400,
                   help='fine-tuning iterations of every arm')
    p.add_argument('--seeds', type=int_in(0), nargs='+', default=[0, 1, 2],
                   action=UniqueValues, help='training seeds (distinct)')
    p.add_argument('--arms', nargs='+', default=None,
                   help=f'groups ({", ".join(GROUPS)}; default table3) and / '
                   'or arm names, e.g. --arms table4, --arms baseline iabev')
    p.add_argument('--select', action='store_true',
                   help='selection split: fine-tune on the evaluation '
                   "world's train scenes minus --holdout-scenes, evaluate on "
                   'those held-out scenes (never on val)')
    p.add_argument('--holdout-scenes', type=int_in(1), default=None,
                   help='train scenes held out by --select (default '
                   f'{HOLDOUT_SCENES}; the last ones by name)')
    p.add_argument('--moving-share', default=None, metavar='SHARES',
                   help="share of moving annotations per class of both "
                   "worlds: a preset ('nuscenes-mini') or CLASS=SHARE pairs, "
                   "e.g. 'car=0.3,pedestrian=0.77' (default: the worlds' own "
                   'shares); recorded in the protocol and the world folders')
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction,
                   help='overrides applied to every arm (e.g. a reading)')
    add_verbose_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401
    set_verbose(args.verbose)   # bars; mmengine's dumps to the log file
    from iabev_plugin.apis.ablate import (HOLDOUT_SCENES, resolve_arms,
                                          run_ablation)
    if args.holdout_scenes is not None and not args.select:
        raise ValueError(f'--holdout-scenes {args.holdout_scenes}: only with '
                         '--select (the final protocol evaluates on val)')
    holdout = HOLDOUT_SCENES if args.holdout_scenes is None \
        else args.holdout_scenes
    if args.select and holdout < 1:
        raise ValueError(f'--holdout-scenes: expected >= 1 held-out train '
                         f'scenes, got {holdout}')
    resolve_arms(args.arms)         # an unknown name fails before anything
    from iabev_plugin.utils.io import check_outputs_apart
    outputs = {'--work-dir': args.work_dir, '--out': args.out}
    if args.out:
        # the table and the plot go next to the JSON (run_ablation)
        stem, ext = os.path.splitext(args.out)
        if ext in ('.md', '.png'):
            raise ValueError(f'--out {args.out}: the result JSON would be '
                             f'replaced by the {ext} written beside it; '
                             'name it NAME.json')
        outputs.update({'--out table': stem + '.md',
                        '--out picture': stem + '.png'})
    check_outputs_apart(outputs, {'--data-dir': args.data_dir})
    from iabev_plugin.datasets.synthetic.moving_share import \
        parse_moving_share
    share = None if args.moving_share is None else \
        parse_moving_share(args.moving_share)
    size = tuple(args.image_size)

    def world(prefix):
        return dict(seed=getattr(args, f'{prefix}_seed'),
                    num_scenes=getattr(args, f'{prefix}_scenes'),
                    samples_per_scene=getattr(args,
                                              f'{prefix}_samples_per_scene'),
                    image_size=size)
    run_ablation(out=args.out, work_dir=args.work_dir, data_dir=args.data_dir,
                 pretrain_world=world('pretrain'), eval_world=world('eval'),
                 pretrain_iters=args.pretrain_iters, iters=args.iters,
                 seeds=args.seeds, arms=args.arms,
                 cfg_options=args.cfg_options,
                 select=args.select, holdout_scenes=holdout,
                 moving_share=share)
    return 0
