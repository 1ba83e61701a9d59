"""``iabev browse CONFIG --index I --out x.png``: look at one pipeline sample.

Builds the train (or val) dataset of an mmengine config, runs its pipeline on
sample ``I`` and draws frame T: the six camera images with the projected GT
boxes, the LiDAR depth points (``gt_depth``) and the 2D instance masks, and
beside them the bird's-eye view with the GT boxes and the LiDAR points, all
in the augmented LiDAR(T) frame the model sees.
"""
from __future__ import annotations

import argparse

from iabev_plugin.utils.cli_args import float_in, int_in
import copy
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from iabev_plugin.utils.config import CfgOptionsAction

# BEV extent (x_min, y_min, x_max, y_max) when the config has no ``bev`` grid.
DEFAULT_BEV_RANGE = (-51.2, -51.2, 51.2, 51.2)
SIDE_GAP = 8          # pixels between the camera mosaic and the BEV
MIN_BEV_PIXELS = 400  # the BEV is as tall as the camera rows, at least this
HEADER_HEIGHT = 34    # title strip over the whole picture
HEADER_TEXT_SCALE = 0.6
# --scale range: below, a 256x704 tile is under 13 pixels high (the boxes and
# labels cannot be drawn); above, six tiles make a picture of ~100 M pixels.
MIN_SCALE = 0.05
MAX_SCALE = 8.0


def add_parser(sub) -> None:
    p = sub.add_parser(
        'browse', help='draw one dataset sample (cameras + BEV) to a picture')
    p.add_argument('config', help='mmengine config file')
    p.add_argument('--index', type=int_in(0), default=0,
                   help='sample index in the dataset (default 0)')
    p.add_argument('--out', required=True,
                   help='output picture (.png or .jpg)')
    p.add_argument('--split', choices=['train', 'val', 'test'],
                   default='train', help='which dataloader\'s dataset to '
                   'build (default train: shows the training augmentation)')
    p.add_argument('--scale', type=float_in(MIN_SCALE, MAX_SCALE), default=1.0,
                   help='size of the camera tiles relative to the pipeline '
                   f'images ({MIN_SCALE}..{MAX_SCALE}; default 1)')
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction,
                   help='override config keys, e.g. '
                   'train_dataloader.dataset.data_root=data/x')
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mmengine.registry import init_default_scope

    import iabev_plugin  # noqa: F401  (registers the iabev modules)
    from ..visualization import save_image
    from iabev_plugin.utils.config import load_config

    from ..utils.validation import check_output_file
    if not args.scale > 0:   # NaN included
        raise ValueError(f'--scale: expected a positive number, got '
                         f'{args.scale}')
    import cv2
    out = check_output_file(args.out, '--out')
    from ..utils.io import check_outputs_apart
    check_outputs_apart({'--out': out}, {'config': args.config})
    if not cv2.haveImageWriter(str(out)):
        raise ValueError(f'--out {out}: expected a picture file name such as '
                         'x.png or x.jpg (OpenCV writes no such format)')
    cfg = load_config(args.config, args.cfg_options)
    init_default_scope(cfg.get('default_scope', 'iabev'))
    key = f'{args.split}_dataloader'
    if cfg.get(key) is None or cfg[key].get('dataset') is None:
        raise KeyError(f'{args.config}: the config has no {key}.dataset')
    dataset = build_dataset(cfg[key].dataset)
    packed, points, info = load_sample(dataset, args.index)
    bev = cfg.get('bev')
    bev_range = (DEFAULT_BEV_RANGE if bev is None else
                 (bev['x'][0], bev['y'][0], bev['x'][1], bev['y'][1]))
    title = f'{args.split}[{args.index}]'
    img = render_sample(packed, points,
                        classes=dataset.metainfo.get('classes'),
                        bev_range=bev_range, scale=args.scale,
                        channel_order=_channel_order(dataset), title=title)
    save_image(args.out, img)
    print(f'wrote {args.out} ({img.shape[1]}x{img.shape[0]}): '
          f'{title}, token {info.get("token", "?")}')
    return 0


def build_dataset(dataset_cfg: Any):
    """The dataset of a dataloader config (registry scope must be set)."""
    from ..registry import DATASETS
    return DATASETS.build(copy.deepcopy(dataset_cfg))


def _pipeline_of(dataset):
    """The Compose of a dataset, looking through wrappers (``.dataset``)."""
    inner = dataset
    while not hasattr(inner, 'pipeline') and hasattr(inner, 'dataset'):
        inner = inner.dataset
    if not hasattr(inner, 'pipeline'):
        raise ValueError(f'{type(dataset).__name__}: found no pipeline to run')
    return inner.pipeline


def _channel_order(dataset) -> str:
    """'bgr' if the pipeline's image loader keeps OpenCV's BGR order."""
    for t in getattr(_pipeline_of(dataset), 'transforms', []):
        if hasattr(t, 'to_rgb'):
            return 'rgb' if t.to_rgb else 'bgr'
    return 'rgb'


def load_sample(dataset, index: int
                ) -> Tuple[Dict[str, Any], Optional[np.ndarray], dict]:
    """Run the pipeline on sample ``index`` and keep the LiDAR points.

    The packed sample has no points (``docs/architecture.md``): the pipeline
    is run one transform at a time and the last ``results['points']`` before
    packing is kept (after BEV augmentation, so in the augmented LiDAR(T)
    frame).  A pipeline that never loads points gets them re-loaded from the
    info's ``lidar_path`` and moved by the sample's ``bda``.

    Returns:
        (packed, points (P, >=3) or None, info dict of the sample).
    """
    if not 0 <= index < len(dataset):
        raise ValueError(f'--index {index}: the dataset has {len(dataset)} '
                         f'samples (0..{len(dataset) - 1})')
    info = dataset.get_data_info(index)
    results = copy.deepcopy(info)
    points = None
    for t in _pipeline_of(dataset).transforms:
        results = t(results)
        if results is None:
            raise ValueError(f'sample {index}: transform {t!r} dropped it')
        if isinstance(results, dict) and 'points' in results:
            points = results['points']
    if not isinstance(results, dict) or 'data_samples' not in results:
        got = (sorted(results) if isinstance(results, dict)
               else type(results).__name__)
        raise ValueError(f'sample {index}: the pipeline must end with '
                         'PackTemporalInputs (inputs + data_samples), got '
                         f'{got}')
    if points is None and info.get('lidar_path'):
        points = _reload_points(info['lidar_path'],
                                results['data_samples'].geometry['bda'])
    return results, (None if points is None else np.asarray(points)), info


def _reload_points(lidar_path: str, bda) -> np.ndarray:
    from ..datasets.transforms.loading import LoadLidarPoints
    from ..structures.geometry import transform_points
    pts = LoadLidarPoints()(dict(lidar_path=lidar_path))['points']
    return transform_points(pts, np.asarray(bda, np.float64))


def _ego_heading(lidar2ego, bda) -> Optional[float]:
    """Ego +x (forward) direction in the augmented LiDAR frame, radians."""
    if lidar2ego is None:
        return None
    fwd = np.linalg.inv(np.asarray(lidar2ego, np.float64))[:3, :3] @ [1, 0, 0]
    fwd = np.asarray(bda, np.float64)[:3, :3] @ fwd
    return float(np.arctan2(fwd[1], fwd[0]))


def _up_axis(heading: Optional[float]) -> str:
    """The picture axis (+x, +y, -x, -y) closest to the ego's forward."""
    if heading is None:
        return 'x'
    k = int(np.round(heading / (np.pi / 2))) % 4
    return ('x', 'y', '-x', '-y')[k]


def render_sample(packed: Dict[str, Any], points: Optional[np.ndarray] = None,
                  classes: Optional[Sequence[str]] = None,
                  bev_range: Sequence[float] = DEFAULT_BEV_RANGE,
                  scale: float = 1.0, channel_order: str = 'rgb',
                  title: Optional[str] = None) -> np.ndarray:
    """Frame T of a packed sample: camera mosaic | BEV, as one RGB image.

    Args:
        packed: ``{'inputs': {'imgs': (F, N, 3, H, W)}, 'data_samples':
            Det3DDataSample}`` as ``PackTemporalInputs`` makes it.
        points: (P, >=3) LiDAR points in the augmented LiDAR(T) frame.
        classes: class names of the labels (default: nuScenes).
    """
    from ..structures.classes import CAMERA_NAMES, NUSCENES_CLASSES
    from ..visualization import draw_bev, draw_multiview
    from ..visualization.common import (PANEL_BG, draw_text,
                                        stack_horizontal, stack_vertical,
                                        to_numpy)

    classes = tuple(classes or NUSCENES_CLASSES)
    sample = packed['data_samples']
    imgs = to_numpy(packed['inputs']['imgs'])
    if imgs.ndim != 5:
        raise ValueError(f"inputs['imgs']: expected (F, N, 3, H, W), got "
                         f'{imgs.shape}')
    num_cams = imgs.shape[1]
    meta = sample.metainfo
    names = list(meta.get('cam_names') or CAMERA_NAMES[:num_cams])
    geometry = {k: sample.geometry[k]
                for k in ('cam2img', 'cam2lidar', 'img_aug', 'bda')}
    gt = sample.gt_instances_3d
    boxes, labels = to_numpy(gt.bboxes_3d), to_numpy(gt.labels_3d)

    depth = to_numpy(sample.gt_depth) if hasattr(sample, 'gt_depth') else None
    masks = mask_index = mask_labels = None
    if hasattr(sample, 'instances_2d'):
        inst = sample.instances_2d
        keep = to_numpy(inst.frame_index) == 0 if 'frame_index' in inst \
            else np.ones(len(inst), bool)
        masks = to_numpy(inst.masks)[keep]
        mask_index = to_numpy(inst.img_index)[keep]
        mask_labels = to_numpy(inst.labels)[keep]

    parts = [f'{len(boxes)} GT boxes']
    if meta.get('scene_name'):
        parts.insert(0, f"scene {meta['scene_name']}")
    if meta.get('prev_is_self'):
        parts.append('first frame of its scene')
    head = '  |  '.join(([title] if title else []) + parts)
    mosaic = draw_multiview(
        imgs[0], geometry, boxes, labels, depth=depth, masks=masks,
        mask_img_index=mask_index, mask_labels=mask_labels,
        camera_names=names, classes=classes, scale=scale,
        channel_order=channel_order)

    bda = to_numpy(sample.geometry['bda'])
    heading = _ego_heading(meta.get('lidar2ego'), bda)
    # The BEV (with its title and legend) as tall as the camera mosaic: the
    # legend's height depends on the width, so adjust the size twice.
    span = max(bev_range[2] - bev_range[0], bev_range[3] - bev_range[1])
    canvas_px = mosaic.shape[0]
    for _ in range(3):
        bev = draw_bev(points, boxes, labels, bev_range=bev_range,
                       resolution=span / canvas_px, up=_up_axis(heading),
                       ego_heading=heading, classes=classes,
                       title='BEV (augmented LiDAR frame)')
        if bev.shape[0] == mosaic.shape[0] or canvas_px == MIN_BEV_PIXELS:
            break
        canvas_px = max(canvas_px - (bev.shape[0] - mosaic.shape[0]),
                        MIN_BEV_PIXELS)
    body = stack_horizontal([mosaic, bev], gap=SIDE_GAP)
    bar = np.full((HEADER_HEIGHT, body.shape[1], 3), PANEL_BG, np.uint8)
    draw_text(bar, head, (8, HEADER_HEIGHT - 6), scale=HEADER_TEXT_SCALE,
              bg=None)
    return stack_vertical([bar, body])
