"""Latency of one inference: onnxruntime (CPU) on the exported graph
against PyTorch eager, side by side in one process, at 1 and 2 threads.

Models:

* ``BEVDepth`` / ``IA-BEV``: the demo configs
  ``configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py`` and
  ``configs/iabev/iabev_r18_2key_synthetic_cpu.py`` on the first val sample
  of the demo world (batch 1, 2 frames x 6 cameras at 128x352; run the demo,
  or ``iabev make-synthetic`` + ``create-data``, first);
* ``BEVDepth-R50-nuS-DCN``: ``configs/bevdepth/bevdepth_r50_2key_256x704_nus.py``,
  the nuScenes config with BEVDepth's deformable conv in the DepthNet, at its
  real shapes (batch 1, 2 frames x 6 cameras at 256x704, 128x128 BEV), on a
  small synthetic world rendered at nuScenes' 1600x900 and resized by the
  config's own test pipeline (``export_dcn_parity.render_world``; rendered
  into a temporary folder unless ``--nus-world`` names one), random weights
  with DCN offsets of a few pixels (``export_dcn_parity.build``).

Weights from ``--checkpoint NAME=PATH``, else randomly initialised: latency
does not depend on the weights, except IA-BEV's SBL, whose second round
runs on the pixels the first leaves uncertain - with random weights that is
every pixel, the slowest case.  Every model is exported once; each thread
count then gets its own onnxruntime session (``intra_op_num_threads``) and
``torch.set_num_threads``.

Rows (median of ``--repeats`` interleaved rounds after 2 warm-up rounds;
``--repeats-nus`` for the R50 model):

* ``eager``: ``data_preprocessor`` + ``model(mode='predict')`` in float32
  (the test loop's precision; ``channels_last`` as the config sets it);
* ``onnxruntime``: one ``session.run`` of the exported graph (image
  normalisation, backbone ... head, top-K decoding);
* ``onnxruntime + pre/post``: what a deployment runs around it, in torch:
  the instance parser (IA-BEV) and circle NMS + ``inv(bda)``
  (``iabev_plugin.deploy.inputs``), i.e. the same work as ``eager``.

The mean load of other processes during the rounds is recorded (a number
taken on a shared machine is not an idle-machine number).

    .venv/bin/python benchmarks/bench_export.py      # ~25 min on 2 idle cores
        [--data-root data/synthetic_demo] [--threads 1 2] [--repeats 10]
        [--repeats-nus 5] [--models BEVDepth IA-BEV BEVDepth-R50-nuS-DCN]
        [--nus-world DIR] [--checkpoint BEVDepth=PATH --checkpoint IA-BEV=PATH]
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
import export_dcn_parity  # noqa: E402
from iabev_plugin.utils.io import atomic_write  # noqa: E402

NUS_DCN = 'BEVDepth-R50-nuS-DCN'
CONFIGS = {
    'BEVDepth': 'configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py',
    'IA-BEV': 'configs/iabev/iabev_r18_2key_synthetic_cpu.py',
    NUS_DCN: 'configs/bevdepth/bevdepth_r50_2key_256x704_nus.py',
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
    """(model, batch of the timed sample, batch-2 export example)."""
    from mmengine.dataset import pseudo_collate
    from mmengine.registry import DefaultScope

    from iabev_plugin.apis.demo import set_data_root
    from iabev_plugin.utils.config import load_config
    from iabev_plugin.deploy.onnx_export import load_model
    from iabev_plugin.registry import DATASETS, MODELS
    if name == NUS_DCN:
        # data_root: the rendered 1600x900 world
        model, dataset = export_dcn_parity.build('BEVDepth', Path(data_root))
        if checkpoint:
            model = load_model(load_config(str(REPO / CONFIGS[name]), {
                'model.img_backbone.init_cfg': None}), checkpoint)
        return (model, pseudo_collate([dataset[0]]),
                pseudo_collate([dataset[0], dataset[1]]))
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


def export(model, example, onnx_path, folder):
    """The model's ONNX file (exported into ``folder`` unless given) and
    the export seconds (None when reused)."""
    from iabev_plugin.deploy import ExportableDetector
    from iabev_plugin.deploy.inputs import graph_inputs
    from iabev_plugin.deploy.onnx_export import export_onnx
    if onnx_path is not None:
        return onnx_path, None
    wrapper = ExportableDetector(model).eval()
    onnx_path = os.path.join(folder, 'model.onnx')
    inputs, _ = graph_inputs(model, copy.deepcopy(example),
                             wrapper.input_names())
    t0 = time.perf_counter()
    export_onnx(wrapper, inputs, onnx_path)
    return onnx_path, time.perf_counter() - t0


def measure(name, model, batch, onnx_path, threads, repeats):
    """The three rows at ``threads`` threads (torch and onnxruntime)."""
    from iabev_plugin.deploy import ExportableDetector
    from iabev_plugin.deploy.inputs import graph_inputs, postprocess
    from iabev_plugin.deploy.onnx_export import OrtModel
    torch.set_num_threads(threads)
    wrapper = ExportableDetector(model).eval()
    names = wrapper.input_names()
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
    imgs = batch['inputs']['imgs'][0]
    return dict(model=name, config=CONFIGS[name], threads=threads,
                repeats=repeats, imgs=list(imgs.shape),
                ms={k: statistics.median(v) * 1e3 for k, v in times.items()},
                min_ms={k: min(v) * 1e3 for k, v in times.items()},
                foreign_cores=statistics.mean(loads), same_boxes=same)


def print_table(rows, threads):
    print(f'\nOne inference (batch 1), {threads} thread(s), median of '
          f'interleaved rounds after 2 warm-up rounds\n')
    print('| model | input (F, N, 3, H, W) | eager ms | onnxruntime ms | '
          'onnxruntime + pre/post ms | eager / (onnxruntime + pre/post) | '
          'foreign load (cores) |')
    print('|---|---|---:|---:|---:|---:|---:|')
    for r in rows:
        ms = r['ms']
        print(f"| {r['model']} | {'x'.join(map(str, r['imgs']))} | "
              f"{ms['eager']:.1f} | {ms['onnxruntime']:.1f} | "
              f"{ms['onnxruntime + pre/post']:.1f} | "
              f"{ms['eager'] / ms['onnxruntime + pre/post']:.2f}x | "
              f"{r['foreign_cores']:.2f} |")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--data-root', default='data/synthetic_demo')
    p.add_argument('--models', nargs='+', default=list(CONFIGS),
                   choices=list(CONFIGS))
    p.add_argument('--nus-world', help=f'1600x900 world with infos for '
                   f'{NUS_DCN!r} (default: render one into a temporary '
                   'folder)')
    p.add_argument('--threads', type=int, nargs='+', default=[1, 2])
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--repeats-nus', type=int, default=5)
    p.add_argument('--checkpoint', action='append', metavar='NAME=PATH')
    p.add_argument('--onnx', action='append', metavar='NAME=PATH')
    p.add_argument('--wait-quiet', type=float, default=30.0,
                   help='seconds to wait for other processes to go quiet')
    p.add_argument('--output', default=str(
        REPO / 'benchmarks/results/export_latency.json'))
    args = p.parse_args()
    checkpoints = _pairs(args.checkpoint, '--checkpoint')
    onnx_paths = _pairs(args.onnx, '--onnx')
    demo = [m for m in args.models if m != NUS_DCN]
    if demo and not os.path.isfile(os.path.join(args.data_root,
                                                'nuscenes_infos_val.pkl')):
        print(f'{args.data_root}/nuscenes_infos_val.pkl not found: run '
              '`make demo` (or iabev make-synthetic + create-data) first',
              file=sys.stderr)
        return 2
    import onnxruntime
    tmp = tempfile.TemporaryDirectory()
    nus_world = args.nus_world
    if NUS_DCN in args.models and nus_world is None:
        t0 = time.perf_counter()
        nus_world = str(export_dcn_parity.render_world(
            Path(tmp.name) / 'nus_world'))
        print(f'rendered the 1600x900 world in {time.perf_counter() - t0:.0f}'
              ' s', flush=True)
    torch.set_num_threads(max(args.threads))
    before = wait_for_quiet(args.wait_quiet)
    rows = []
    exports = {}
    record = dict(benchmark='export_latency', threads=args.threads,
                  repeats=args.repeats, repeats_nus=args.repeats_nus,
                  models=args.models, torch=torch.__version__,
                  onnxruntime=onnxruntime.__version__,
                  python=platform.python_version(),
                  machine=platform.machine(), cpu=_cpu_name(),
                  cpu_count=os.cpu_count(),
                  foreign_cores_before=before, rows=rows, complete=False)

    def write():
        # after every row: a long run cut short keeps what it measured
        with atomic_write(args.output) as f:
            json.dump(record, f, indent=2)
            f.write('\n')

    for name in args.models:
        model, batch, example = build(
            name, nus_world if name == NUS_DCN else args.data_root,
            checkpoints.get(name))
        folder = os.path.join(tmp.name, f'export{len(exports)}')
        os.makedirs(folder)
        path, export_s = export(model, example, onnx_paths.get(name), folder)
        exports[name] = dict(onnx=onnx_paths.get(name), export_s=export_s,
                             checkpoint=checkpoints.get(name))
        for threads in args.threads:
            r = measure(name, model, batch, path, threads,
                        args.repeats_nus if name == NUS_DCN else args.repeats)
            r.update(exports[name])
            rows.append(r)
            print(f"  {name:22s} {threads} thr " + '  '.join(
                f"{k} {v:7.1f} ms" for k, v in r['ms'].items())
                + f"  (foreign load {r['foreign_cores']:.2f} cores)",
                flush=True)
            write()
        del model
    for threads in args.threads:
        print_table([r for r in rows if r['threads'] == threads], threads)
    record['complete'] = True
    write()
    print(f'\nwrote {args.output}')
    tmp.cleanup()
    return 0


def _cpu_name() -> str:
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


if __name__ == '__main__':
    sys.exit(main())
