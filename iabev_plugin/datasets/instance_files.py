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
from ..utils.validation import (check_class_list, check_integer, check_number,
                                check_output_file, check_polygons, check_rle,
                                check_uncompressed_rle, read_json)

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


def check_entry_values(entry: Mapping, where: str,
                       image_hw: Optional[Sequence[int]] = None) -> None:
    """The values of one instance entry: a finite score in [0, 1], a finite
    bbox, an RLE mask (of the image size, if given) whose runs cover its
    size exactly.

    Raises:
        ValueError: naming ``where`` (file, image, instance) and the value.
    """
    check_number(entry['score'], f'{where}: score', 0.0, 1.0)
    bbox = entry['bbox']
    if not isinstance(bbox, (list, tuple)) or len(bbox) != 4:
        raise ValueError(f'{where}: bbox must be [x1, y1, x2, y2], got {bbox}')
    x1, y1, x2, y2 = (check_number(v, f'{where}: bbox {list(bbox)}')
                      for v in bbox)
    if x2 < x1 or y2 < y1:
        raise ValueError(f'{where}: bbox {list(bbox)} must be [x1, y1, x2, y2] '
                         'with x2 >= x1 and y2 >= y1')
    check_rle(entry['segmentation'], where,
              None if image_hw is None else tuple(image_hw))


def _check_entry(entry: Mapping, classes: Sequence[str], where: str,
                 values: bool = True) -> None:
    """One instance entry: keys and category, and with ``values`` its
    values (:func:`check_entry_values`)."""
    if not isinstance(entry, Mapping):
        raise ValueError(f'{where}: an instance entry must be a dict, got '
                         f'{type(entry).__name__}')
    missing = [k for k in ENTRY_KEYS if k not in entry]
    if missing:
        raise ValueError(f'{where}: instance entry lacks keys {missing}; '
                         f'expected {list(ENTRY_KEYS)}')
    if entry['category'] not in classes:
        raise ValueError(f'{where}: unknown category {entry["category"]!r}; '
                         f'expected one of {list(classes)}')
    if values:
        check_entry_values(entry, where)


def dump_instances2d(images: Mapping[str, Sequence[Mapping]], path: PathLike,
                     classes: Sequence[str] = NUSCENES_CLASSES) -> None:
    """Write a 2D instance file atomically (entries are validated first)."""
    check_output_file(path, '2D instance file')
    check_class_list(classes, f'{path} (being written): classes')
    out = {}
    for img, entries in images.items():
        rows = []
        for i, e in enumerate(entries):
            _check_entry(e, classes, f'{path} (being written): '
                                     f'images[{img!r}][{i}]')
            rows.append({'category': e['category'], 'score': round(float(e['score']), 4),
                         'bbox': [round(float(v), 2) for v in e['bbox']],
                         'segmentation': {'size': [int(v) for v in e['segmentation']['size']],
                                          'counts': e['segmentation']['counts']}})
        out[img] = rows
    doc = {'format': FORMAT_NAME, 'version': FORMAT_VERSION, 'classes': list(classes),
           'images': out}
    with atomic_write(path) as f:
        json.dump(doc, f, separators=(',', ':'))


def load_instances2d(path: PathLike, classes: Sequence[str] = NUSCENES_CLASSES,
                     check_values: bool = True) -> Dict[str, List[dict]]:
    """Read a 2D instance file.

    Args:
        path: the JSON file.
        classes: class names the caller knows; every entry's category must
            be one of them.
        check_values: check every entry's values too (score, bbox, RLE
            runs: :func:`check_entry_values`, ~50 us an entry).  The
            ``LoadInstances2D`` transform passes False and checks the
            entries of an image when it first decodes them (a real nuScenes
            file has millions, each data-loader worker reads the file).

    Returns:
        image path (relative to the data root) -> list of entries, each with
        the file's keys plus ``'label'`` (index of its category in ``classes``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: wrong ``format`` / ``version`` key, malformed entry, a
            category not in ``classes``, a bad value (the message names the
            file, the image, the instance and the class / value).
    """
    path = os.fspath(path)
    doc = read_json(path, '2D instance file')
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
        if not isinstance(entries, list):
            raise ValueError(f'{path}: images[{img!r}] must be a list of '
                             f'instances, got {type(entries).__name__}')
        rows = []
        for i, e in enumerate(entries):
            _check_entry(e, classes, f'{path}: images[{img!r}][{i}]',
                         values=check_values)
            rows.append(dict(e, label=lookup[e['category']]))
        out[img] = rows
    return out


def convert_coco_results(results: Iterable[Mapping], coco: Mapping,
                         classes: Sequence[str] = NUSCENES_CLASSES,
                         category_map: Optional[Mapping[str, str]] = None,
                         skip_unknown: bool = False, score_thr: float = 0.0,
                         source: str = 'COCO results',
                         images_source: str = 'COCO images file'
                         ) -> Dict[str, List[dict]]:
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
        source: name of the results input for error messages.
        images_source: name of the ``coco`` input for error messages.

    Raises:
        KeyError / ValueError: naming the input, the result and the image: a
            missing key, an unknown image / category, a score that is not a
            finite number in [0, 1], a mask of another size, an RLE string
            whose runs do not cover the image.
    """
    if not isinstance(coco, Mapping):
        raise ValueError(f'{images_source}: expected a COCO dict with '
                         f"'images' and 'categories', got {type(coco).__name__}")
    for key in ('images', 'categories'):
        if key not in coco:
            raise KeyError(f"{images_source}: COCO images file lacks '{key}'")
    check_class_list(classes, 'classes (--classes)')
    category_map = dict(category_map or {})
    outside = {a: b for a, b in category_map.items() if b not in classes}
    if outside:
        raise ValueError(f'category map (--category-map) {outside}: targets '
                         f'{sorted(set(outside.values()))} are not among the '
                         f'output classes {list(classes)}')
    for i, im in enumerate(coco['images']):
        missing = [k for k in ('id', 'file_name', 'height', 'width')
                   if not isinstance(im, Mapping) or k not in im]
        if missing:
            raise KeyError(f'{images_source}: images[{i}] lacks {missing}')
        for key in ('height', 'width'):
            check_integer(im[key], f'{images_source}: images[{i}] '
                          f'({im["file_name"]}) {key}', low=1)
    for i, c in enumerate(coco['categories']):
        if not isinstance(c, Mapping) or 'id' not in c or 'name' not in c:
            raise KeyError(f"{images_source}: categories[{i}] lacks 'id' / "
                           "'name'")
    coco_names = {c['name'] for c in coco['categories']}
    unused = sorted(set(category_map) - coco_names)
    if unused:
        # a typo ('persn=pedestrian') would leave the real name unmapped
        raise ValueError(f'category map (--category-map): {unused} not among '
                         f"{images_source}'s categories {sorted(coco_names)}")
    images = {im['id']: im for im in coco['images']}
    names = {c['id']: category_map.get(c['name'], c['name']) for c in coco['categories']}
    out: Dict[str, List[dict]] = {im['file_name']: [] for im in coco['images']}
    for i, r in enumerate(results):
        if not isinstance(r, Mapping):
            raise ValueError(f'{source}: result [{i}] must be a dict, got '
                             f'{type(r).__name__}')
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
        im = images[r['image_id']]
        where = f'{source}: result [{i}] (image {im["file_name"]})'
        score = check_number(r['score'], f'{where}: score', 0.0, 1.0)
        if score < score_thr:
            continue
        h, w = int(im['height']), int(im['width'])
        seg = r['segmentation']
        if isinstance(seg, list):                 # polygons
            check_polygons(seg, where, image_hw=(h, w))
            rle = mask_utils.merge(mask_utils.frPyObjects(
                [[float(v) for v in poly] for poly in seg], h, w))
        elif not isinstance(seg, Mapping):
            raise ValueError(f'{where}: segmentation must be polygons or a '
                             f'COCO RLE dict, got {type(seg).__name__}')
        elif isinstance(seg.get('counts'), list):  # uncompressed RLE
            check_uncompressed_rle(seg, where, image_hw=(h, w))
            rle = mask_utils.frPyObjects(
                {'size': [h, w], 'counts': [int(c) for c in seg['counts']]},
                h, w)
        else:
            check_rle(seg, where, image_hw=(h, w))
            counts = seg['counts']
            rle = {'size': list(seg['size']),
                   'counts': counts.encode('ascii') if isinstance(counts, str) else counts}
        if list(rle['size']) != [h, w]:
            raise ValueError(f'{where}: mask size {list(rle["size"])} differs '
                             f'from image {im["file_name"]} size {[h, w]}')
        if 'bbox' in r:
            bbox = r['bbox']
            if not isinstance(bbox, (list, tuple)) or len(bbox) != 4:
                raise ValueError(f'{where}: bbox must be COCO [x, y, w, h], '
                                 f'got {bbox!r}')
            x, y, bw, bh = (check_number(v, f'{where}: bbox {list(bbox)}')
                            for v in bbox)
            if bw < 0 or bh < 0:
                raise ValueError(f'{where}: bbox {list(bbox)} is COCO [x, y, '
                                 'w, h]: expected width and height >= 0')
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
    check_output_file(out_path, '--out')
    results = read_json(results_path, 'COCO results file')
    if not isinstance(results, list):
        raise ValueError(f'{results_path}: expected a JSON list of COCO results, '
                         f'got {type(results).__name__}')
    coco = read_json(images_path, 'COCO images file')
    images = convert_coco_results(results, coco, classes, category_map, skip_unknown,
                                  score_thr, source=os.fspath(results_path),
                                  images_source=os.fspath(images_path))
    dump_instances2d(images, out_path, classes)
    return sum(len(v) for v in images.values())
