"""Where IA-BEV's training step spends the time BEVDepth's does not.

Profiles ``model.train_step`` (preprocessor, forward in loss mode, backward,
clip, optimiser step; the configs' ``AutocastOptimWrapper``) of the demo
configs with ``torch.profiler`` on one real batch of the demo world, after
warm-up, and attributes every profiled event's *self* CPU time to a
component:

* forward: the innermost wrapped module/method the event ran in (the
  detector's children, the SBL matcher, the losses; see ``COMPONENTS``);
* backward: the component of the forward op that created the autograd node
  (linked by the autograd sequence number), shown as ``<component>.bwd``;
* everything else: ``other`` (optimiser step, clip, Python glue).

Prints the per-component ms / step of both models and the top extra-cost
components of IA-BEV (IA-BEV - BEVDepth), and writes a JSON record.  The
profiler inflates many small ops; ``--time N`` adds the unprofiled ratio:
N steps of each model, interleaved (BEVDepth, IA-BEV, BEVDepth, ...) so that
a competing load hits both alike, median step times and the median of the
per-pair ratios.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profile_train_step.py
        --data-root data/synthetic_demo --threads 1 [--steps 4] [--time 10]
        [--output benchmarks/results/profile_train_step.json]
"""
from __future__ import annotations

import argparse
import collections
import copy
import functools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile, record_function

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'benchmarks'))

from bench_train_step_speed import CONFIGS, build  # noqa: E402
from iabev_plugin.utils.io import atomic_write  # noqa: E402

# (dotted attribute path from the detector, method); missing ones are skipped
COMPONENTS = (
    ('data_preprocessor', 'forward'),
    ('img_backbone', 'forward'), ('img_neck', 'forward'),
    ('depth_net', 'forward'), ('depth_net.depth_net', 'forward'),
    ('view_transformer', 'forward'), ('bev_encoder', 'forward'),
    ('bbox_head', 'forward'), ('bbox_head', 'loss'),
    ('depth_loss', 'forward'),
    ('instance_parser', 'forward'),
    ('stereo', 'forward'), ('stereo.matcher', 'forward'),
    ('instance_depth_loss', 'forward'),
)
_PREFIX = 'comp::'


def _resolve(model, path):
    obj = model
    for part in path.split('.'):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj


def instrument(model) -> None:
    """Wrap each component's method in ``record_function('comp::<name>')``."""
    for path, method in COMPONENTS:
        obj = _resolve(model, path)
        if obj is None or not hasattr(obj, method):
            continue
        name = path if method == 'forward' else f'{path}.{method}'
        fn = getattr(obj, method)

        def wrapped(*a, __fn=fn, __name=name, **k):
            with record_function(_PREFIX + __name):
                return __fn(*a, **k)
        setattr(obj, method, functools.wraps(fn)(wrapped))


def _component(event) -> str | None:
    e = event
    while e is not None:
        if e.name.startswith(_PREFIX):
            return e.name[len(_PREFIX):]
        e = e.cpu_parent
    return None


def attribute(events) -> dict:
    """Self CPU time (us) per component of a list of FunctionEvents."""
    fwd_of_seq = {}
    for e in events:
        if e.sequence_nr >= 0 and not e.name.startswith('autograd::'):
            comp = _component(e)
            if comp is not None:
                fwd_of_seq.setdefault(e.sequence_nr, comp)
    totals = collections.Counter()
    for e in events:
        comp = _component(e)
        if comp is None:
            b = e
            while b is not None and not b.name.startswith(
                    'autograd::engine::evaluate_function'):
                b = b.cpu_parent
            if b is not None and b.sequence_nr in fwd_of_seq:
                comp = fwd_of_seq[b.sequence_nr] + '.bwd'
            elif b is not None:
                comp = 'other.bwd'
            else:
                comp = 'other'
        totals[comp] += e.self_cpu_time_total
    return totals


def profile_model(name, config, data_root, steps, warmup):
    model, batch, make_wrapper = build(config, data_root)
    model.train()
    instrument(model)
    wrapper = make_wrapper(model, 'auto')
    for _ in range(warmup):
        model.train_step(copy.deepcopy(batch), wrapper)
    datas = [copy.deepcopy(batch) for _ in range(steps)]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for data in datas:
            with record_function('train_step'):
                model.train_step(data, wrapper)
    events = prof.events()
    steps_us = [e.cpu_time_total for e in events if e.name == 'train_step']
    totals = attribute([e for e in events if e.name != 'train_step'])
    ops = collections.Counter()
    for e in events:
        if e.name != 'train_step' and not e.name.startswith(_PREFIX):
            ops[e.name] += e.self_cpu_time_total
    return dict(model=name,
                step_ms=sum(steps_us) / steps / 1e3,
                components_ms={k: v / steps / 1e3 for k, v in totals.items()},
                top_ops_ms={k: v / steps / 1e3
                            for k, v in ops.most_common(40)})


def time_interleaved(data_root, steps, warmup) -> dict:
    """Unprofiled train_step times of both models, interleaved."""
    runs = {}
    for name, config in CONFIGS.items():
        model, batch, make_wrapper = build(config, data_root)
        model.train()
        runs[name] = (model, batch, make_wrapper(model, 'auto'))
    times = {name: [] for name in runs}
    for i in range(warmup + steps):
        for name, (model, batch, wrapper) in runs.items():
            data = copy.deepcopy(batch)
            t0 = time.perf_counter()
            model.train_step(data, wrapper)
            if i >= warmup:
                times[name].append(time.perf_counter() - t0)
    pair = [i / b for b, i in zip(times['BEVDepth'], times['IA-BEV'])]
    return dict(steps=steps, times_s=times,
                median_ms={k: statistics.median(v) * 1e3
                           for k, v in times.items()},
                ratio_of_medians=statistics.median(times['IA-BEV'])
                / statistics.median(times['BEVDepth']),
                median_pair_ratio=statistics.median(pair))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--data-root', default='data/synthetic_demo')
    p.add_argument('--threads', type=int, default=1)
    p.add_argument('--steps', type=int, default=4)
    p.add_argument('--warmup', type=int, default=2)
    p.add_argument('--top', type=int, default=15)
    p.add_argument('--time', type=int, default=0, metavar='N',
                   help='also time N unprofiled interleaved steps per model')
    p.add_argument('--output', default=str(
        REPO / 'benchmarks/results/profile_train_step.json'))
    args = p.parse_args()
    if not os.path.isfile(os.path.join(args.data_root,
                                       'nuscenes_infos_train.pkl')):
        print(f'{args.data_root}/nuscenes_infos_train.pkl not found: run '
              '`make demo` first', file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    res = {name: profile_model(name, cfg, args.data_root, args.steps,
                               args.warmup)
           for name, cfg in CONFIGS.items()}
    base, ia = res['BEVDepth'], res['IA-BEV']
    names = set(base['components_ms']) | set(ia['components_ms'])
    rows = sorted(((n, base['components_ms'].get(n, 0.0),
                    ia['components_ms'].get(n, 0.0)) for n in names),
                  key=lambda r: r[1] - r[2])
    extra = ia['step_ms'] - base['step_ms']
    print(f'\nOne train_step (profiled, {args.threads} thread(s), mean of '
          f'{args.steps} after {args.warmup} warm-up): BEVDepth '
          f'{base["step_ms"]:.0f} ms, IA-BEV {ia["step_ms"]:.0f} ms '
          f'({ia["step_ms"] / base["step_ms"]:.2f}x, +{extra:.0f} ms)\n')
    print('| component | BEVDepth ms | IA-BEV ms | extra ms | % of extra |')
    print('|---|---|---|---|---|')
    for n, b, i in rows[:args.top]:
        print(f'| {n} | {b:.1f} | {i:.1f} | {i - b:+.1f} | '
              f'{100 * (i - b) / extra:.0f} % |')
    print('\nTop self-time ops of IA-BEV (ms / step):')
    for k, v in list(ia['top_ops_ms'].items())[:args.top]:
        print(f'  {v:7.1f}  {k} (BEVDepth {base["top_ops_ms"].get(k, 0):.1f})')
    timing = None
    if args.time:
        timing = time_interleaved(args.data_root, args.time, args.warmup)
        m = timing['median_ms']
        print(f'\nUnprofiled, interleaved, median of {args.time}: BEVDepth '
              f'{m["BEVDepth"]:.0f} ms, IA-BEV {m["IA-BEV"]:.0f} ms / step; '
              f'ratio of medians {timing["ratio_of_medians"]:.2f}x, median '
              f'per-pair ratio {timing["median_pair_ratio"]:.2f}x')
    record = dict(benchmark='profile_train_step', threads=args.threads,
                  steps=args.steps, warmup=args.warmup,
                  torch=torch.__version__,
                  python=platform.python_version(),
                  cpu_capability=torch.backends.cpu.get_cpu_capability(),
                  load_average=os.getloadavg(),
                  ratio=ia['step_ms'] / base['step_ms'], results=res,
                  timing=timing)
    with atomic_write(args.output) as f:
        json.dump(record, f, indent=1)
    print(f'\nwrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
