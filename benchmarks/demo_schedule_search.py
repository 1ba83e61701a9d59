"""Choose the demo's schedule without its val split: train BEVDepth (or
IA-BEV) from scratch / from a checkpoint on one synthetic world and evaluate
on another world's val, appending one record per run to a JSON file.

The demo (``iabev demo``) is evaluated once, at the end, on the *demo*
world's val; its settings are chosen here on the *pre-training* world
(seed 23): a warm-start candidate is trained on its train split and scored
on its val split, which the demo never evaluates on.

    IABEV_CPU_THREADS=1 python benchmarks/demo_schedule_search.py \
        --config configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py --lr 4e-3 \
        --iters 600 --warmup 50 --tag lr4e-3_600

Timings depend on the load of the machine (recorded with each run, together
with the process CPU seconds per iteration, which depend on it much less).
"""
from __future__ import annotations

import argparse
import json
import os
import os.path as osp
import resource
import time


def parse_overrides(items):
    """``KEY=VALUE`` strings -> dict; a value is a Python literal where it
    parses as one (``(0, 0)``, ``1e-3``, ``False``), else the string."""
    import ast
    out = {}
    for item in items:
        key, sep, value = item.partition('=')
        if not sep or not key:
            raise SystemExit(f'--cfg-options: expected KEY=VALUE, got {item!r}')
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--config', required=True)
    p.add_argument('--data-root', default='data/synthetic_demo_pretrain')
    p.add_argument('--lr', type=float, required=True)
    p.add_argument('--iters', type=int, required=True)
    p.add_argument('--warmup', type=int, default=50)
    p.add_argument('--load-from', default=None)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--tag', required=True)
    p.add_argument('--note', default='',
                   help='what else ran on the machine (recorded)')
    p.add_argument('--cfg-options', nargs='+', default=[],
                   metavar='KEY=VALUE',
                   help='config overrides (mmengine dotted keys, list items '
                   'by index, values as Python literals), e.g. the lever '
                   '`train_dataloader.dataset.pipeline.3.rot_lim=(0,0)`')
    p.add_argument('--work-dir', default='work_dirs/demo_schedule_search')
    p.add_argument('--out', default='benchmarks/results/demo_schedule_search.json')
    args = p.parse_args()

    import iabev_plugin  # noqa: F401
    from iabev_plugin.apis.training import MIN_LR, train_then_test

    overrides = parse_overrides(args.cfg_options)

    def prepare(cfg):
        cfg.merge_from_dict(overrides)
        cfg.optim_wrapper.optimizer.lr = args.lr
        cfg.train_cfg.max_iters = args.iters
        cfg.param_scheduler = [
            dict(type='LinearLR', start_factor=0.1, by_epoch=False, begin=0,
                 end=args.warmup),
            dict(type='CosineAnnealingLR', by_epoch=False, begin=args.warmup,
                 end=args.iters, eta_min=MIN_LR)]

    work_dir = osp.join(args.work_dir, args.tag)
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.time()
    runner, result = train_then_test(
        args.config, work_dir, args.data_root, seed=args.seed,
        load_from=args.load_from, prepare=prepare)
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    record = dict(
        tag=args.tag, config=args.config, data_root=args.data_root,
        lr=args.lr, iters=args.iters, warmup=args.warmup,
        cfg_options=overrides,
        load_from=args.load_from, seed=args.seed,
        cpu_threads=result['cpu_threads'],
        train_seconds=result['train_seconds'],
        test_seconds=result['test_seconds'],
        process_cpu_seconds=cpu, wall_seconds=time.time() - t0,
        load_average=list(os.getloadavg()),
        note=args.note,
        metrics={k: v for k, v in result['metrics'].items()
                 if k.startswith(('NuScenes/mAP', 'NuScenes/NDS',
                                  'depth/AbsRel', 'depth/fg_AbsRel'))},
        checkpoint=result['checkpoint'])
    records = []
    if osp.isfile(args.out):
        with open(args.out) as f:
            records = json.load(f)
    records.append(record)
    tmp = args.out + '.tmp'
    with open(tmp, 'w') as f:
        json.dump(records, f, indent=2)
    os.replace(tmp, args.out)
    print(json.dumps(record, indent=2))


if __name__ == '__main__':
    main()
