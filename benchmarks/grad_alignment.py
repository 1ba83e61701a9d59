"""Issue 20, part 2: which parameters the instance losses share with
detection, and in which direction they push them.

For SPM-only and IA-BEV (their CPU configs), from one checkpoint (a BEVDepth
warm start; IA-BEV loads every BEVDepth weight, the SPM decoders start at
zero), on ``--batches`` fixed training batches of the fit train scenes
(the train pipeline, augmentation on):

* at the checkpoint (step 0), and after ``--steps`` AdamW steps (the
  configs' lr and weight decay) with clip-grad (``max_norm`` 5, the
  configs') on and off:
  :func:`~iabev_plugin.engine.diagnostics.gradient_alignment`: per module
  group (backbone, neck, depth net, SPM decoders, stereo, BEV encoder,
  head) the gradient norm of detection (the head's losses) and of every
  instance / depth loss, and the cosine between detection's gradient and
  each of theirs.

    PYTHONPATH=$PWD IABEV_CPU_THREADS=1 python benchmarks/grad_alignment.py \\
        --checkpoint work_dirs/stereo_matcher/warm_start/iter_40.pth
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import time
from collections import defaultdict

import numpy as np
import torch

CONFIGS = {
    'spm_only': 'configs/iabev/ablations/synthetic_cpu/'
                'iabev_r18_synthetic_cpu_spm_only.py',
    'iabev': 'configs/iabev/iabev_r18_2key_synthetic_cpu.py',
}
MAX_NORM = 5.0


def _mean(records):
    """Mean over batches of the nested ``norm`` / ``cosine`` dicts."""
    out = {}
    for part in ('norm', 'cosine'):
        acc = defaultdict(lambda: defaultdict(list))
        for rec in records:
            for g, row in rec[part].items():
                for k, v in row.items():
                    if v is not None:
                        acc[g][k].append(v)
        out[part] = {g: {k: float(np.mean(v)) for k, v in row.items()}
                     for g, row in acc.items()}
    out['clip_factor'] = float(np.mean([r['clip_factor'] for r in records]))
    out['total_norm'] = float(np.mean([r['total_norm'] for r in records]))
    return out


def main() -> None:
    import iabev_plugin  # noqa: F401
    from mmengine.dataset import pseudo_collate
    from mmengine.registry import DefaultScope
    from mmengine.runner import load_checkpoint

    from iabev_plugin.apis.ablate import EVAL_WORLD, world_root
    from iabev_plugin.apis.demo import set_data_root
    from iabev_plugin.engine.diagnostics import (gradient_alignment,
                                                 module_groups)
    from iabev_plugin.registry import DATASETS, MODELS
    from iabev_plugin.utils import atomic_write
    from iabev_plugin.utils.config import load_config

    p = argparse.ArgumentParser()
    p.add_argument('--checkpoint', required=True)
    p.add_argument('--data-dir', default='data')
    p.add_argument('--models', nargs='+', default=list(CONFIGS))
    p.add_argument('--batches', type=int, default=2)
    p.add_argument('--steps', type=int, default=4)
    p.add_argument('--out', default='benchmarks/results/grad_alignment.json')
    args = p.parse_args()
    root = world_root(args.data_dir, EVAL_WORLD)
    result = dict(protocol=dict(
        checkpoint=args.checkpoint, world=root,
        data='fit train scenes (nuscenes_infos_train_fit_h2.pkl), train '
        'pipeline, batch 2, fixed sample indices', batches=args.batches,
        steps=args.steps, optimizer='AdamW (config lr / weight decay)',
        clip_grad=dict(on=MAX_NORM, off=None),
        detection='sum of the head losses (task*.loss_heatmap / loss_bbox)',
        cpu_threads=os.environ.get('IABEV_CPU_THREADS'),
        note='2 shared CPU cores under load'), models={})
    for name in args.models:
        t0 = time.time()
        cfg = load_config(CONFIGS[name])
        set_data_root(cfg, cfg.get('data_root', root), root)
        ds_cfg = copy.deepcopy(cfg.train_dataloader.dataset)
        ds_cfg.ann_file = 'nuscenes_infos_train_fit_h2.pkl'   # data_root's
        with DefaultScope.overwrite_default_scope('iabev'):
            torch.manual_seed(0)
            model = MODELS.build(cfg.model)
            model.init_weights()
            dataset = DATASETS.build(ds_cfg)
        load_checkpoint(model, args.checkpoint, map_location='cpu',
                        strict=False, logger='silent')
        init_state = copy.deepcopy(model.state_dict())
        rng = np.random.default_rng(0)
        idx = rng.choice(len(dataset), size=2 * args.batches, replace=False)
        np.random.seed(0)
        batches = [pseudo_collate([dataset[int(i)] for i in idx[2 * b:2 * b + 2]])
                   for b in range(args.batches)]

        def measure():
            model.train()
            buffers = {k: v.detach().clone()
                       for k, v in model.named_buffers()}
            recs = []
            for batch in batches:
                data = model.data_preprocessor(copy.deepcopy(batch), True)
                losses = model(**data, mode='loss')
                recs.append(gradient_alignment(losses, module_groups(model),
                                               max_norm=MAX_NORM))
            with torch.no_grad():       # the measurement trains nothing
                for k, v in model.named_buffers():
                    v.copy_(buffers[k])
            return _mean(recs)

        rows = dict(step0=measure())
        opt_cfg = cfg.optim_wrapper.optimizer
        for clip in ('on', 'off'):
            model.load_state_dict(init_state)
            optim = torch.optim.AdamW(model.parameters(), lr=opt_cfg.lr,
                                      weight_decay=opt_cfg.weight_decay)
            factors = []
            for s in range(args.steps):
                model.train()
                data = model.data_preprocessor(
                    copy.deepcopy(batches[s % len(batches)]), True)
                losses = model(**data, mode='loss')
                loss = sum(v for k, v in losses.items() if 'loss' in k)
                optim.zero_grad()
                loss.backward()
                total = torch.nn.utils.clip_grad_norm_(
                    model.parameters(), MAX_NORM if clip == 'on' else
                    float('inf'))
                factors.append(min(1.0, MAX_NORM / (float(total) + 1e-6)))
                optim.step()
            row = measure()
            row['train_clip_factors'] = factors
            rows[f'after_{args.steps}_steps_clip_{clip}'] = row
        rows['seconds'] = time.time() - t0
        result['models'][name] = rows
        print(f'[grad] {name}: {rows["seconds"]:.0f} s', flush=True)
        with atomic_write(args.out) as f:
            json.dump(result, f, indent=1)


if __name__ == '__main__':
    main()
