"""Peak memory and time of Self-Boosting Learning (sparse cost volume over the
object pixels) against a dense cost volume over all pixels.

Shape: BEVDepth R50 on nuScenes, 256x704 images of 6 cameras; stereo
features at stride 4 (64x176, C_f = 64) of both frames; depth grid at stride
16 (16x44, 4224 pixels), D = 112 bins (2..58 m, step 0.5); 2 rounds of 12 /
20 hypotheses, group-wise correlation (8 groups), matcher of 3 submanifold
3x3x3 convs (8 -> 16 -> 16 -> 1, BN + ReLU).

Methods (same weights, same inputs):

* ``dense``        ``SelfBoostingStereo(backend='dense')`` with every pixel an
                   object pixel and ``sigma_thr=0``: the conventional dense
                   cost volume (I, C, L, H, W) + conv3d, every pixel in both
                   rounds.
* ``sbl_<f>``      SBL on object pixels covering a fraction f of the grid,
                   ``sigma_thr=0``: every object pixel is boosted in round 2
                   (worst case for SBL).
* ``sbl_<f>_half`` the same with ``sigma_thr`` = the median round-1 sigma:
                   half of the object pixels are settled after round 1 (the
                   paper's mode of operation).

Modes: ``train`` = forward + backward of ``stereo_logits.sum()`` into the
weights, stereo features as constants; ``train_featgrad`` = the same with the
frame-T stereo features requiring grad (their gradient is a buffer of the
feature map's size, 17.3 MB, the same for every method; the T-1 features stay
constant as BEVDepth computes the previous key frame under
``torch.no_grad()``, ``--prev-grad`` changes that); ``infer`` = forward under
``torch.inference_mode()``.  Peak memory is measured per method and mode in a
fresh child process (see benchmarks/README.md).  Run::

    .venv/bin/python benchmarks/bench_sbl_memory.py [--threads 1] [--repeats 5]
"""
from __future__ import annotations

import argparse
import ctypes
import gc
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from iabev_plugin.structures.object_pixels import ObjectPixels  # noqa: E402
from iabev_plugin.models.depth.self_boosting_stereo import (  # noqa: E402
    SelfBoostingStereo)
from iabev_plugin.utils.io import atomic_write  # noqa: E402

# ------------------------------------------------------------------- shape --
NUM_CAMS = 6
ORIG_HW = (900, 1600)
RESIZE = 0.44                 # 1600x900 -> 704x396
CROP_TOP = 140                # -> 704x256 (BEVDepth's test-time crop)
IMG_HW = (256, 704)
STEREO_STRIDE = 4             # 64x176 stereo features
GRID_STRIDE = 16              # 16x44 depth grid
STEREO_CHANNELS = 64
FOCAL = 1260.0                # nuScenes-like intrinsics
CAM_YAWS_DEG = (0, -55, 55, 180, 110, -110)   # optical axes about the ego z
EGO_MOTION_M = 5.0            # forward between key frames (0.5 s at 10 m/s)
FG_FRACTIONS = (0.10, 0.25, 0.50)
SBL_CONFIG = dict(in_channels=STEREO_CHANNELS, depth_bins=(2.0, 58.0, 0.5),
                  rounds=2, num_hypotheses=(12, 20), cost='group_correlation',
                  num_groups=8, conv_channels=(16, 16), kernel_size=3)
# Object boxes on the depth grid (cells): heights and widths drawn uniformly.
BOX_H_CELLS = (2, 8)
BOX_W_CELLS = (2, 12)
TARGET_RATIO = 0.25           # SBL at 25 % foreground vs the dense peak
SEED = 0


# ------------------------------------------------------------------ inputs --
def camera_geometry() -> Dict[str, Tensor]:
    """(1, N, 4, 4) matrices: cam2img, img_aug (resize + crop) of both frames
    and cur2prev_cam for the ego moving EGO_MOTION_M forward."""
    k = np.eye(4)
    k[0, 0] = k[1, 1] = FOCAL
    k[0, 2], k[1, 2] = ORIG_HW[1] / 2 - 0.5, ORIG_HW[0] / 2 - 0.5
    aug = np.eye(4)
    aug[0, 0] = aug[1, 1] = RESIZE
    aug[:2, 3] = 0.5 * (RESIZE - 1)
    aug[1, 3] -= CROP_TOP
    poses = []
    for yaw in CAM_YAWS_DEG:
        a = math.radians(yaw)
        pose = np.eye(4)
        # camera x (right), z (forward) in the ego frame: the T-1 camera sat
        # EGO_MOTION_M behind along ego x, so points are further ahead there
        pose[:3, 3] = EGO_MOTION_M * np.array([math.sin(a), 0.0, math.cos(a)])
        poses.append(pose)
    t = lambda m: torch.tensor(np.asarray(m), dtype=torch.float32)[None]
    cams = t([k] * NUM_CAMS)
    augs = t([aug] * NUM_CAMS)
    return dict(cam2img_cur=cams, cam2img_prev=cams.clone(),
                img_aug_cur=augs, img_aug_prev=augs.clone(),
                cur2prev_cam=t(poses))


def object_pixels(fraction: Optional[float], seed: int = SEED) -> ObjectPixels:
    """Random boxes (one object each) on the 6 x 16 x 44 grid until exactly
    ``round(fraction * 4224)`` cells are covered; None = every cell (one
    object per image)."""
    h, w = IMG_HW[0] // GRID_STRIDE, IMG_HW[1] // GRID_STRIDE
    cells = NUM_CAMS * h * w
    owner = np.full(cells, -1, np.int64)
    boxes: List[Tuple[int, int, int, int, int]] = []
    if fraction is None:
        owner[:] = np.arange(cells) // (h * w)
        boxes = [(n, 0, 0, h, w) for n in range(NUM_CAMS)]
    else:
        rng = np.random.default_rng(seed)
        target = int(round(fraction * cells))
        grid = owner.reshape(NUM_CAMS, h, w)
        while (owner >= 0).sum() < target:
            n = int(rng.integers(NUM_CAMS))
            bh = int(rng.integers(BOX_H_CELLS[0], BOX_H_CELLS[1] + 1))
            bw = int(rng.integers(BOX_W_CELLS[0], BOX_W_CELLS[1] + 1))
            y = int(rng.integers(0, h - bh + 1))
            x = int(rng.integers(0, w - bw + 1))
            free = grid[n, y:y + bh, x:x + bw] < 0
            if not free.any():
                continue
            need = target - int((owner >= 0).sum())
            idx = np.flatnonzero(free)
            if len(idx) > need:      # trim the last box to hit the target
                idx = np.sort(rng.choice(idx, need, replace=False))
            sub = grid[n, y:y + bh, x:x + bw].reshape(-1)
            sub[idx] = len(boxes)
            grid[n, y:y + bh, x:x + bw] = sub.reshape(bh, bw)
            boxes.append((n, y, x, bh, bw))
    pix = np.flatnonzero(owner >= 0)
    num_obj = len(boxes)
    box = torch.tensor([[x * GRID_STRIDE - 0.5, y * GRID_STRIDE - 0.5,
                         (x + bw) * GRID_STRIDE - 0.5,
                         (y + bh) * GRID_STRIDE - 0.5]
                        for n, y, x, bh, bw in boxes], dtype=torch.float32)
    hw = torch.tensor([[bh / h, bw / w] for _, _, _, bh, bw in boxes],
                      dtype=torch.float32)
    return ObjectPixels(
        NUM_CAMS, (h, w), GRID_STRIDE, pixel_index=torch.from_numpy(pix),
        object_id=torch.from_numpy(owner[pix]),
        image_index=torch.tensor([b[0] for b in boxes], dtype=torch.long),
        label=torch.zeros(num_obj, dtype=torch.long),
        group=torch.zeros(num_obj, dtype=torch.long), box_hw=hw, box=box,
        score=torch.ones(num_obj), gt_index=torch.full((num_obj,), -1))


def stereo_features() -> Tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(SEED)
    shape = (NUM_CAMS, STEREO_CHANNELS, IMG_HW[0] // STEREO_STRIDE,
             IMG_HW[1] // STEREO_STRIDE)
    return torch.randn(shape, generator=g), torch.randn(shape, generator=g)


def build_model(backend: str, sigma_thr: float) -> SelfBoostingStereo:
    torch.manual_seed(SEED)       # same weights for every method
    return SelfBoostingStereo(backend=backend, sigma_thr=sigma_thr,
                              **SBL_CONFIG).train()


def method_spec(name: str, sigma_half: Dict[str, float]):
    """(backend, fraction or None, sigma_thr) of a method name."""
    if name == 'dense':
        return 'dense', None, 0.0
    parts = name.split('_')
    fraction = int(parts[1]) / 100
    thr = sigma_half[parts[1]] if name.endswith('_half') else 0.0
    return 'torch', fraction, thr


def method_names() -> List[str]:
    names = ['dense']
    for f in FG_FRACTIONS:
        pct = f'{round(f * 100):02d}'
        names += [f'sbl_{pct}', f'sbl_{pct}_half']
    return names


MODES = ('train', 'train_featgrad', 'infer')


class Step:
    """One method's step (``MODES``) on its inputs."""

    def __init__(self, name: str, sigma_half: Dict[str, float],
                 feat_grad: bool = False, prev_grad: bool = False):
        backend, fraction, thr = method_spec(name, sigma_half)
        self.model = build_model(backend, thr)
        self.objects = object_pixels(fraction)
        feat_cur, feat_prev = stereo_features()
        self.feat_cur = feat_cur.requires_grad_(feat_grad)
        self.feat_prev = feat_prev.requires_grad_(feat_grad and prev_grad)
        self.geometry = camera_geometry()

    def run(self, mode: str) -> dict:
        return self.infer() if mode == 'infer' else self.train()

    def train(self) -> dict:
        out = self.model(self.feat_cur, self.feat_prev, objects=self.objects,
                         **self.geometry)
        out['stereo_logits'].sum().backward()
        return out

    def infer(self) -> dict:
        with torch.inference_mode():
            return self.model(self.feat_cur, self.feat_prev,
                              objects=self.objects, **self.geometry)

    def clear_grads(self) -> None:
        self.feat_cur.grad = None
        self.feat_prev.grad = None
        for p in self.model.parameters():
            p.grad = None

    def result_bytes(self, out: dict) -> int:
        """Bytes that outlive the step: outputs, record, gradients."""
        tensors = [v for v in out.values() if isinstance(v, Tensor)]
        for rec in out['record']:
            tensors += [v for v in rec.values() if isinstance(v, Tensor)]
        tensors += [t.grad for t in (self.feat_cur, self.feat_prev)
                    if t.grad is not None]
        tensors += [p.grad for p in self.model.parameters()
                    if p.grad is not None]
        return sum(t.numel() * t.element_size() for t in tensors)


def sigma_medians() -> Dict[str, float]:
    """Median round-1 sigma per foreground fraction (the ``_half``
    thresholds)."""
    out = {}
    feat_cur, feat_prev = stereo_features()
    model = build_model('torch', 0.0)
    for f in FG_FRACTIONS:
        with torch.no_grad():
            res = model(feat_cur, feat_prev, objects=object_pixels(f),
                        **camera_geometry())
        sigma = res['record'][0]['sigma']
        out[f'{round(f * 100):02d}'] = float(sigma.median())
    return out


# ------------------------------------------------------------------ memory --
def _proc_status_kib(field: str) -> int:
    text = Path('/proc/self/status').read_text()
    return int(re.search(rf'^{field}:\s+(\d+) kB', text, re.M).group(1))


def memory_child(name: str, mode: str, threads: int,
                 sigma_half: Dict[str, float], prev_grad: bool) -> dict:
    """In a fresh process: peak RSS above the baseline during one step.

    Baseline = RSS with inputs and weights alive, after one warm-up step
    whose outputs and gradients are freed and returned to the OS
    (``malloc_trim``); the peak-RSS counter is reset (``clear_refs`` = 5),
    the step repeated, and extra = VmHWM - baseline: everything the step
    touches at its peak, its outputs, record and gradients included
    (``result_mb`` says how much of that outlives the step).
    """
    torch.set_num_threads(threads)
    step = Step(name, sigma_half, feat_grad=mode == 'train_featgrad',
                prev_grad=prev_grad)
    libc = ctypes.CDLL('libc.so.6')
    run = lambda: step.run(mode)
    out = run()
    del out
    step.clear_grads()
    gc.collect()
    libc.malloc_trim(0)
    Path('/proc/self/clear_refs').write_text('5')
    base_kib = _proc_status_kib('VmRSS')
    out = run()
    peak_kib = _proc_status_kib('VmHWM')
    kept = step.result_bytes(out)
    extra = (peak_kib - base_kib) * 1024
    rounds = [int(len(r['mu'])) for r in out['record']]
    return {'peak_extra_mb': max(extra, 0) / 1e6, 'result_mb': kept / 1e6,
            'pixels_per_round': rounds}


def measure_memory(name: str, mode: str, threads: int,
                   sigma_half: Dict[str, float], prev_grad: bool) -> dict:
    env = dict(os.environ)
    # allocations above 64 KiB are mmap-ed and unmapped when freed, so RSS
    # follows live memory instead of glibc's grown heap
    env['MALLOC_MMAP_THRESHOLD_'] = '65536'
    env['OMP_NUM_THREADS'] = str(threads)
    cmd = [sys.executable, __file__, '--memory-child', name, '--memory-mode',
           mode, '--threads', str(threads), '--sigma-half',
           json.dumps(sigma_half)] + (['--prev-grad'] if prev_grad else [])
    res = subprocess.run(cmd, env=env, capture_output=True, text=True,
                         check=False)
    if res.returncode:
        raise RuntimeError(f'memory child {name}/{mode} failed:\n'
                           f'{res.stderr[-3000:]}')
    return json.loads(res.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------ timing --
def time_round_robin(steps: Dict[str, callable], repeats: int
                     ) -> Dict[str, Tuple[float, float]]:
    """Median and min wall ms per step; rounds interleave the methods."""
    for fn in steps.values():      # warm-up
        fn()
    times: Dict[str, List[float]] = {k: [] for k in steps}
    for _ in range(repeats):
        for name, fn in steps.items():
            gc.collect()
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return {k: (statistics.median(v), min(v)) for k, v in times.items()}


def cpu_model() -> str:
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or 'unknown'


def print_table(record: dict) -> None:
    dense = record['methods']['dense']
    head = (f"{'method':<13} {'fg %':>5} {'pixels r1/r2':>13} {'sites':>7} "
            f"{'train MB':>9} {'% dense':>8} {'+featgrad':>10} {'% dense':>8} "
            f"{'infer MB':>9} {'% dense':>8} {'train ms':>9} {'infer ms':>9}")
    print(head)
    print('-' * len(head))
    for name, r in record['methods'].items():
        pct = lambda key: (100 * r[key] / dense[key]) if key in r else math.nan
        pix = '/'.join(str(p) for p in r['pixels_per_round'])
        print(f"{name:<13} {100 * r['fg_fraction']:5.0f} {pix:>13} "
              f"{r['cost_volume_sites']:7d} "
              f"{r.get('train_peak_extra_mb', math.nan):9.1f} "
              f"{pct('train_peak_extra_mb'):7.1f}% "
              f"{r.get('train_featgrad_peak_extra_mb', math.nan):10.1f} "
              f"{pct('train_featgrad_peak_extra_mb'):7.1f}% "
              f"{r.get('infer_peak_extra_mb', math.nan):9.1f} "
              f"{pct('infer_peak_extra_mb'):7.1f}% "
              f"{r['train_ms']:9.1f} {r['infer_ms']:9.1f}")
    for key, val in record['requirement'].items():
        print(f'{key}: {val}')


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--skip-memory', action='store_true')
    parser.add_argument('--prev-grad', action='store_true',
                        help='T-1 stereo features require grad too')
    parser.add_argument('--output', type=Path,
                        default=REPO / 'benchmarks/results/sbl_memory.json')
    parser.add_argument('--memory-child', help=argparse.SUPPRESS)
    parser.add_argument('--memory-mode', choices=MODES,
                        default='train', help=argparse.SUPPRESS)
    parser.add_argument('--sigma-half', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.memory_child:
        print(json.dumps(memory_child(args.memory_child, args.memory_mode,
                                      args.threads,
                                      json.loads(args.sigma_half),
                                      args.prev_grad)))
        return 0

    sigma_half = sigma_medians()
    names = method_names()
    steps = {n: Step(n, sigma_half) for n in names}
    results: Dict[str, dict] = {}
    for name, step in steps.items():
        out = step.train()
        step.clear_grads()
        counts = [int(len(r['mu'])) for r in out['record']]
        ls = SBL_CONFIG['num_hypotheses']
        results[name] = {
            'backend': step.model.backend,
            'sigma_thr': step.model.sigma_thr,
            'fg_fraction': step.objects.num_pixels / step.objects.num_cells,
            'object_pixels': step.objects.num_pixels,
            'pixels_per_round': counts,
            'cost_volume_sites': sum(c * l for c, l in zip(counts, ls)),
        }
    load_before = os.getloadavg()
    for mode in ('train', 'infer'):
        def make(step, mode=mode):
            def fn():
                step.clear_grads()
                return step.run(mode)
            return fn
        timed = time_round_robin({n: make(s) for n, s in steps.items()},
                                 args.repeats)
        for name, (median, best) in timed.items():
            results[name][f'{mode}_ms'] = median
            results[name][f'{mode}_min_ms'] = best
    load_after = os.getloadavg()
    del steps
    gc.collect()
    if not args.skip_memory:
        for name in names:
            for mode in MODES:
                mem = measure_memory(name, mode, args.threads, sigma_half,
                                     args.prev_grad)
                results[name][f'{mode}_peak_extra_mb'] = mem['peak_extra_mb']
                results[name][f'{mode}_result_mb'] = mem['result_mb']

    requirement = {}
    if not args.skip_memory:
        dense = results['dense']
        for name in ('sbl_25', 'sbl_25_half'):
            for mode in MODES:
                ratio = (results[name][f'{mode}_peak_extra_mb']
                         / dense[f'{mode}_peak_extra_mb'])
                requirement[f'{name}_{mode}_fraction_of_dense'] = round(
                    ratio, 4)
        requirement['meets_25pct_target_train_worst_case'] = (
            requirement['sbl_25_train_fraction_of_dense'] <= TARGET_RATIO)
        requirement['meets_25pct_target_train_half_boosted'] = (
            requirement['sbl_25_half_train_fraction_of_dense'] <= TARGET_RATIO)
    record = {
        'benchmark': 'sbl_memory',
        'shape': {'cameras': NUM_CAMS, 'image_hw': IMG_HW,
                  'stereo_hw': [IMG_HW[0] // STEREO_STRIDE,
                                IMG_HW[1] // STEREO_STRIDE],
                  'stereo_channels': STEREO_CHANNELS,
                  'grid_hw': [IMG_HW[0] // GRID_STRIDE,
                              IMG_HW[1] // GRID_STRIDE],
                  'depth_bins': 112},
        'config': {k: (list(v) if isinstance(v, tuple) else v)
                   for k, v in SBL_CONFIG.items()},
        'prev_requires_grad': args.prev_grad,
        'sigma_thr_half': sigma_half,
        'methods': results,
        'requirement': requirement,
        'environment': {
            'torch': torch.__version__, 'threads': torch.get_num_threads(),
            'cpu': cpu_model(), 'cpu_count': os.cpu_count(),
            'loadavg_before_timing': load_before,
            'loadavg_after_timing': load_after,
            'repeats': args.repeats,
            'python': platform.python_version(),
            'time': time.strftime('%Y-%m-%dT%H:%M:%S%z'),
        },
        'memory_method': 'fresh child per method and mode; VmHWM after '
                         'clear_refs=5 minus baseline VmRSS minus bytes '
                         'that outlive the step (outputs, record, grads); '
                         'MALLOC_MMAP_THRESHOLD_=65536',
    }
    print_table(record)
    with atomic_write(args.output) as f:
        json.dump(record, f, indent=1)
    print(f'wrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
