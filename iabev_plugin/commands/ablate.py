"""``iabev ablate``: Table 3 on a synthetic world from a common warm start
(:mod:`iabev_plugin.apis.ablate`)."""
from __future__ import annotations

import argparse

from mmengine.config import DictAction


def _world(p, prefix: str, default: dict) -> None:
    p.add_argument(f'--{prefix}-seed', type=int, default=default['seed'])
    p.add_argument(f'--{prefix}-scenes', type=int,
                   default=default['num_scenes'])
    p.add_argument(f'--{prefix}-samples-per-scene', type=int,
                   default=default['samples_per_scene'])


def add_parser(sub) -> None:
    from iabev_plugin.apis.ablate import EVAL_WORLD, PRETRAIN_WORLD
    p = sub.add_parser(
        'ablate', help='Table 3 (baseline / SPM only / SBL only / IA-BEV) on '
        'a synthetic world: common BEVDepth warm start from another world, '
        'equal budget, several seeds; resumable')
    p.add_argument('--out', default='benchmarks/results/fidelity.json')
    p.add_argument('--work-dir', default='work_dirs/ablate')
    p.add_argument('--data-dir', default='data',
                   help='where the worlds (and the cached warm start) live')
    _world(p, 'pretrain', PRETRAIN_WORLD)
    _world(p, 'eval', EVAL_WORLD)
    p.add_argument('--image-size', type=int, nargs=2, metavar=('H', 'W'),
                   default=list(EVAL_WORLD['image_size']))
    p.add_argument('--pretrain-iters', type=int, default=None,
                   help="warm-start iterations (default: the BEVDepth CPU "
                   "config's own schedule)")
    p.add_argument('--iters', type=int, default=400,
                   help='fine-tuning iterations of every arm')
    p.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    p.add_argument('--arms', nargs='+', default=None,
                   help='subset of baseline spm_only sbl_only iabev')
    p.add_argument('--cfg-options', nargs='+', action=DictAction,
                   help='overrides applied to every arm (e.g. a reading)')
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401
    from iabev_plugin.apis.ablate import ARMS, run_ablation
    arms = ARMS
    if args.arms:
        unknown = sorted(set(args.arms) - set(ARMS))
        if unknown:
            raise ValueError(f'--arms: unknown {unknown}; expected some of '
                             f'{list(ARMS)}')
        arms = {a: ARMS[a] for a in args.arms}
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
                 seeds=args.seeds, arms=arms, cfg_options=args.cfg_options)
    return 0
