"""Latency of one inference of the demo configs: onnxruntime (CPU) on the
exported graph against PyTorch eager, side by side in one process.

Models: ``configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py`` and
``configs/iabev/iabev_r18_2key_synthetic_cpu.py`` (weights from
``--checkpoint NAME=PATH``, else randomly initialised: latency does not
depend on the weights, except IA-BEV's SBL, whose second round runs on the
pixels the first leaves uncertain - with random weights that is every
pixel, the slowest case).  Input: the first val sample of the demo world
(batch 1, 2 frames x 6 cameras at 128x352; run the demo, or
``iabev make-synthetic`` + ``create-data``, first).

Rows (median of ``--repeats`` interleaved rounds after 2 warm-up rounds):

* ``eager``: ``data_preprocessor`` + ``model(mode='predict')`` in float32
  (the test loop's precision; ``channels_last`` as the config sets it);
* ``onnxruntime``: one ``session.run`` of the exported graph (image
  normalisation, backbone ... head, top-K decoding);
* ``onnxruntime + pre/post``: what a deployment runs around it, in torch:
  the instance parser (IA-BEV) and circle NMS + ``inv(bda)``
  (``iabev_plugin.deploy.inputs``), i.e. the same work as ``eager``.

    .venv/bin/python benchmarks/bench_export.py      # ~5 min on 2 cores
        [--data-root data/synthetic_demo] [--threads 2] [--repeats 10]
        [--checkpoint BEVDepth=PATH --checkpoint IA-BEV=PATH]
        [--onnx BEVDepth=DIR/model.onnx ...]  (reuse exports)
        [--output benchmarks/results/export_latency.json]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_bev_pool import ForeignLoad, wait_for_quiet  # noqa: E402
from iabev_plugin.utils.io import atomic_write  # noqa: E402

CONFIGS = {
    'BEVDepth': 'configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py',
    'IA-BEV': 'configs/iabev/iabev_r18_2key_synthetic_cpu.py',
}
ROWS = ('eager', 'onnxruntime', 'onnxruntime + pre/post')


def _pairs(values, flag):
    out = {}
    for item in values or []:
        if '=' not in item or item.split('=', 1)[0] not in CONFIGS:
            raise SystemExit(f'{flag} {item!r}: expected NAME=PATH with NAME '
                             f'in {list(CONFIGS)}')
        name, path = item.split('=', 1)
        out[name] = path
    return out


def build(name: str, data_root: str, checkpoint):
    from mmengine.dataset import pseudo_collate
    from mmengine.registry import DefaultScope

    from iabev_plugin.apis.demo import set_data_root
    from iabev_plugin.utils.config import load_config
    from iabev_plugin.deploy.onnx_export import load_model
    from iabev_plugin.registry import DATASETS, MODELS
    cfg = load_config(str(REPO / CONFIGS[name]), None, '/tmp/bench_export')
    set_data_root(cfg, cfg.get('data_root', data_root), data_root)
    with DefaultScope.overwrite_default_scope('iabev'):
        dataset = DATASETS.build(copy.deepcopy(cfg.test_dataloader.dataset))
        if checkpoint:
            model = load_model(cfg, checkpoint)
        else:
            torch.manual_seed(0)
            model = MODELS.build(copy.deepcopy(cfg.model))
            model.init_weights()
            model.eval()
        batch = pseudo_collate([dataset[0]])
        example = pseudo_collate([dataset[0], dataset[1]])
    return model, batch, example


def measure(name, model, batch, example, onnx_path, threads, repeats):
    from iabev_plugin.deploy import ExportableDetector
    from iabev_plugin.deploy.inputs import graph_inputs, postprocess
    from iabev_plugin.deploy.onnx_export import OrtModel, export_onnx
    wrapper = ExportableDetector(model).eval()
    names = wrapper.input_names()
    export_s = None
    tmp = None
    if onnx_path is None:
        tmp = tempfile.TemporaryDirectory()
        onnx_path = os.path.join(tmp.name, 'model.onnx')
        inputs, _ = graph_inputs(model, copy.deepcopy(example), names)
        t0 = time.perf_counter()
        export_onnx(wrapper, inputs, onnx_path)
        export_s = time.perf_counter() - t0
    session = OrtModel(onnx_path, threads)

    def run_eager():
        data = model.data_preprocessor(copy.deepcopy(batch), False)
        with torch.no_grad():
            return model(**data, mode='predict')

    def run_ort(inputs):
        return session(inputs)

    def run_ort_full():
        inputs, _ = graph_inputs(model, copy.deepcopy(batch), names)
        out = session(inputs)
        return postprocess(out, model.bbox_head, inputs['bda'],
                           wrapper.task_topk)

    fixed_inputs, _ = graph_inputs(model, copy.deepcopy(batch), names)
    fns = {'eager': run_eager,
           'onnxruntime': lambda: run_ort(fixed_inputs),
           'onnxruntime + pre/post': run_ort_full}
    times = {k: [] for k in fns}
    loads = []
    for round_ in range(repeats + 2):
        with ForeignLoad() as load:
            for key, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                dt = time.perf_counter() - t0
                if round_ >= 2:
                    times[key].append(dt)
        if round_ >= 2:
            loads.append(load.cores)
    # the same boxes from both paths (a sanity check, not the parity run)
    eager_pred = run_eager()[0].pred_instances_3d
    ort_pred = run_ort_full()[0]
    same = (len(eager_pred.scores_3d) == len(ort_pred.scores_3d) and bool(
        torch.allclose(eager_pred.scores_3d, ort_pred.scores_3d, atol=1e-4)))
    if tmp is not None:
        tmp.cleanup()
    return dict(model=name, onnx=None if export_s is not None else onnx_path,
                export_s=export_s,
                ms={k: statistics.median(v) * 1e3 for k, v in times.items()},
                min_ms={k: min(v) * 1e3 for k, v in times.items()},
                foreign_cores=statistics.mean(loads), same_boxes=same)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--data-root', default='data/synthetic_demo')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--checkpoint', action='append', metavar='NAME=PATH')
    p.add_argument('--onnx', action='append', metavar='NAME=PATH')
    p.add_argument('--wait-quiet', type=float, default=30.0,
                   help='seconds to wait for other processes to go quiet')
    p.add_argument('--output', default=str(
        REPO / 'benchmarks/results/export_latency.json'))
    args = p.parse_args()
    checkpoints = _pairs(args.checkpoint, '--checkpoint')
    onnx_paths = _pairs(args.onnx, '--onnx')
    if not os.path.isfile(os.path.join(args.data_root,
                                       'nuscenes_infos_val.pkl')):
        print(f'{args.data_root}/nuscenes_infos_val.pkl not found: run '
              '`make demo` (or iabev make-synthetic + create-data) first',
              file=sys.stderr)
        return 2
    import onnxruntime
    torch.set_num_threads(args.threads)
    before = wait_for_quiet(args.wait_quiet)
    rows = []
    for name in CONFIGS:
        model, batch, example = build(name, args.data_root,
                                      checkpoints.get(name))
        r = measure(name, model, batch, example, onnx_paths.get(name),
                    args.threads, args.repeats)
        r['checkpoint'] = checkpoints.get(name)
        rows.append(r)
        print(f"  {name:9s} " + '  '.join(
            f"{k} {v:7.1f} ms" for k, v in r['ms'].items())
            + f"  (foreign load {r['foreign_cores']:.2f} cores)", flush=True)
    print(f'\nOne inference (batch 1, 2 frames x 6 cameras, 128x352), '
          f'{args.threads} threads, median of {args.repeats} interleaved '
          f'rounds after 2 warm-up rounds\n')
    print('| model | eager ms | onnxruntime ms | onnxruntime + pre/post ms '
          '| eager / onnxruntime + pre/post | foreign load (cores) |')
    print('|---|---:|---:|---:|---:|---:|')
    for r in rows:
        ms = r['ms']
        print(f"| {r['model']} | {ms['eager']:.1f} | {ms['onnxruntime']:.1f}"
              f" | {ms['onnxruntime + pre/post']:.1f} | "
              f"{ms['eager'] / ms['onnxruntime + pre/post']:.2f}x | "
              f"{r['foreign_cores']:.2f} |")
    record = dict(benchmark='export_latency', threads=args.threads,
                  repeats=args.repeats, torch=torch.__version__,
                  onnxruntime=onnxruntime.__version__,
                  python=platform.python_version(),
                  machine=platform.machine(),
                  foreign_cores_before=before, rows=rows)
    with atomic_write(args.output) as f:
        json.dump(record, f, indent=2)
    print(f'\nwrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
