"""2D instance files: what an off-the-shelf instance segmentor produced for
every camera image of a dataset (format in docs/architecture.md, "2D instance
file"), their reader / writer, and a converter from COCO-style results.

An entry of an image is ``{'category': str, 'score': float, 'bbox': [x1, y1,
x2, y2], 'segmentation': {'size': [H, W], 'counts': str}}`` with the mask as
COCO compressed RLE, in original image pixels.
"""
from __future__ import annotations

import json
import os
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Union

import numpy as np
from pycocotools import mask as mask_utils

from ..structures.classes import NUSCENES_CLASSES
from ..utils.io import atomic_write

PathLike = Union[str, os.PathLike]
FORMAT_NAME = 'iabev-instances2d'
FORMAT_VERSION = 1
ENTRY_KEYS = ('category', 'score', 'bbox', 'segmentation')


def encode_mask(mask: np.ndarray) -> Dict[str, object]:
    """COCO compressed RLE of an (H, W) boolean mask, ``counts`` as str."""
    if mask.ndim != 2:
        raise ValueError(f'encode_mask: expected an (H, W) mask, got shape {mask.shape}')
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {'size': [int(rle['size'][0]), int(rle['size'][1])],
            'counts': rle['counts'].decode('ascii')}


def decode_mask(rle: Mapping[str, object]) -> np.ndarray:
    """(H, W) bool mask of a COCO RLE (``counts`` str or bytes)."""
    counts = rle['counts']
    obj = {'size': list(rle['size']),
           'counts': counts.encode('ascii') if isinstance(counts, str) else counts}
    return mask_utils.decode(obj).astype(bool)


def mask_bbox(mask: np.ndarray) -> List[float]:
    """Tight ``[x1, y1, x2, y2]`` (pixel edges, x2/y2 exclusive) of a mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError('mask_bbox: empty mask')
    return [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]


def _check_entry(entry: Mapping, classes: Sequence[str], where: str) -> None:
    missing = [k for k in ENTRY_KEYS if k not in entry]
    if missing:
        raise ValueError(f'{where}: instance entry lacks keys {missing}; '
                         f'expected {list(ENTRY_KEYS)}')
    if entry['category'] not in classes:
        raise ValueError(f'{where}: unknown category {entry["category"]!r}; '
                         f'expected one of {list(classes)}')
    seg = entry['segmentation']
    if not isinstance(seg, Mapping) or 'size' not in seg or 'counts' not in seg:
        raise ValueError(f'{where}: segmentation must be a COCO RLE dict with '
                         f"'size' and 'counts', got {type(seg).__name__}")
    if len(entry['bbox']) != 4:
        raise ValueError(f'{where}: bbox must be [x1, y1, x2, y2], got {entry["bbox"]}')


def dump_instances2d(images: Mapping[str, Sequence[Mapping]], path: PathLike,
                     classes: Sequence[str] = NUSCENES_CLASSES) -> None:
    """Write a 2D instance file atomically (entries are validated first)."""
    out = {}
    for img, entries in images.items():
        rows = []
        for i, e in enumerate(entries):
            _check_entry(e, classes, f'{path}: images[{img!r}][{i}]')
            rows.append({'category': e['category'], 'score': round(float(e['score']), 4),
                         'bbox': [round(float(v), 2) for v in e['bbox']],
                         'segmentation': {'size': [int(v) for v in e['segmentation']['size']],
                                          'counts': e['segmentation']['counts']}})
        out[img] = rows
    doc = {'format': FORMAT_NAME, 'version': FORMAT_VERSION, 'classes': list(classes),
           'images': out}
    with atomic_write(path) as f:
        json.dump(doc, f, separators=(',', ':'))


def load_instances2d(path: PathLike, classes: Sequence[str] = NUSCENES_CLASSES
                     ) -> Dict[str, List[dict]]:
    """Read a 2D instance file.

    Args:
        path: the JSON file.
        classes: class names the caller knows; every entry's category must
            be one of them.

    Returns:
        image path (relative to the data root) -> list of entries, each with
        the file's keys plus ``'label'`` (index of its category in ``classes``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: wrong ``format`` / ``version`` key, malformed entry, or a
            category not in ``classes`` (the message names file and class).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'2D instance file not found: {path}')
    with open(path) as f:
        doc = json.load(f)
    if not isinstance(doc, dict) or doc.get('format') != FORMAT_NAME:
        got = doc.get('format') if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f'{path}: not a 2D instance file: format is {got!r}, '
                         f'expected {FORMAT_NAME!r} (convert COCO results with '
                         '`iabev convert-instances`)')
    if doc.get('version') != FORMAT_VERSION:
        raise ValueError(f'{path}: unsupported version {doc.get("version")!r}, '
                         f'expected {FORMAT_VERSION}')
    if 'images' not in doc or not isinstance(doc['images'], dict):
        raise ValueError(f"{path}: missing 'images' mapping (image path -> entries)")
    lookup = {c: i for i, c in enumerate(classes)}
    out = {}
    for img, entries in doc['images'].items():
        rows = []
        for i, e in enumerate(entries):
            _check_entry(e, classes, f'{path}: images[{img!r}][{i}]')
            rows.append(dict(e, label=lookup[e['category']]))
        out[img] = rows
    return out


def convert_coco_results(results: Iterable[Mapping], coco: Mapping,
                         classes: Sequence[str] = NUSCENES_CLASSES,
                         category_map: Optional[Mapping[str, str]] = None,
                         skip_unknown: bool = False, score_thr: float = 0.0,
                         source: str = 'COCO results') -> Dict[str, List[dict]]:
    """COCO-style results -> our per-image entries.

    Args:
        results: list of ``{image_id, category_id, score, segmentation, bbox}``
            with ``bbox`` as COCO ``[x, y, w, h]`` and ``segmentation`` a
            COCO RLE (str / bytes counts, or uncompressed) or polygons.
        coco: a COCO dataset dict with ``images`` (``id``, ``file_name``,
            ``height``, ``width``) and ``categories`` (``id``, ``name``).
        classes: the output classes.
        category_map: renames COCO category names (e.g. ``person`` ->
            ``pedestrian``) before the class check.
        skip_unknown: drop results whose category is not in ``classes``
            instead of raising.
        score_thr: drop results below this score.
        source: name of the input for error messages.
    """
    for key in ('images', 'categories'):
        if key not in coco:
            raise KeyError(f"{source}: COCO images file lacks '{key}'")
    category_map = dict(category_map or {})
    images = {im['id']: im for im in coco['images']}
    names = {c['id']: category_map.get(c['name'], c['name']) for c in coco['categories']}
    out: Dict[str, List[dict]] = {im['file_name']: [] for im in coco['images']}
    for i, r in enumerate(results):
        for key in ('image_id', 'category_id', 'score', 'segmentation'):
            if key not in r:
                raise KeyError(f'{source}: result [{i}] lacks {key!r}')
        if r['image_id'] not in images:
            raise KeyError(f'{source}: result [{i}] has image_id {r["image_id"]} '
                           'not in the COCO images file')
        if r['category_id'] not in names:
            raise KeyError(f'{source}: result [{i}] has category_id {r["category_id"]} '
                           'not in the COCO categories')
        name = names[r['category_id']]
        if name not in classes:
            if skip_unknown:
                continue
            raise ValueError(f'{source}: result [{i}] has category {name!r} that is not '
                             f'one of {list(classes)} (map it with --category-map '
                             'or pass --skip-unknown)')
        if float(r['score']) < score_thr:
            continue
        im = images[r['image_id']]
        h, w = int(im['height']), int(im['width'])
        seg = r['segmentation']
        if isinstance(seg, list):                 # polygons
            rle = mask_utils.merge(mask_utils.frPyObjects(seg, h, w))
        elif isinstance(seg.get('counts'), list):  # uncompressed RLE
            rle = mask_utils.frPyObjects(seg, h, w)
        else:
            counts = seg['counts']
            rle = {'size': list(seg['size']),
                   'counts': counts.encode('ascii') if isinstance(counts, str) else counts}
        if list(rle['size']) != [h, w]:
            raise ValueError(f'{source}: result [{i}] mask size {list(rle["size"])} differs '
                             f'from image {im["file_name"]} size {[h, w]}')
        if 'bbox' in r:
            x, y, bw, bh = (float(v) for v in r['bbox'])
        else:
            x, y, bw, bh = (float(v) for v in mask_utils.toBbox(rle))
        counts = rle['counts']
        out[im['file_name']].append({
            'category': name, 'score': float(r['score']), 'bbox': [x, y, x + bw, y + bh],
            'segmentation': {'size': [h, w], 'counts': counts.decode('ascii')
                             if isinstance(counts, bytes) else counts}})
    return out


def convert_coco_files(results_path: PathLike, images_path: PathLike, out_path: PathLike,
                       classes: Sequence[str] = NUSCENES_CLASSES,
                       category_map: Optional[Mapping[str, str]] = None,
                       skip_unknown: bool = False, score_thr: float = 0.0) -> int:
    """File version of :func:`convert_coco_results`; returns the entry count."""
    for p in (results_path, images_path):
        if not os.path.isfile(p):
            raise FileNotFoundError(f'convert-instances: file not found: {p}')
    with open(results_path) as f:
        results = json.load(f)
    if not isinstance(results, list):
        raise ValueError(f'{results_path}: expected a JSON list of COCO results, '
                         f'got {type(results).__name__}')
    with open(images_path) as f:
        coco = json.load(f)
    images = convert_coco_results(results, coco, classes, category_map, skip_unknown,
                                  score_thr, source=os.fspath(results_path))
    dump_instances2d(images, out_path, classes)
    return sum(len(v) for v in images.values())
