"""Issue 20, part 3 (short): do the stereo-matcher levers make SBL match?

Protocol (fixed before the runs, written into every result file):

1. The demo world (``iabev_plugin.apis.ablate.EVAL_WORLD``: seed 0, 10
   scenes x 20 samples, 128x352) and its selection split
   (:func:`write_selection_split`, 2 held-out train scenes by name; val is
   never read).
2. Warm start: BEVDepth (its CPU config) ``--warm-iters`` iterations of the
   fine-tune schedule on the *fit* train scenes.  (The full protocol warms up
   on a separate pre-training world for 1000 iterations; that does not fit
   this session's CPU budget, so this is a shorter stand-in, said so in the
   record.)
3. Two arms fine-tune ``--iters`` iterations from that checkpoint on the fit
   scenes, same seed and schedule: ``levers_off`` (the IA-BEV CPU config as
   shipped) and ``levers_on`` (``configs/iabev/
   iabev_r18_2key_synthetic_cpu_matcher.py``).
4. ``iabev diagnose-stereo`` of each arm on the held-out train scenes
   (``nuscenes_infos_train_holdout_h2.pkl``): static-object-cell stereo mu
   AbsRel, median sigma, fused vs mono AbsRel.

Each stage is cached in the work dir (a finished stage is not rerun).
Run with ``IABEV_CPU_THREADS=1``; timings are of a shared machine.

    PYTHONPATH=$PWD IABEV_CPU_THREADS=1 python benchmarks/stereo_matcher_experiment.py \\
        --warm-iters 300 --iters 150
"""
from __future__ import annotations

import argparse
import json
import os
import os.path as osp
import time

IABEV_CPU = 'configs/iabev/iabev_r18_2key_synthetic_cpu.py'
# arm -> (config, cfg_options)
ARMS = {
    'levers_off': (IABEV_CPU, None),
    'levers_on': ('configs/iabev/iabev_r18_2key_synthetic_cpu_matcher.py',
                  None),
    # lever a alone: the matcher's own supervision, everything else as
    # shipped (added after the two runs above, to tell which lever moved
    # sigma; chosen before its result was seen)
    'stereo_loss_only': (IABEV_CPU, {'model.stereo_loss': dict(
        type='StereoMatchingLoss', depth_bins=[2.0, 58.0, 1.0],
        loss_weight=1.0)}),
    # all levers but the training moving mask: does the mask cost the fusion
    # gain (added after the three runs above, before its result was seen)
    'levers_on_no_moving_mask': (
        'configs/iabev/iabev_r18_2key_synthetic_cpu_matcher.py',
        {'model.stereo_moving_speed': None}),
}


def main() -> None:
    import iabev_plugin  # noqa: F401
    from iabev_plugin.apis.ablate import (BASELINE_CONFIG, EVAL_WORLD,
                                          point_ann_files, world_root,
                                          write_selection_split)
    from iabev_plugin.apis.demo import ensure_synthetic_dataset
    from iabev_plugin.apis.diagnose import diagnose_stereo
    from iabev_plugin.apis.training import train_then_test

    p = argparse.ArgumentParser()
    p.add_argument('--data-dir', default='data')
    p.add_argument('--work-dir', default='work_dirs/stereo_matcher')
    p.add_argument('--warm-iters', type=int, default=300)
    p.add_argument('--iters', type=int, default=150)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--arms', nargs='+', default=list(ARMS))
    p.add_argument('--out-prefix',
                   default='benchmarks/results/stereo_diagnostics_matcher')
    args = p.parse_args()

    world = dict(EVAL_WORLD)
    root = world_root(args.data_dir, world)
    ensure_synthetic_dataset(root, world['num_scenes'],
                             world['samples_per_scene'], world['image_size'],
                             world['seed'])
    split = write_selection_split(root, 2)

    def fit_only(cfg):
        point_ann_files(cfg, root, train=split['fit_file'])

    protocol = dict(
        world=world, split=split,
        warm_start=dict(config=BASELINE_CONFIG, iters=args.warm_iters,
                        data='fit train scenes of the same world (a shorter '
                        'stand-in for the 1000-iteration warm start on a '
                        'separate pre-training world)'),
        fine_tune=dict(iters=args.iters, seed=args.seed,
                       data='fit train scenes', schedule='fine_tune_schedule'),
        diagnosed_on=split['holdout_file'] + ' (held-out train scenes, not '
        'val)', cpu_threads=os.environ.get('IABEV_CPU_THREADS'),
        note='2 shared CPU cores, other jobs running: timings are not of '
        'an idle machine')
    warm_dir = osp.join(args.work_dir, 'warm_start')
    warm_ckpt = osp.join(warm_dir, f'iter_{args.warm_iters}.pth')
    if not osp.isfile(warm_ckpt):
        t0 = time.time()
        train_then_test(BASELINE_CONFIG, warm_dir, root, seed=args.seed,
                        iters=args.warm_iters, prepare=fit_only, test=False)
        print(f'[matcher] warm start {time.time() - t0:.0f} s', flush=True)
    for arm in args.arms:
        config, options = ARMS[arm]
        run_dir = osp.join(args.work_dir, arm)
        ckpt = osp.join(run_dir, f'iter_{args.iters}.pth')
        train_s = None
        if not osp.isfile(ckpt):
            t0 = time.time()
            train_then_test(config, run_dir, root, seed=args.seed,
                            iters=args.iters, load_from=warm_ckpt,
                            cfg_options=options, prepare=fit_only,
                            test=False)
            train_s = time.time() - t0
            print(f'[matcher] {arm}: {train_s:.0f} s', flush=True)
        out = f'{args.out_prefix}_{arm}.json'
        rec = dict(protocol, arm=arm, config=config, cfg_options=options,
                   train_seconds=train_s,
                   checkpoint=ckpt, warm_checkpoint=warm_ckpt)
        result = diagnose_stereo(config, ckpt, data_root=root, out=out,
                                 cfg_options=options,
                                 ann_file=split['holdout_file'],
                                 protocol=rec, progress=False)
        print(f'[matcher] {arm}: ' + json.dumps(result.get('static'),
                                                 indent=None), flush=True)


if __name__ == '__main__':
    main()
