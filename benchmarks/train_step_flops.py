"""How close the demo's train step runs to the CPU's float32 matmul limit.

For the demo configs (BEVDepth and IA-BEV, the CPU R18 configs that
``iabev demo`` trains; ``--head`` picks the light-head pair the demo trains
by default, the full-head pair of the fidelity protocol, or both), on one
real batch of a synthetic world:

1. **FLOPs per train step** (forward + backward) with
   ``torch.utils.flop_counter.FlopCounterMode``, per model component
   (backbone, neck, depth net, stereo, view transform, BEV encoder, head,
   losses; the module tree of the detector).  The counter counts the
   matrix ops (convolutions, matmuls, their gradients), which are what a
   CPU can run near its peak; element-wise ops, batch norm and data
   movement count 0 FLOPs and show up as time only.
2. **Time per component** (forward + backward, ``torch.profiler`` self
   time attributed as in ``benchmarks/profile_train_step.py``) and the
   unprofiled time of the whole step (median).
3. **The machine's float32 matmul throughput** at the same thread count
   (square ``torch.mm``, median), measured between the steps so that a
   competing load hits both alike.

It prints, per component, GFLOP / step, ms / step, achieved GFLOP/s and the
ratio to the matmul throughput, and writes a JSON record.  With
``--isa both`` (default) it runs once natively and once with
``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2`` (a 2-core AVX2 CPU
imitated on a bigger one; on an AVX2-only CPU both are the same), each in a
fresh process (the variables are read when torch loads).

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/train_step_flops.py \
        --data-root data/synthetic_demo --threads 2
"""
from __future__ import annotations

import argparse
import collections
import copy
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'benchmarks'))

AVX2_ENV = dict(ATEN_CPU_CAPABILITY='avx2', ONEDNN_MAX_CPU_ISA='AVX2')
# component of a module path below the detector (first match wins); the
# rest (the detector's own glue, loss code outside modules) is 'other'
COMPONENT_OF = (
    ('img_backbone', 'backbone'), ('img_neck', 'neck'),
    ('depth_net', 'depth net'), ('stereo', 'stereo'),
    ('instance_parser', 'instance parser'),
    ('view_transformer', 'view transform'), ('bev_encoder', 'BEV encoder'),
    ('bbox_head', 'head'), ('depth_loss', 'losses'),
    ('instance_depth_loss', 'losses'), ('data_preprocessor', 'other'),
)
# profile_train_step's component names -> ours
PROFILE_COMPONENT = {
    'img_backbone': 'backbone', 'img_neck': 'neck', 'depth_net': 'depth net',
    'depth_net.depth_net': 'depth net', 'stereo': 'stereo',
    'stereo.matcher': 'stereo', 'instance_parser': 'instance parser',
    'view_transformer': 'view transform', 'bev_encoder': 'BEV encoder',
    'bbox_head': 'head', 'bbox_head.loss': 'losses',
    'depth_loss': 'losses', 'instance_depth_loss': 'losses',
}
ORDER = ('backbone', 'neck', 'depth net', 'stereo', 'instance parser',
         'view transform', 'BEV encoder', 'head', 'losses', 'other')


# the detector's children whose forward is one component (see COMPONENT_OF)
def _components(model):
    for prefix, name in COMPONENT_OF:
        obj = getattr(model, prefix, None)
        if obj is not None and hasattr(obj, 'forward'):
            yield prefix, name, obj


def count_flops(model, batch, wrapper) -> dict:
    """FLOPs of one train step per component (forward + backward).

    ``torch.utils.flop_counter``'s per-op formulas, attributed by our own
    dispatch mode: a forward op to the component whose ``forward`` it runs
    in, a backward op to the component of the forward op that made the
    autograd node running it (``torch._C._current_autograd_node``; the
    module tracker of ``FlopCounterMode`` loses its place in backward when
    a module returns lists or dicts, as the neck and head do).
    """
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_flatten
    from torch.utils.flop_counter import flop_registry

    current = ['other']
    node_comp = {}
    per = collections.Counter()

    class Mode(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            out = func(*args, **kwargs)
            node = torch._C._current_autograd_node()
            comp = node_comp.get(id(node), 'other') if node is not None \
                else current[-1]
            packet = func._overloadpacket
            if packet in flop_registry:
                per[comp] += flop_registry[packet](
                    *args, **kwargs, out_val=out)
            return out

    originals = []
    for prefix, name, obj in _components(model):
        fn = obj.forward

        def wrapped(*a, __fn=fn, __name=name, **k):
            current.append(__name)
            try:
                out = __fn(*a, **k)
            finally:
                current.pop()
            return out
        originals.append((obj, fn))
        obj.forward = wrapped

    keep = []        # the tagged nodes stay alive: their ids stay unique

    # grad_fn of every tensor made in a component -> that component
    def tag(tensors, comp):
        for t in tensors:
            if isinstance(t, torch.Tensor) and t.grad_fn is not None and \
                    id(t.grad_fn) not in node_comp:
                node_comp[id(t.grad_fn)] = comp
                keep.append(t.grad_fn)

    # grad_fn objects are set after dispatch returns: tag them from a
    # function mode, which sees the autograd-level outputs
    from torch.overrides import TorchFunctionMode

    class FnTag(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            if torch._C._current_autograd_node() is None:
                tag(tree_flatten(out)[0], current[-1])
            return out

    try:
        with FnTag(), Mode():
            model.train_step(copy.deepcopy(batch), wrapper)
    finally:
        for obj, fn in originals:
            obj.forward = fn
    del keep
    total = sum(per.values())
    return dict(total=total, components=dict(per))


def matmul_gflops(n: int = 1024, reps: int = 5) -> float:
    """Median float32 ``torch.mm`` throughput (GFLOP/s) of n x n matrices."""
    import torch
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    return 2 * n ** 3 / statistics.median(times) / 1e9


def measure(name: str, config: str, data_root: str, steps: int,
            warmup: int) -> dict:
    import torch
    from bench_train_step_speed import build
    from profile_train_step import attribute, instrument
    from torch.profiler import ProfilerActivity, profile, record_function

    model, batch, make_wrapper = build(config, data_root)
    model.train()
    wrapper = make_wrapper(model, 'auto')
    flops = count_flops(model, batch, wrapper)
    for _ in range(warmup):
        model.train_step(copy.deepcopy(batch), wrapper)
    step_s, mm = [], [matmul_gflops()]
    for _ in range(steps):                      # unprofiled, interleaved
        data = copy.deepcopy(batch)
        t0 = time.perf_counter()
        model.train_step(data, wrapper)
        step_s.append(time.perf_counter() - t0)
        mm.append(matmul_gflops())
    instrument(model)
    datas = [copy.deepcopy(batch) for _ in range(steps)]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for data in datas:
            with record_function('train_step'):
                model.train_step(data, wrapper)
    events = prof.events()
    profiled_ms = sum(e.cpu_time_total for e in events
                      if e.name == 'train_step') / steps / 1e3
    raw = attribute([e for e in events if e.name != 'train_step'])
    comp_ms = collections.Counter()
    for key, us in raw.items():
        base = key[:-4] if key.endswith('.bwd') else key
        comp_ms[PROFILE_COMPONENT.get(base, 'other')] += us / steps / 1e3
    # the profiler inflates small ops: scale to the unprofiled step
    step_ms = statistics.median(step_s) * 1e3
    scale = step_ms / sum(comp_ms.values())
    comp_ms = {k: v * scale for k, v in comp_ms.items()}
    peak = statistics.median(mm)
    rows = {}
    for comp in ORDER:
        f = flops['components'].get(comp, 0)
        ms = comp_ms.get(comp, 0.0)
        if f == 0 and ms == 0:
            continue
        achieved = f / (ms / 1e3) / 1e9 if ms > 0 else 0.0
        rows[comp] = dict(gflop=f / 1e9, ms=ms, gflops=achieved,
                          ratio=achieved / peak)
    achieved = flops['total'] / (step_ms / 1e3) / 1e9
    return dict(model=name, config=config, step_ms=step_ms,
                step_ms_all=[s * 1e3 for s in step_s],
                profiled_step_ms=profiled_ms, gflop=flops['total'] / 1e9,
                gflops=achieved, matmul_gflops=peak,
                matmul_gflops_all=mm, ratio=achieved / peak,
                components=rows, threads=torch.get_num_threads(),
                cpu_capability=torch.backends.cpu.get_cpu_capability())


def print_table(res: dict, isa: str) -> None:
    print(f"\n{res['model']} ({isa}, {res['cpu_capability']}, "
          f"{res['threads']} thread(s)): {res['gflop']:.1f} GFLOP / step in "
          f"{res['step_ms']:.0f} ms = {res['gflops']:.1f} GFLOP/s; float32 "
          f"matmul {res['matmul_gflops']:.1f} GFLOP/s; ratio "
          f"{res['ratio']:.2f}")
    print('| component | GFLOP / step | ms / step | GFLOP/s | of matmul |')
    print('|---|---|---|---|---|')
    for comp, r in res['components'].items():
        print(f"| {comp} | {r['gflop']:.2f} | {r['ms']:.0f} | "
              f"{r['gflops']:.1f} | {r['ratio']:.2f} |")


def demo_configs(head: str) -> dict:
    """``name -> config`` of the demo's pairs: ``head`` 'light', 'full' or
    'both' (:data:`iabev_plugin.apis.demo.DEMO_CONFIGS`)."""
    from iabev_plugin.apis.demo import DEMO_CONFIGS
    heads = list(DEMO_CONFIGS) if head == 'both' else [head]
    return {f'{shown} ({h} head)': DEMO_CONFIGS[h][key]
            for h in heads
            for shown, key in (('BEVDepth', 'bevdepth'), ('IA-BEV', 'iabev'))}


def child(args) -> int:
    import torch
    torch.set_num_threads(args.threads)
    configs = demo_configs(args.head)
    out = {name: measure(name, str(REPO / cfg), args.data_root, args.steps,
                         args.warmup) for name, cfg in configs.items()}
    sys.stdout.write("\n")
    json.dump(out, sys.stdout)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--data-root', default='data/synthetic_demo')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--steps', type=int, default=5)
    p.add_argument('--warmup', type=int, default=2)
    p.add_argument('--isa', choices=['native', 'avx2', 'both'],
                   default='both')
    p.add_argument('--head', choices=['light', 'full', 'both'],
                   default='both',
                   help="the demo's config pairs to measure (default both)")
    p.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    p.add_argument('--output', default=str(
        REPO / 'benchmarks/results/train_step_flops.json'))
    args = p.parse_args()
    if args.child:
        return child(args)
    if not os.path.isfile(os.path.join(args.data_root,
                                       'nuscenes_infos_train.pkl')):
        print(f'{args.data_root}/nuscenes_infos_train.pkl not found: run '
              '`make demo` (or `iabev make-synthetic`) first',
              file=sys.stderr)
        return 2
    isas = ['native', 'avx2'] if args.isa == 'both' else [args.isa]
    results = {}
    for isa in isas:
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads),
                   PYTHONPATH=str(REPO))
        if isa == 'avx2':
            env.update(AVX2_ENV)
        else:
            for key in AVX2_ENV:
                env.pop(key, None)
        cmd = [sys.executable, __file__, '--child', '--data-root',
               args.data_root, '--threads', str(args.threads), '--steps',
               str(args.steps), '--warmup', str(args.warmup), '--head',
               args.head]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.stderr.write(proc.stderr[-4000:])
            raise RuntimeError(f'train_step_flops: the {isa} run failed '
                               f'(exit {proc.returncode})')
        results[isa] = json.loads(proc.stdout.strip().splitlines()[-1])
        for res in results[isa].values():
            print_table(res, isa)
    from iabev_plugin.utils.io import atomic_write
    record = dict(benchmark='train_step_flops', threads=args.threads,
                  head=args.head, configs=demo_configs(args.head),
                  steps=args.steps, warmup=args.warmup,
                  python=platform.python_version(),
                  load_average=os.getloadavg(), results=results,
                  note='FlopCounterMode counts convolutions / matmuls '
                  '(forward + backward); element-wise ops, batch norm and '
                  'copies count 0 FLOPs. Times are only as good as the '
                  'machine was idle: see load_average.')
    with atomic_write(args.output) as f:
        json.dump(record, f, indent=1)
    print(f'\nwrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
