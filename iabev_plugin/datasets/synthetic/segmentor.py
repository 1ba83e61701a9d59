"""A simulated off-the-shelf instance segmentor: turns the rendered instance
map of an image into the detections a real network would give, with its
typical faults: ragged mask boundaries, missed small / far objects, class
confusions, score noise and a few false positives."""
from __future__ import annotations

from typing import Dict, List, Sequence

import cv2
import numpy as np

from ..instance_files import encode_mask, mask_bbox

# Detection probability: logistic in the visible area (as a fraction of the
# image) and in distance.
AREA_50 = 1.5e-4           # area fraction detected half of the time
AREA_SCALE = 0.6           # logistic width in log(area) units
DIST_50 = 60.0             # m
DIST_SCALE = 8.0           # m
CONFUSION_PROB = 0.04
CONFUSABLE: Dict[str, Sequence[str]] = {
    'car': ('truck',), 'truck': ('car', 'construction_vehicle', 'trailer'),
    'construction_vehicle': ('truck',), 'bus': ('truck',), 'trailer': ('truck',),
    'bicycle': ('motorcycle',), 'motorcycle': ('bicycle',),
    'barrier': ('traffic_cone',), 'traffic_cone': ('barrier',), 'pedestrian': (),
}
FALSE_POSITIVES_PER_IMAGE = 0.3   # Poisson mean
FP_SCORE = (0.05, 0.45)
SCORE_NOISE = 0.08
BOUNDARY_FLIP = 0.35              # fraction of boundary-band pixels flipped


def _ragged(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Erode / dilate by a random amount and flip part of the boundary band."""
    kernel = np.ones((3, 3), np.uint8)
    m = mask.astype(np.uint8)
    op = rng.integers(-1, 2)          # -1 erode, 0 keep, +1 dilate
    if op < 0 and m.sum() > 40:
        m = cv2.erode(m, kernel)
    elif op > 0:
        m = cv2.dilate(m, kernel)
    band = (cv2.dilate(m, kernel) > 0) & ~(cv2.erode(m, kernel) > 0)
    flip = band & (rng.random(m.shape) < BOUNDARY_FLIP)
    out = (m > 0) ^ flip
    return out if out.any() else mask


def simulate_detections(instance: np.ndarray, classes_of: Sequence[str],
                        distance_of: np.ndarray, rng: np.random.Generator,
                        classes: Sequence[str]) -> List[dict]:
    """Segmentor output of one image.

    Args:
        instance: (H, W) int visible object index per pixel, -1 = none.
        classes_of: detection class name of every object index.
        distance_of: (O,) distance (m) of every object from the camera.
        rng: randomness of this image.
        classes: the classes the segmentor can output.

    Returns:
        entries in the 2D instance file format (see ``datasets.instance_files``).
    """
    h, w = instance.shape
    out = []
    ids, areas = np.unique(instance[instance >= 0], return_counts=True)
    for obj, area in zip(ids.tolist(), areas.tolist()):
        frac = area / (h * w)
        p_area = 1.0 / (1.0 + np.exp(-(np.log(frac) - np.log(AREA_50)) / AREA_SCALE))
        p_dist = 1.0 / (1.0 + np.exp((distance_of[obj] - DIST_50) / DIST_SCALE))
        p = p_area * p_dist
        if rng.random() >= p:
            continue
        ys, xs = np.nonzero(instance == obj)
        y0, y1 = max(ys.min() - 3, 0), min(ys.max() + 4, h)
        x0, x1 = max(xs.min() - 3, 0), min(xs.max() + 4, w)
        crop = _ragged(instance[y0:y1, x0:x1] == obj, rng)
        mask = np.zeros((h, w), bool)
        mask[y0:y1, x0:x1] = crop
        name = classes_of[obj]
        if rng.random() < CONFUSION_PROB and CONFUSABLE.get(name):
            name = CONFUSABLE[name][rng.integers(len(CONFUSABLE[name]))]
        if name not in classes:
            continue
        score = np.clip(0.45 + 0.5 * p + rng.normal(0.0, SCORE_NOISE), 0.05, 0.99)
        out.append({'category': name, 'score': float(score), 'bbox': mask_bbox(mask),
                    'segmentation': encode_mask(mask)})
    for _ in range(rng.poisson(FALSE_POSITIVES_PER_IMAGE)):
        mask = np.zeros((h, w), np.uint8)
        ah, aw = rng.uniform(0.03, 0.15) * h, rng.uniform(0.02, 0.1) * w
        cy, cx = rng.uniform(0.35, 0.9) * h, rng.uniform(0.05, 0.95) * w
        cv2.ellipse(mask, (int(cx), int(cy)), (max(int(aw), 1), max(int(ah), 1)),
                    float(rng.uniform(0, 180)), 0, 360, 1, -1)
        if not mask.any():
            continue
        mask = mask.astype(bool)
        out.append({'category': classes[rng.integers(len(classes))],
                    'score': float(rng.uniform(*FP_SCORE)), 'bbox': mask_bbox(mask),
                    'segmentation': encode_mask(mask)})
    return out
