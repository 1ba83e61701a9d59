"""``iabev convert-instances``: COCO-style segmentor results -> 2D instance file."""
from __future__ import annotations

import argparse

from iabev_plugin.utils.cli_args import UniqueValues, float_in

from ..structures.classes import NUSCENES_CLASSES


def _pair(text: str):
    if '=' not in text:
        raise argparse.ArgumentTypeError(f'expected COCO_NAME=CLASS, got {text!r}')
    a, b = text.split('=', 1)
    return a, b


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        'convert-instances', help='convert COCO-style instance results to a 2D instance file',
        description='Convert COCO-style instance segmentation results (a list of '
                    '{image_id, category_id, score, segmentation, bbox}) into the '
                    'iabev 2D instance file (docs/architecture.md).')
    p.add_argument('results', help='COCO results JSON (list of detections)')
    p.add_argument('--images', required=True,
                   help="COCO JSON with 'images' (id, file_name relative to the data "
                        "root, height, width) and 'categories' (id, name)")
    p.add_argument('--out', required=True, help='output 2D instance file')
    p.add_argument('--classes', nargs='+', default=list(NUSCENES_CLASSES),
                   choices=NUSCENES_CLASSES, action=UniqueValues,
                   metavar='CLASS',
                   help='output classes (default: the 10 nuScenes detection classes)')
    p.add_argument('--category-map', nargs='*', type=_pair, default=[],
                   metavar='COCO_NAME=CLASS', help='rename COCO categories, e.g. person=pedestrian')
    p.add_argument('--skip-unknown', action='store_true',
                   help='drop detections whose category is not in --classes')
    p.add_argument('--score-thr', type=float_in(0.0, 1.0), default=0.0,
                   help='keep detections scoring at least this (0..1)')
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from ..datasets.instance_files import convert_coco_files
    from ..utils.io import check_outputs_apart
    sources = [a for a, _ in args.category_map]
    repeated = sorted({a for a in sources if sources.count(a) > 1})
    if repeated:
        raise ValueError(f'--category-map: {repeated} mapped more than once '
                         '(each COCO name gets one class)')
    check_outputs_apart({'--out': args.out},
                        {'results file': args.results,
                         '--images file': args.images})
    n = convert_coco_files(args.results, args.images, args.out, args.classes,
                           dict(args.category_map), args.skip_unknown, args.score_thr)
    print(f'{n} instances written to {args.out}')
    return 0
