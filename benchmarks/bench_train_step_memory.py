"""Peak memory and time of one whole training step: IA-BEV R50 vs BEVDepth R50.

One step is what mmengine's runner does per iteration: ``model.train_step``
(data preprocessor, forward in loss mode, loss parsing, backward, gradient
clipping, AdamW step, zero_grad), with the models built from
``configs/iabev/iabev_r50_2key_256x704_nus.py`` and
``configs/bevdepth/bevdepth_r50_2key_256x704_nus.py`` and their optimiser
wrapper (AdamW, clip 5).  Shape: batch 1, 2 key frames, 6 cameras of 256x704
(nuScenes 1600x900 resized by 0.44 and cropped 140 rows at the top),
112 depth bins, 128x128 BEV.  Inputs are synthetic (random images,
nuScenes-like calibration, 5 m of ego motion between the key frames, 30 GT
boxes, sparse LiDAR depth on ~3 % of the pixels); IA-BEV also gets 2D instance
masks: 10-20 per image covering ~25 % of the pixels, both frames (BEVDepth's
samples carry none: its pipeline would not load them).

Each model runs in a fresh child process (``--child NAME``); see
``benchmarks/README.md`` for how memory is measured.  Run::

    .venv/bin/python benchmarks/bench_train_step_memory.py
        [--threads 2] [--steps 2] [--repeats 1] [--wait-quiet 120]
        [--output benchmarks/results/train_step_memory.json]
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
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from iabev_plugin.utils.io import atomic_write  # noqa: E402

MODELS_TO_CONFIG = {
    'bevdepth': 'configs/bevdepth/bevdepth_r50_2key_256x704_nus.py',
    'iabev': 'configs/iabev/iabev_r50_2key_256x704_nus.py',
}
TARGET_RATIO = 1.15           # the issue: IA-BEV <= 1.15x BEVDepth's peak
PAPER_GB = {'bevdepth': 4.56, 'iabev': 4.84}   # Table 5, rounds 0 vs 2

# ------------------------------------------------------------------- shape --
NUM_CAMS = 6
NUM_FRAMES = 2
ORIG_HW = (900, 1600)
RESIZE = 0.44                 # 1600x900 -> 704x396
CROP_TOP = 140                # -> 704x256
IMG_HW = (256, 704)
FEAT_STRIDE = 16
EGO_MOTION_M = 5.0            # forward between key frames (0.5 s at 10 m/s)
LIDAR_FRACTION = 0.03         # pixels with a LiDAR depth (nuScenes: ~2-4 %)
DEPTH_RANGE = (2.0, 58.0)
NUM_GT_BOXES = 30
OBJECTS_PER_IMAGE = (10, 20)
FG_FRACTION = 0.25            # union of the masks of an image
OBJ_H_PX = (20, 90)           # mask box sizes, augmented pixels
OBJ_W_PX = (20, 120)
PREV_SHIFT_PX = 6             # objects move this much between the frames
NUM_CLASSES = 10
# LiDAR frame (x forward, y left, z up).  Approximate nuScenes calibration:
# camera position (m), yaw of the optical axis about +z (deg), f, cx, cy (px).
CAMERAS = (
    (0.76, 0.02, -0.33, 0, 1266.4, 816.3, 491.5),
    (0.55, -0.49, -0.34, -55, 1260.8, 808.0, 495.3),
    (0.55, 0.49, -0.33, 55, 1272.6, 826.6, 479.8),
    (-0.91, 0.00, -0.26, 180, 809.2, 829.2, 481.8),
    (0.10, 0.48, -0.28, 110, 1256.7, 792.1, 492.8),
    (0.11, -0.48, -0.28, -110, 1259.5, 807.3, 501.2),
)
SEED = 0


# ------------------------------------------------------------------ inputs --
def camera_geometry() -> Dict[str, torch.Tensor]:
    """The sample's CameraGeometry fields (docs/architecture.md)."""
    from iabev_plugin.structures.geometry import (bda_matrix,
                                                  img_aug_matrix,
                                                  intrinsics_to_cam2img)
    cam2img, cam2lidar = [], []
    for x, y, z, yaw, f, cx, cy in CAMERAS:
        cam2img.append(intrinsics_to_cam2img(
            np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])))
        a = math.radians(yaw)
        forward = np.array([math.cos(a), math.sin(a), 0.0])
        right = np.array([math.sin(a), -math.cos(a), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        m = np.eye(4)
        m[:3, :3] = np.stack([right, down, forward], 1)   # camera axes
        m[:3, 3] = (x, y, z)
        cam2lidar.append(m)
    cam2img, cam2lidar = np.stack(cam2img), np.stack(cam2lidar)
    aug = img_aug_matrix((RESIZE, RESIZE), (0.0, float(CROP_TOP)), False, 0.0,
                         IMG_HW)
    prev2cur = np.eye(4)
    prev2cur[0, 3] = -EGO_MOTION_M       # T-1's origin lies behind T's
    # camera n at T -> LiDAR(T) -> LiDAR(T-1) -> camera n at T-1
    cur2prev_cam = np.linalg.inv(cam2lidar) @ np.linalg.inv(prev2cur) @ \
        cam2lidar
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return dict(cam2img=t(np.stack([cam2img] * NUM_FRAMES)),
                cam2lidar=t(np.stack([cam2lidar] * NUM_FRAMES)),
                img_aug=t(np.broadcast_to(aug, (NUM_FRAMES, NUM_CAMS, 4, 4))),
                bda=t(bda_matrix()), prev2cur=t(prev2cur),
                cur2prev_cam=t(cur2prev_cam))


def instances_2d(rng: np.random.Generator, num_gt: int):
    """Rectangles per image until FG_FRACTION of the pixels is covered (at
    least / most OBJECTS_PER_IMAGE); frame T-1 = the same shifted."""
    from mmengine.structures import InstanceData
    h, w = IMG_HW
    masks, boxes, labels, img_index, frame_index, gt_index = \
        [], [], [], [], [], []
    next_gt = 0
    for n in range(NUM_CAMS):
        union = np.zeros(IMG_HW, bool)
        count = 0
        while count < OBJECTS_PER_IMAGE[1] and (
                count < OBJECTS_PER_IMAGE[0] or union.mean() < FG_FRACTION):
            bh = int(rng.integers(*OBJ_H_PX))
            bw = int(rng.integers(*OBJ_W_PX))
            y0 = int(rng.integers(0, h - bh))
            x0 = int(rng.integers(0, w - bw))
            label = int(rng.integers(NUM_CLASSES))
            gt = next_gt if next_gt < num_gt else -1
            next_gt += 1
            for f in range(NUM_FRAMES):
                x = min(max(x0 + f * PREV_SHIFT_PX, 0), w - bw)
                mask = np.zeros(IMG_HW, bool)
                mask[y0:y0 + bh, x:x + bw] = True
                if f == 0:
                    union |= mask
                masks.append(mask)
                boxes.append([x - 0.5, y0 - 0.5, x + bw - 0.5, y0 + bh - 0.5])
                labels.append(label)
                img_index.append(n)
                frame_index.append(f)
                gt_index.append(gt)
            count += 1
    k = len(masks)
    return InstanceData(
        masks=torch.from_numpy(np.stack(masks)),
        boxes=torch.tensor(boxes, dtype=torch.float32),
        labels=torch.tensor(labels), scores=torch.from_numpy(
            rng.uniform(0.3, 1.0, k).astype(np.float32)),
        img_index=torch.tensor(img_index),
        frame_index=torch.tensor(frame_index),
        gt_index=torch.tensor(gt_index))


def make_sample(with_instances: bool, seed: int = SEED) -> dict:
    """One packed sample as ``PackTemporalInputs`` gives it."""
    from mmengine.structures import InstanceData
    from iabev_plugin.structures import Det3DDataSample
    from iabev_plugin.structures.data_sample import CameraGeometry
    rng = np.random.default_rng(seed)
    imgs = torch.from_numpy(rng.integers(
        0, 256, (NUM_FRAMES, NUM_CAMS, 3) + IMG_HW, dtype=np.uint8))
    sample = Det3DDataSample()
    sample.geometry = CameraGeometry(**camera_geometry())
    xy = rng.uniform(-45, 45, (NUM_GT_BOXES, 2))
    dims = rng.uniform([0.5, 0.5, 1.0], [6.0, 2.5, 3.0], (NUM_GT_BOXES, 3))
    boxes = np.concatenate([xy, np.full((NUM_GT_BOXES, 1), -1.0), dims,
                            rng.uniform(-np.pi, np.pi, (NUM_GT_BOXES, 1)),
                            rng.normal(0, 1, (NUM_GT_BOXES, 2))], 1)
    sample.gt_instances_3d = InstanceData(
        bboxes_3d=torch.tensor(boxes, dtype=torch.float32),
        labels_3d=torch.from_numpy(rng.integers(0, NUM_CLASSES,
                                                NUM_GT_BOXES)))
    lidar = rng.random((NUM_CAMS,) + IMG_HW) < LIDAR_FRACTION
    depth = rng.uniform(*DEPTH_RANGE, lidar.shape) * lidar
    sample.gt_depth = torch.from_numpy(depth.astype(np.float32))
    box_of = np.where(lidar & (rng.random(lidar.shape) < FG_FRACTION),
                      rng.integers(0, NUM_GT_BOXES, lidar.shape), -1)
    sample.gt_depth_box = torch.from_numpy(box_of.astype(np.int64))
    if with_instances:
        sample.instances_2d = instances_2d(rng, NUM_GT_BOXES)
    sample.set_metainfo(dict(img_shape=IMG_HW, num_cams=NUM_CAMS))
    return dict(inputs=dict(imgs=imgs), data_samples=sample)


def instance_stats(sample: dict) -> Dict[str, float]:
    inst = sample['data_samples'].instances_2d
    t = inst.frame_index == 0
    masks = inst.masks[t]
    per_img = torch.bincount(inst.img_index[t], minlength=NUM_CAMS)
    union = torch.zeros((NUM_CAMS,) + IMG_HW, dtype=torch.bool)
    for n in range(NUM_CAMS):
        union[n] = masks[inst.img_index[t] == n].any(0)
    return {'instances_per_image_min': int(per_img.min()),
            'instances_per_image_max': int(per_img.max()),
            'instances_frame_t': int(t.sum()),
            'fg_pixel_fraction': float(union.float().mean())}


# ------------------------------------------------------------------- child --
def _status_kib(field: str) -> int:
    text = Path('/proc/self/status').read_text()
    return int(re.search(rf'^{field}:\s+(\d+) kB', text, re.M).group(1))


def _reset_peak() -> None:
    """Free what can be freed and reset the kernel's peak-RSS counter."""
    gc.collect()
    ctypes.CDLL('libc.so.6').malloc_trim(0)
    Path('/proc/self/clear_refs').write_text('5')


def _own_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def child(name: str, threads: int, steps: int, max_extra_steps: int,
          max_foreign: float) -> dict:
    """Build the model and train on one fixed batch.

    Step 1 creates the AdamW state (and warms up the kernels); the peak
    memory is that of step ``steps`` (the peak counter is reset just before
    it).  Every step records the cores other processes used meanwhile; if no
    step after the first ran with at most ``max_foreign`` such cores, up to
    ``max_extra_steps`` more steps are run for the time.
    """
    torch.set_num_threads(threads)
    torch.manual_seed(SEED)
    from mmengine.config import Config
    from mmengine.dataset import pseudo_collate
    from mmengine.optim import build_optim_wrapper
    from mmengine.registry import DefaultScope
    import iabev_plugin  # noqa: F401
    from iabev_plugin.registry import MODELS
    _reset_peak()
    import_kib = _status_kib('VmRSS')
    cfg = Config.fromfile(str(REPO / MODELS_TO_CONFIG[name]))
    if cfg.optim_wrapper.type == 'AmpOptimWrapper' and \
            not torch.cuda.is_available():
        # the nuScenes configs default to fp16 AMP (GPU only): measure the
        # float32 step on CPU, as before
        cfg.optim_wrapper.type = 'OptimWrapper'
        cfg.optim_wrapper.pop('dtype', None)
    with DefaultScope.overwrite_default_scope('iabev'):
        model = MODELS.build(cfg.model)
        model.train()
        optim_wrapper = build_optim_wrapper(model, cfg.optim_wrapper)
    raw = make_sample(with_instances=(name == 'iabev'))
    data = pseudo_collate([raw])
    stats = instance_stats(raw) if name == 'iabev' else {}
    # the model without the optimiser state (created by the first step)
    _reset_peak()
    model_kib = _status_kib('VmRSS')

    def train_step() -> Tuple[float, float, dict]:
        busy0, own0 = _cpu_busy_s(), _own_cpu_s()
        start = time.perf_counter()
        with DefaultScope.overwrite_default_scope('iabev'):
            out = model.train_step(data, optim_wrapper)
        wall = time.perf_counter() - start
        foreign = ((_cpu_busy_s() - busy0) - (_own_cpu_s() - own0)) / wall
        return wall, max(foreign, 0.0), out

    times, foreign, losses = [], [], None
    for step in range(steps):
        if step == steps - 1:
            _reset_peak()
            base_kib = _status_kib('VmRSS')
        wall, load, losses = train_step()
        times.append(wall)
        foreign.append(load)
    peak_kib = _status_kib('VmHWM')
    timed = list(range(1, len(times))) or [0]
    extra = 0
    while extra < max_extra_steps and \
            min(foreign[i] for i in timed) > max_foreign:
        wall, load, losses = train_step()
        times.append(wall)
        foreign.append(load)
        timed.append(len(times) - 1)
        extra += 1
    clean = [i for i in timed if foreign[i] <= max_foreign]
    best = min(clean, key=lambda i: times[i]) if clean else \
        min(timed, key=lambda i: foreign[i])
    if name == 'iabev':
        # how many object pixels the step saw (frame T, stride 16)
        with torch.no_grad():
            parsed = model.instance_parser(
                [data['data_samples'][0]], 0, NUM_CAMS, IMG_HW)
        stats['object_pixels_P'] = parsed.num_pixels
        stats['object_cell_fraction'] = parsed.num_pixels / parsed.num_cells
    num_params = sum(p.numel() for p in model.parameters())
    kib = 1024
    return {
        'model': name, 'config': MODELS_TO_CONFIG[name],
        'params_m': num_params / 1e6,
        'step_s': times, 'step_foreign_cores': foreign,
        'steady_step_s': times[best],
        'steady_step_foreign_cores': foreign[best],
        'time_clean': bool(clean),
        'import_rss_mb': import_kib * kib / 1e6,
        'model_rss_mb': (model_kib - import_kib) * kib / 1e6,
        'base_rss_mb': (base_kib - import_kib) * kib / 1e6,
        'peak_rss_mb': (peak_kib - import_kib) * kib / 1e6,
        'step_extra_mb': (peak_kib - base_kib) * kib / 1e6,
        'losses': {k: float(torch.as_tensor(v).detach()) for k, v in
                   losses.items()},
        **stats,
    }


def run_child(name: str, threads: int, steps: int, max_extra_steps: int,
              max_foreign: float) -> dict:
    """One fresh child; adds ``foreign_cores``, the mean number of cores
    other processes kept busy while it ran (/proc/stat busy time minus the
    child's own CPU time)."""
    env = dict(os.environ)
    # Allocations above 64 KiB are mmap-ed and unmapped when freed, so RSS
    # follows live memory instead of glibc's grown heap.
    env['MALLOC_MMAP_THRESHOLD_'] = '65536'
    env['MALLOC_TRIM_THRESHOLD_'] = '65536'
    cmd = [sys.executable, __file__, '--child', name, '--threads',
           str(threads), '--steps', str(steps), '--max-extra-steps',
           str(max_extra_steps), '--max-foreign', str(max_foreign)]
    busy0, own0, wall0 = _cpu_busy_s(), _children_cpu_s(), time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env,
                          check=False)
    busy1, own1, wall1 = _cpu_busy_s(), _children_cpu_s(), time.monotonic()
    if proc.returncode != 0:
        raise RuntimeError(f'child {name} failed (exit {proc.returncode}):\n'
                           f'{proc.stderr[-4000:]}')
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    row['foreign_cores'] = max((busy1 - busy0) - (own1 - own0), 0.0) / \
        (wall1 - wall0)
    return row


# -------------------------------------------------------------------- load --
def _cpu_busy_s() -> float:
    """CPU seconds all processes spent busy since boot (/proc/stat)."""
    fields = Path('/proc/stat').read_text().split('\n', 1)[0].split()[1:]
    values = [int(v) for v in fields[:8]]
    busy = sum(values) - values[3] - values[4]      # minus idle, iowait
    return busy / os.sysconf('SC_CLK_TCK')


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def busy_cores(window_s: float = 2.0) -> float:
    """Cores busy (all processes) over a short window; called while no
    child of this script runs, so it is the other processes' load."""
    b0, t0 = _cpu_busy_s(), time.monotonic()
    time.sleep(window_s)
    return (_cpu_busy_s() - b0) / (time.monotonic() - t0)


def wait_for_quiet(max_wait_s: float, threshold_cores: float = 0.3) -> float:
    """Wait (at most ``max_wait_s``) until other processes use fewer than
    ``threshold_cores``; returns the last measured load."""
    deadline = time.monotonic() + max_wait_s
    while True:
        load = busy_cores()
        if load < threshold_cores or time.monotonic() > deadline:
            return load


def cpu_model() -> str:
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or 'unknown'


# -------------------------------------------------------------------- main --
def summarize(runs: List[dict]) -> dict:
    """Fastest run's time (the least disturbed), largest peak memory."""
    row = dict(max(runs, key=lambda r: r['peak_rss_mb']))
    for key in ('step_extra_mb', 'base_rss_mb', 'model_rss_mb'):
        row[key] = max(r[key] for r in runs)
    clean = [r for r in runs if r['time_clean']] or runs
    fastest = min(clean, key=lambda r: r['steady_step_s'])
    for key in ('steady_step_s', 'steady_step_foreign_cores', 'time_clean',
                'foreign_cores'):
        row[key] = fastest[key]
    row['peak_rss_mb_spread'] = (max(r['peak_rss_mb'] for r in runs)
                                 - min(r['peak_rss_mb'] for r in runs))
    row['median_step_s'] = statistics.median(r['steady_step_s'] for r in runs)
    for key in ('step_s', 'step_foreign_cores', 'busy_cores_before'):
        row.pop(key, None)
    return row


def print_table(record: dict) -> None:
    rows = record['models']
    print(f"training step, batch 1 x {NUM_FRAMES} frames x {NUM_CAMS} cams x "
          f"{IMG_HW[0]}x{IMG_HW[1]}, threads={record['environment']['threads']}"
          f", CPU, peak RSS above the imported-libraries baseline")
    head = (f"{'model':<10}{'params M':>9}{'model MB':>10}{'base MB':>9}"
            f"{'peak MB':>9}{'step +MB':>10}{'step s':>8}")
    print(head)
    print('-' * len(head))
    for r in rows.values():
        print(f"{r['model']:<10}{r['params_m']:>9.2f}{r['model_rss_mb']:>10.0f}"
              f"{r['base_rss_mb']:>9.0f}{r['peak_rss_mb']:>9.0f}"
              f"{r['step_extra_mb']:>10.0f}{r['steady_step_s']:>8.1f}"
              f"{'' if r['time_clean'] else ' (disturbed)'}")
    ratios = record['ratios']
    print(f"IA-BEV / BEVDepth: peak {ratios['peak_rss']:.3f}x, step extra "
          f"{ratios['step_extra']:.3f}x, time {ratios['step_time']:.2f}x "
          f"(target peak <= {TARGET_RATIO}x; paper {PAPER_GB['iabev']} / "
          f"{PAPER_GB['bevdepth']} GB = "
          f"{PAPER_GB['iabev'] / PAPER_GB['bevdepth']:.3f}x)")
    ia = rows.get('iabev', {})
    if 'object_pixels_P' in ia:
        print(f"IA-BEV inputs: {ia['instances_per_image_min']}-"
              f"{ia['instances_per_image_max']} instances per image, "
              f"{ia['fg_pixel_fraction']:.1%} of the pixels, P = "
              f"{ia['object_pixels_P']} object cells "
              f"({ia['object_cell_fraction']:.1%} of the stride-16 grid)")
    for k, runs in record['runs'].items():
        for i, r in enumerate(runs):
            steps = ', '.join(f'{t:.1f} s ({c:.2f})' for t, c in
                              zip(r['step_s'], r['step_foreign_cores']))
            print(f'{k} run {i}: steps {steps}  [cores used by others]')


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--steps', type=int, default=2,
                        help='training steps per model (the first creates '
                             'the AdamW state); memory of the last, time of '
                             'the fastest undisturbed one after the first')
    parser.add_argument('--max-foreign', type=float, default=0.25,
                        help='a step during which other processes used more '
                             'cores than this is not taken for the time')
    parser.add_argument('--max-extra-steps', type=int, default=3,
                        help='steps added (per child) when every step was '
                             'disturbed by other processes')
    parser.add_argument('--repeats', type=int, default=1,
                        help='fresh children per model, interleaved; time = '
                             'the fastest run, memory = the largest peak')
    parser.add_argument('--wait-quiet', type=float, default=120.0,
                        help='before each child, wait up to this many seconds '
                             'for the CPU to be quiet (< 0.3 busy cores)')
    parser.add_argument('--models', nargs='+', default=list(MODELS_TO_CONFIG),
                        choices=list(MODELS_TO_CONFIG))
    parser.add_argument('--output', type=Path,
                        default=REPO / 'benchmarks/results/'
                                       'train_step_memory.json')
    parser.add_argument('--child', choices=list(MODELS_TO_CONFIG),
                        help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error('--steps and --repeats must be >= 1')
    if args.child:
        print(json.dumps(child(args.child, args.threads, args.steps,
                               args.max_extra_steps, args.max_foreign)))
        return 0

    runs: Dict[str, List[dict]] = {name: [] for name in args.models}
    for _ in range(args.repeats):
        for name in args.models:     # interleaved: load bursts hit both
            quiet = wait_for_quiet(args.wait_quiet)
            row = run_child(name, args.threads, args.steps,
                            args.max_extra_steps, args.max_foreign)
            row['busy_cores_before'] = quiet
            runs[name].append(row)
    rows = {name: summarize(r) for name, r in runs.items()}
    record = {
        'benchmark': 'train_step_memory',
        'shape': {'batch': 1, 'frames': NUM_FRAMES, 'cams': NUM_CAMS,
                  'image_hw': IMG_HW, 'depth_bins': 112, 'bev': [128, 128]},
        'steps': args.steps,
        'repeats': args.repeats,
        'models': rows,
        'runs': runs,
        'environment': {
            'torch': torch.__version__, 'threads': args.threads,
            'cpu': cpu_model(), 'cpu_count': os.cpu_count(),
            'python': platform.python_version(),
            'time': time.strftime('%Y-%m-%dT%H:%M:%S%z'),
        },
        'memory_method': 'fresh child per model, MALLOC_MMAP_THRESHOLD_=65536; '
                         'peak = VmHWM of the last step (after clear_refs=5) '
                         'minus VmRSS after the imports; step extra = VmHWM '
                         'minus VmRSS just before the last step',
        'target': {'peak_ratio_max': TARGET_RATIO, 'paper_gb': PAPER_GB},
    }
    if {'bevdepth', 'iabev'} <= set(rows):
        ia, bd = rows['iabev'], rows['bevdepth']
        record['ratios'] = {
            'peak_rss': ia['peak_rss_mb'] / bd['peak_rss_mb'],
            'step_extra': ia['step_extra_mb'] / bd['step_extra_mb'],
            'step_time': ia['steady_step_s'] / bd['steady_step_s']}
        record['target']['met'] = record['ratios']['peak_rss'] <= TARGET_RATIO
    with atomic_write(args.output) as f:
        json.dump(record, f, indent=2)
        f.write('\n')
    if 'ratios' in record:
        print_table(record)
    print(f'wrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
