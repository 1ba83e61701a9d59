"""``iabev make-synthetic``: render the synthetic world as a nuScenes database."""
from __future__ import annotations

import argparse

from iabev_plugin.utils.cli_args import int_in


def add_parser(subparsers) -> argparse.ArgumentParser:
    from ..datasets.synthetic.generator import DEFAULT_IMAGE_SIZE, SUPPORTED_VERSIONS
    p = subparsers.add_parser(
        'make-synthetic', help='render a synthetic street world as a nuScenes database',
        description='Render a synthetic street world (6 cameras, 32-beam LiDAR, 3D '
                    'annotations, simulated 2D instance segmentor) as a nuScenes '
                    'database that nuscenes-devkit loads.')
    p.add_argument('--out', required=True, help='dataroot to create')
    p.add_argument('--scenes', type=int_in(1), default=10, help='number of scenes (default 10)')
    p.add_argument('--val-scenes', type=int_in(0), default=None,
                   help='scenes with val-split names (default: one in five)')
    p.add_argument('--samples-per-scene', type=int_in(1), default=30,
                   help='2 Hz key frames per scene (default 30)')
    p.add_argument('--cams', type=int_in(1, 6), default=6, help='cameras, 1..6 (default 6)')
    p.add_argument('--image-size', type=int_in(16), nargs=2, metavar=('H', 'W'),
                   default=list(DEFAULT_IMAGE_SIZE),
                   help='image height and width (default %(default)s)')
    p.add_argument('--seed', type=int_in(0), default=0)
    p.add_argument('--version', default='v1.0-trainval', choices=SUPPORTED_VERSIONS)
    p.add_argument('--moving-share', default=None, metavar='SHARES',
                   help="share of moving annotations per class: a preset "
                        "('nuscenes-mini': nuScenes v1.0-mini attribute counts) "
                        "or CLASS=SHARE pairs, e.g. 'car=0.3,pedestrian=0.77' "
                        "(default: the world's own shares)")
    p.add_argument('--overwrite', action='store_true',
                   help='replace a non-empty --out')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from ..datasets.synthetic import make_synthetic_world
    from ..datasets.synthetic.moving_share import parse_moving_share
    shares = None if args.moving_share is None else \
        parse_moving_share(args.moving_share)
    root = make_synthetic_world(
        args.out, num_scenes=args.scenes, samples_per_scene=args.samples_per_scene,
        num_cams=args.cams, image_size=tuple(args.image_size), seed=args.seed,
        version=args.version, progress=not args.no_progress,
        num_val_scenes=args.val_scenes, overwrite=args.overwrite,
        moving_share=shares)
    print(f'synthetic world written to {root}')
    return 0
