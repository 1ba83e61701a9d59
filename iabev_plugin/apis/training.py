"""Train a config on a synthetic world, then test it once: the one path the
demo and the fidelity protocol (``iabev ablate``) share.

Two schedules:

* the config's own (``iters=None``): what ``iabev train`` would do;
* a *fine-tuning* schedule of ``iters`` iterations (:func:`fine_tune_schedule`:
  a short linear warm-up, then a cosine decay to ``MIN_LR``), the same for
  every arm of a comparison, optionally from a checkpoint (``load_from``).

Validation during training is switched off: every run is evaluated exactly
once, after training, by the test loop.
"""
from __future__ import annotations

import os.path as osp
import time
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

WARMUP_ITERS = 20          # linear warm-up of the fine-tuning schedule (at most)
MIN_LR = 1e-5              # the cosine decay's floor


def fine_tune_schedule(iters: int) -> List[dict]:
    """mmengine ``param_scheduler`` of a fine-tuning run of ``iters``
    iterations: linear warm-up from 0.1x over ``min(20, iters // 10)``
    iterations (at least one), then cosine decay to ``MIN_LR``."""
    if iters < 1:
        raise ValueError(f'fine_tune_schedule: iters must be >= 1, got {iters}')
    warm = min(WARMUP_ITERS, max(1, iters // 10))
    return [dict(type='LinearLR', start_factor=0.1, by_epoch=False, begin=0,
                 end=warm),
            dict(type='CosineAnnealingLR', by_epoch=False, begin=warm,
                 end=iters, eta_min=MIN_LR)]


def train_then_test(config: str, work_dir: str, data_root: str, *,
                    seed: Optional[int] = None, iters: Optional[int] = None,
                    load_from: Optional[str] = None,
                    cfg_options: Optional[Dict[str, Any]] = None,
                    prepare: Optional[Callable[[Any], None]] = None,
                    test: bool = True,
                    grad_diagnostics_interval: Union[
                        None, int, Callable[[int], int]] = None,
                    grad_diagnostics_first_iter: bool = True
                    ) -> Tuple[Any, Dict[str, Any]]:
    """Train ``config`` on the world at ``data_root``, test it once.

    Args:
        config: config file.
        work_dir: the run's folder (logs, the final checkpoint).
        data_root: a synthetic world with its info files; every
            ``data_root`` / ``ann_file`` of the config is pointed at it.
        seed: ``randomness.seed``; None keeps the config's.
        iters: None = the config's own schedule; else ``iters`` iterations of
            :func:`fine_tune_schedule`.
        load_from: checkpoint to start from.  Loaded non-strictly: an IA-BEV
            config loads a BEVDepth checkpoint, whose SPM decoders, stereo
            matcher and stride-4 neck branch are new by design (missing keys);
            every BEVDepth weight lands in place
            (``tests/models/detectors/test_iabev.py``).
        cfg_options: config overrides (``--cfg-options``).
        prepare: called with the config after its data root is set (e.g. to
            point it at other info files).
        test: False skips the test pass (``metrics`` is then empty).
        grad_diagnostics_interval: add
            :class:`~iabev_plugin.engine.diagnostics.GradientDiagnosticsHook`
            at this interval, or at ``f(max_iters)`` for a callable (None:
            none).
        grad_diagnostics_first_iter: the hook also measures at iteration 1.

    Returns:
        ``(runner, result)``: the trained runner (its model is the trained
        model, ready for pictures) and ``dict(metrics, train_seconds,
        test_seconds, iters, checkpoint, grad_diagnostics, cpu_threads)``
        (``cpu_threads``: the counts :class:`CPUThreadsHook` chose, None
        without that hook).
    """
    from iabev_plugin.apis.demo import set_data_root
    from iabev_plugin.engine.diagnostics import GradientDiagnosticsHook, summarize
    from iabev_plugin.utils.config import build_runner, load_config

    t0 = time.time()
    cfg = load_config(config, cfg_options, work_dir)
    set_data_root(cfg, cfg.get('data_root', data_root), data_root)
    if prepare is not None:
        prepare(cfg)
    if seed is not None:
        cfg.randomness = dict(seed=int(seed), deterministic=False)
    if iters is not None:
        cfg.train_cfg.max_iters = int(iters)
        cfg.param_scheduler = fine_tune_schedule(int(iters))
    max_iters = int(cfg.train_cfg.max_iters)
    # no val pass during training: mmengine's loop also validates at the
    # last iteration whatever val_interval says, which here only repeats
    # the test pass below (10-13 s per run on 2 cores); val_begin past the
    # end turns that off
    cfg.train_cfg.val_interval = max_iters + 1
    cfg.train_cfg.val_begin = max_iters + 1
    cfg.default_hooks.checkpoint = dict(type='CheckpointHook', interval=max_iters,
                                        by_epoch=False, max_keep_ckpts=1)
    if callable(grad_diagnostics_interval):
        grad_diagnostics_interval = grad_diagnostics_interval(max_iters)
    if grad_diagnostics_interval:
        cfg.custom_hooks = list(cfg.get('custom_hooks', None) or []) + [
            dict(type='iabev.GradientDiagnosticsHook',
                 interval=int(grad_diagnostics_interval),
                 first_iter=bool(grad_diagnostics_first_iter))]
    if load_from is not None:
        cfg.load_from = load_from
        cfg.load_strict = False
        cfg.resume = False
    runner = build_runner(cfg)
    runner.train()
    t1 = time.time()
    metrics = runner.test() if test else {}
    t2 = time.time()
    from iabev_plugin.engine.threads import CPUThreadsHook
    history = next((h.history for h in runner.hooks
                    if isinstance(h, GradientDiagnosticsHook)), [])
    # the intra-op thread count(s) the run trained with: its numbers are
    # reproducible at that count
    threads = next(([t for _, _, t in h.history] for h in runner.hooks
                    if isinstance(h, CPUThreadsHook)), None)
    return runner, dict(
        metrics={k: float(v) for k, v in metrics.items()},
        train_seconds=t1 - t0, test_seconds=t2 - t1, iters=max_iters,
        checkpoint=osp.join(work_dir, f'iter_{max_iters}.pth'),
        grad_diagnostics=summarize(history), cpu_threads=threads)
