"""``iabev demo``: the main job (render, train, evaluate, draw)."""
from __future__ import annotations

import argparse

from iabev_plugin.utils.config import CfgOptionsAction


def add_parser(sub) -> None:
    from iabev_plugin.apis.demo import DEFAULT_CONFIG, DEFAULT_WORLD
    p = sub.add_parser('demo', help='render the synthetic world, train, '
                       'evaluate on its val split and draw the results')
    p.add_argument('--config', default=DEFAULT_CONFIG)
    p.add_argument('--work-dir', default='work_dirs/demo')
    p.add_argument('--data-root', default='data/synthetic_demo')
    p.add_argument('--scenes', type=int, default=DEFAULT_WORLD['num_scenes'])
    p.add_argument('--samples-per-scene', type=int,
                   default=DEFAULT_WORLD['samples_per_scene'])
    p.add_argument('--image-size', type=int, nargs=2, metavar=('H', 'W'),
                   default=list(DEFAULT_WORLD['image_size']))
    p.add_argument('--seed', type=int, default=DEFAULT_WORLD['seed'])
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction)
    p.add_argument('--compare', action='store_true',
                   help='also train the BEVDepth baseline (same data, seed and '
                   '--cfg-options; its own config\'s schedule) and print both '
                   'side by side')
    p.add_argument('--no-progress', action='store_true')
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401
    from iabev_plugin.apis import run_demo
    run_demo(work_dir=args.work_dir, data_root=args.data_root,
             config=args.config, cfg_options=args.cfg_options,
             num_scenes=args.scenes, samples_per_scene=args.samples_per_scene,
             image_size=args.image_size, seed=args.seed,
             compare=args.compare, progress=not args.no_progress)
    return 0
