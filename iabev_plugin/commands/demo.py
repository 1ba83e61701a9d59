"""``iabev demo``: the main job (render, train, evaluate, draw)."""
from __future__ import annotations

import argparse

from iabev_plugin.utils.cli_args import int_in
from iabev_plugin.utils.config import CfgOptionsAction
from iabev_plugin.engine.console import (add_verbose_argument, set_bars,
                                         set_verbose)


def add_parser(sub) -> None:
    from iabev_plugin.apis.demo import (DEFAULT_WORLD, DEMO_CONFIGS,
                                        FINE_TUNE_ITERS, HEAD, HEADS,
                                        PRETRAIN_SEED, WARM_START_CONFIG,
                                        WARM_START_WORLD, WARM_START_WORLDS,
                                        WARM_START_ITERS)
    p = sub.add_parser(
        'demo', help='render the synthetic worlds; train a BEVDepth warm start '
        'on one (cached), fine-tune BEVDepth and IA-BEV from it at an equal '
        'budget on the other, evaluate both on its val split, draw')
    p.add_argument('--head', choices=HEADS, default=HEAD,
                   help="the centre head of both default configs: 'light' "
                   '(default; regression branches without their hidden '
                   "convolution, learns faster in the demo's schedule) or "
                   "'full' (BEVDepth's, the fidelity protocol's configs)")
    p.add_argument('--config', default=None,
                   help='the IA-BEV config (default: by --head, '
                   f"{DEMO_CONFIGS[HEAD]['iabev']})")
    p.add_argument('--baseline-config', default=None,
                   help='the BEVDepth config (warm start and baseline arm; '
                   f"default: by --head, {DEMO_CONFIGS[HEAD]['bevdepth']})")
    p.add_argument('--work-dir', default='work_dirs/demo')
    p.add_argument('--data-root', default='data/synthetic_demo')
    p.add_argument('--scenes', type=int_in(1), default=DEFAULT_WORLD['num_scenes'])
    p.add_argument('--samples-per-scene', type=int_in(1),
                   default=DEFAULT_WORLD['samples_per_scene'])
    p.add_argument('--image-size', type=int_in(16), nargs=2, metavar=('H', 'W'),
                   default=list(DEFAULT_WORLD['image_size']))
    p.add_argument('--seed', type=int_in(0), default=DEFAULT_WORLD['seed'])
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction)
    p.add_argument('--pretrain-data-root', default=None,
                   help='the pre-training world (default: <data-root>_pretrain)')
    p.add_argument('--pretrain-seed', type=int_in(0), default=PRETRAIN_SEED,
                   help='seed of the pre-training world (its other parameters '
                   'are the demo world\'s)')
    p.add_argument('--warm-start-world', choices=WARM_START_WORLDS,
                   default=WARM_START_WORLD,
                   help="where the warm start trains: 'pretrain', a "
                   'pre-training world of --pretrain-seed (default; the '
                   "fidelity protocol in miniature), or 'demo', the demo "
                   "world's own train split")
    p.add_argument('--warm-start-config', default=WARM_START_CONFIG,
                   help='the BEVDepth config of the warm start (default: '
                   '--baseline-config; the cache is keyed by its digest)')
    p.add_argument('--warm-start-iters', type=int_in(1), default=WARM_START_ITERS)
    p.add_argument('--iters', type=int_in(1), default=FINE_TUNE_ITERS,
                   help='fine-tuning iterations of each arm')
    p.add_argument('--train-seed', type=int_in(0), default=0)
    p.add_argument('--from-scratch', action='store_true',
                   help='the earlier demo: train --config from scratch with '
                   'its own schedule (no warm start)')
    p.add_argument('--compare', action='store_true',
                   help='with --from-scratch: also train the baseline config '
                   '(same data, seed and --cfg-options; its own schedule) and '
                   'print both side by side')
    p.add_argument('--no-progress', action='store_true',
                   help='no progress bars')
    add_verbose_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401
    set_verbose(args.verbose)   # bars; mmengine's dumps to the log file
    set_bars(not args.no_progress)
    from iabev_plugin.apis import run_demo
    from iabev_plugin.utils.io import check_outputs_apart
    # the runs' folders must not go into a world (nor a world into them)
    check_outputs_apart({'--work-dir': args.work_dir},
                        {'--data-root': args.data_root,
                         '--pretrain-data-root': args.pretrain_data_root})
    from iabev_plugin.apis.demo import DEMO_CONFIGS
    configs = DEMO_CONFIGS[args.head]
    run_demo(work_dir=args.work_dir, data_root=args.data_root,
             config=args.config or configs['iabev'],
             cfg_options=args.cfg_options,
             num_scenes=args.scenes, samples_per_scene=args.samples_per_scene,
             image_size=args.image_size, seed=args.seed,
             compare=args.compare,
             baseline_config=args.baseline_config or configs['bevdepth'],
             warm_start_config=args.warm_start_config,
             progress=not args.no_progress, from_scratch=args.from_scratch,
             pretrain_data_root=args.pretrain_data_root,
             pretrain_seed=args.pretrain_seed,
             warm_start_world=args.warm_start_world,
             warm_start_iters=args.warm_start_iters, iters=args.iters,
             train_seed=args.train_seed)
    return 0
