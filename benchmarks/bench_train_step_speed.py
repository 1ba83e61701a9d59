"""Time of one training step of the demo's CPU configs: float32 vs bfloat16
autocast, NCHW vs NHWC (``channels_last``), side by side in one process.

One step is what mmengine's runner does per iteration: ``model.train_step``
(preprocessor, forward in loss mode, backward, clip, AdamW step) with the
optimiser wrapper of the config (``AutocastOptimWrapper``, disabled for the
float32 rows).  Models: ``configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py``
and ``configs/iabev/iabev_r18_2key_synthetic_cpu.py``; inputs: one real batch
(2 samples, 2 frames x 6 cameras at 128x352) of the demo world, so run the
demo (or ``iabev make-synthetic`` + ``create-data``) first.  Data loading is
not timed (it runs in a worker during training).

    .venv/bin/python benchmarks/bench_train_step_speed.py
        [--data-root data/synthetic_demo] [--threads 2] [--steps 6]
        [--output benchmarks/results/train_step_speed_native.json]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from iabev_plugin.utils.io import atomic_write  # noqa: E402

CONFIGS = {
    'BEVDepth': 'configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py',
    'IA-BEV': 'configs/iabev/iabev_r18_2key_synthetic_cpu.py',
}
VARIANTS = (('float32', False), ('float32', True),
            ('bfloat16', False), ('bfloat16', True), ('auto', True))


def cpu_flags() -> list:
    try:
        with open('/proc/cpuinfo') as f:
            flags = next(line for line in f if line.startswith('flags')).split()
    except (OSError, StopIteration):
        return []
    return sorted(set(flags) & {'avx2', 'avx512f', 'avx512_bf16', 'amx_bf16'})


def build(config: str, data_root: str):
    from mmengine.dataset import pseudo_collate
    from mmengine.registry import DefaultScope, init_default_scope

    from iabev_plugin.apis.demo import set_data_root
    from iabev_plugin.utils.config import load_config
    from iabev_plugin.registry import DATASETS, MODELS, OPTIM_WRAPPERS
    cfg = load_config(str(REPO / config), None, '/tmp/bench_train_step_speed')
    set_data_root(cfg, cfg.get('data_root', data_root), data_root)
    init_default_scope('iabev')
    with DefaultScope.overwrite_default_scope('iabev'):
        dataset = DATASETS.build(copy.deepcopy(cfg.train_dataloader.dataset))
        torch.manual_seed(0)
        batch = pseudo_collate([dataset[i] for i in range(
            cfg.train_dataloader.batch_size)])
        model = MODELS.build(copy.deepcopy(cfg.model))
        model.init_weights()

    def make_wrapper(net, dtype):
        opt_cfg = dict(cfg.optim_wrapper.optimizer)
        if opt_cfg.pop('type').split('.')[-1] != 'AdamW':
            raise ValueError(f'{config}: the benchmark expects AdamW')
        with DefaultScope.overwrite_default_scope('iabev'):
            return OPTIM_WRAPPERS.build(dict(
                # 'auto': what the demo configs use (bfloat16 only where
                # the CPU runs it natively); the others are forced
                type='AutocastOptimWrapper', dtype=dtype,
                clip_grad=cfg.optim_wrapper.get('clip_grad'),
                optimizer=torch.optim.AdamW(net.parameters(), **opt_cfg)))
    return model, batch, make_wrapper


def time_variant(model, batch, make_wrapper, dtype, channels_last, steps):
    net = copy.deepcopy(model)
    net.channels_last = channels_last
    net.train()
    wrapper = make_wrapper(net, dtype)
    times, losses = [], []
    for i in range(steps + 2):              # 2 warm-up steps
        data = copy.deepcopy(batch)
        t0 = time.perf_counter()
        log = net.train_step(data, wrapper)
        dt = time.perf_counter() - t0
        losses.append(float(log['loss']))
        if i >= 2:
            times.append(dt)
    chosen = wrapper.precision.dtype if wrapper.precision else dtype
    return dict(dtype=dtype, chosen=chosen, channels_last=channels_last,
                step_s=statistics.median(times), min_s=min(times),
                losses=losses)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--data-root', default='data/synthetic_demo')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--steps', type=int, default=6)
    p.add_argument('--output', default=str(
        REPO / 'benchmarks/results/train_step_speed_native.json'))
    args = p.parse_args()
    if not os.path.isfile(os.path.join(args.data_root,
                                       'nuscenes_infos_train.pkl')):
        print(f'{args.data_root}/nuscenes_infos_train.pkl not found: run '
              '`make demo` (or iabev make-synthetic + create-data) first',
              file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    rows = []
    for name, config in CONFIGS.items():
        model, batch, make_wrapper = build(config, args.data_root)
        for dtype, cl in VARIANTS:
            r = time_variant(model, batch, make_wrapper, dtype, cl, args.steps)
            r['model'] = name
            rows.append(r)
            print(f'  {name:9s} {dtype:9s} ({r["chosen"]}) '
                  f'{"NHWC" if cl else "NCHW"}  '
                  f'{r["step_s"] * 1e3:7.0f} ms/step', flush=True)
    print(f'\nOne training step, {args.threads} threads, median of '
          f'{args.steps} (after 2 warm-up steps); CPU flags: '
          f'{", ".join(cpu_flags()) or "unknown"}\n')
    print(f"torch CPU capability: {torch.backends.cpu.get_cpu_capability()}, "
          f"ONEDNN_MAX_CPU_ISA={os.environ.get('ONEDNN_MAX_CPU_ISA', '')}\n")
    print('| model | dtype (chosen) | layout | ms / step | vs float32 NCHW |')
    print('|---|---|---|---|---|')
    for r in rows:
        base = next(b for b in rows if b['model'] == r['model']
                    and b['dtype'] == 'float32' and not b['channels_last'])
        r['speedup'] = base['step_s'] / r['step_s']
        print(f"| {r['model']} | {r['dtype']} ({r['chosen']}) | "
              f"{'NHWC' if r['channels_last'] else 'NCHW'} | "
              f"{r['step_s'] * 1e3:.0f} | {r['speedup']:.2f}x |")
    record = dict(benchmark='train_step_speed', threads=args.threads,
                  steps=args.steps, torch=torch.__version__,
                  python=platform.python_version(), cpu_flags=cpu_flags(),
                  cpu_capability=torch.backends.cpu.get_cpu_capability(),
                  onednn_max_cpu_isa=os.environ.get('ONEDNN_MAX_CPU_ISA', ''),
                  machine=platform.machine(), rows=rows)
    with atomic_write(args.output) as f:
        json.dump(record, f, indent=2)
    print(f'\nwrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
