"""onnxruntime parity of the R50 nuScenes configs, whose DepthNet has the
deformable conv (``use_dcn=True``), at their real shapes.

``tests/deploy/test_export_dcn.py`` checks the DCN export on tiny models;
this script exports the real configs (ResNet-50, 2 key frames x 6 cameras at
256x704, 128x128 BEV) and compares onnxruntime with PyTorch eager
``predict`` on every head output (max abs and max rel = max |ort - eager| /
max |eager|, as ``iabev export``'s parity.json) and on the decoded top-K
candidates.

Inputs: a synthetic world rendered at nuScenes' 1600x900 (the config's own
test pipeline resizes by 0.44 and crops to 256x704, exactly as on
nuScenes), 1 val scene of 3 key frames; the first two samples are the
export example (batch 2: the batch is dynamic), the parity runs on every
val sample at batch 1.  Weights are random (no checkpoint of these configs
exists here; ``init_cfg=None`` instead of the ImageNet file), with the
DCN's ``conv_offset`` given random weights so that the offsets are a few
pixels, fractional (it is zero-initialised, which would make the DCN a plain
conv; the record has their statistics) and,
for IA-BEV, the SPM decoders' zero-initialised last convs too.

    .venv/bin/python benchmarks/export_dcn_parity.py        # ~10 min on 2 cores
        [--models BEVDepth IA-BEV] [--world DIR (a rendered 1600x900 world
        with infos; default: render one into a temporary folder)]
        [--threads 2] [--output benchmarks/results/export_dcn_parity.json]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from iabev_plugin.utils.io import atomic_write  # noqa: E402

CONFIGS = {
    'BEVDepth': 'configs/bevdepth/bevdepth_r50_2key_256x704_nus.py',
    'IA-BEV': 'configs/iabev/iabev_r50_2key_256x704_nus.py',
}
# nuScenes' camera images (H, W); the config resizes them to 256x704
NUSCENES_IMAGE_SIZE = (900, 1600)
WORLD = dict(num_scenes=2, num_val_scenes=1, samples_per_scene=3,
             num_cams=6, image_size=NUSCENES_IMAGE_SIZE, seed=0,
             version='v1.0-trainval', lidar_azimuth_bins=360)
# DCN offsets: conv_offset weights / bias scales (offsets of a few pixels)
OFFSET_WEIGHT_STD = 0.02
OFFSET_BIAS_STD = 0.7
# SPM decoders' last conv (zero-initialised) scale, as tests/deploy
DECODER_STD = 0.3


def render_world(out_dir: Path) -> Path:
    """A small synthetic nuScenes world at 1600x900 with its info files."""
    from iabev_plugin.datasets.converters import create_nuscenes_infos
    from iabev_plugin.datasets.synthetic import make_synthetic_world
    root = make_synthetic_world(out_dir, progress=False, num_workers=1,
                                **WORLD)
    create_nuscenes_infos(root, WORLD['version'], root, progress=False)
    return root


def build(name: str, world: Path):
    """The config's model (random weights, see the module docstring) and
    its test dataset on ``world``."""
    from mmengine.registry import DefaultScope

    from iabev_plugin.apis.demo import set_data_root
    from iabev_plugin.ops.deform_conv import DeformConv2dPack
    from iabev_plugin.registry import DATASETS, MODELS
    from iabev_plugin.utils.config import load_config
    cfg = load_config(str(REPO / CONFIGS[name]),
                      {'model.img_backbone.init_cfg': None})
    set_data_root(cfg, cfg.get('data_root', 'data/nuscenes/'), str(world))
    with DefaultScope.overwrite_default_scope('iabev'):
        dataset = DATASETS.build(copy.deepcopy(cfg.test_dataloader.dataset))
        torch.manual_seed(0)
        model = MODELS.build(copy.deepcopy(cfg.model))
        model.init_weights()
    gen = torch.Generator().manual_seed(1)
    dcns = [m for m in model.modules() if isinstance(m, DeformConv2dPack)]
    if not dcns:
        raise ValueError(f'{CONFIGS[name]}: no deformable conv in the model')
    with torch.no_grad():
        for dcn in dcns:
            w, b = dcn.conv_offset.weight, dcn.conv_offset.bias
            w.copy_(torch.randn(w.shape, generator=gen) * OFFSET_WEIGHT_STD)
            b.copy_(torch.randn(b.shape, generator=gen) * OFFSET_BIAS_STD)
        for dec in getattr(model.depth_net, 'decoders', None) or []:
            w = dec.last_conv.weight
            w.copy_(torch.randn(w.shape, generator=gen) * DECODER_STD)
    return model.eval(), dataset


def offsets_summary(model, batch) -> dict:
    """|offset| statistics of the DCN on one batch (pixels of the depth
    grid), to show the offsets are not the zero-initialised ones."""
    from iabev_plugin.ops.deform_conv import DeformConv2dPack
    dcn = next(m for m in model.modules() if isinstance(m, DeformConv2dPack))
    seen = []
    hook = dcn.conv_offset.register_forward_hook(
        lambda mod, args, out: seen.append(out.detach().abs()))
    try:
        data = model.data_preprocessor(copy.deepcopy(batch), False)
        with torch.no_grad():
            model(**data, mode='predict')
    finally:
        hook.remove()
    off = torch.cat([s.flatten() for s in seen])
    return dict(mean_abs_px=float(off.mean()), max_abs_px=float(off.max()),
                fraction_fractional=float(((off - off.round()).abs()
                                           > 1e-3).float().mean()))


def run(name: str, world: Path, threads: int, keep_onnx: str = None) -> dict:
    from mmengine.dataset import pseudo_collate

    from iabev_plugin.deploy import ExportableDetector
    from iabev_plugin.deploy.graph import DET_OUTPUTS
    from iabev_plugin.deploy.inputs import graph_inputs
    from iabev_plugin.deploy.onnx_export import (PARITY_TARGETS, OrtModel,
                                                 compare_decoded,
                                                 compare_outputs, export_onnx)
    model, dataset = build(name, world)
    wrapper = ExportableDetector(model).eval()
    names = wrapper.input_names()
    example, _ = graph_inputs(model, pseudo_collate([dataset[0], dataset[1]]),
                              names)
    shapes = {n: list(example[n].shape) for n in names}
    tmp = tempfile.TemporaryDirectory()
    path = keep_onnx or os.path.join(tmp.name, 'model.onnx')
    t0 = time.perf_counter()
    export_onnx(wrapper, example, path)
    export_s = time.perf_counter() - t0
    import onnx
    ops = sorted({n.op_type for n in onnx.load(path).graph.node})
    session = OrtModel(path, threads)
    raw = [n for n in wrapper.output_names() if n not in DET_OUTPUTS]
    per_output, decoded, per_sample = {}, [], []
    for i in range(len(dataset)):
        batch = pseudo_collate([dataset[i]])
        inputs, data = graph_inputs(model, copy.deepcopy(batch), names)
        ort_out = session(inputs)
        captured = []
        hook = model.bbox_head.register_forward_hook(
            lambda mod, args, out: captured.append(out))
        try:
            with torch.no_grad():
                model(**data, mode='predict')
        finally:
            hook.remove()
        preds = captured[0]
        eager = {f'task{t}_{n}': preds[t][n]
                 for t, maps in enumerate(wrapper.task_maps) for n in maps}
        with torch.no_grad():
            eager.update(zip(DET_OUTPUTS, wrapper.decode_topk(preds)))
        stats = compare_outputs(ort_out, eager, raw)
        for out_name, s in stats.items():
            agg = per_output.setdefault(out_name, dict(
                max_abs=0.0, max_rel=0.0, max_eager=0.0))
            for key in agg:
                agg[key] = max(agg[key], s[key])
        decoded.append(compare_decoded(ort_out, eager, wrapper.task_topk))
        per_sample.append(dict(
            token=dataset[i]['data_samples'].metainfo.get('token'),
            head_max_abs=max(s['max_abs'] for s in stats.values()),
            head_max_rel=max(s['max_rel'] for s in stats.values())))
        print(f'  {name} sample {i}: head max abs '
              f"{per_sample[-1]['head_max_abs']:.2e}, max rel "
              f"{per_sample[-1]['head_max_rel']:.2e}", flush=True)
    offsets = offsets_summary(model, pseudo_collate([dataset[0]]))
    tmp.cleanup()
    head_max_abs = max(v['max_abs'] for v in per_output.values())
    head_max_rel = max(v['max_rel'] for v in per_output.values())
    return dict(
        model=name, config=CONFIGS[name], input_shapes=shapes,
        export_s=export_s, onnx_ops=ops, samples=len(dataset),
        dcn_offsets=offsets, outputs=per_output, per_sample=per_sample,
        head_max_abs=head_max_abs, head_max_rel=head_max_rel,
        decoded=dict(
            matched_fraction=min(d['matched_fraction'] for d in decoded),
            boxes_max_abs=max(d['boxes_max_abs'] for d in decoded),
            scores_max_abs=max(d['scores_max_abs'] for d in decoded),
            labels_mismatch=sum(d['labels_mismatch'] for d in decoded),
            valid_mismatch=sum(d['valid_mismatch'] for d in decoded)),
        target_head_max_abs=PARITY_TARGETS['head_max_abs'],
        passed=bool(head_max_abs <= PARITY_TARGETS['head_max_abs']))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--models', nargs='+', default=list(CONFIGS),
                   choices=list(CONFIGS))
    p.add_argument('--world', help='rendered world with info files '
                   '(default: render one into a temporary folder)')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--output', default=str(
        REPO / 'benchmarks/results/export_dcn_parity.json'))
    args = p.parse_args()
    import onnxruntime
    torch.set_num_threads(args.threads)
    tmp = None
    if args.world:
        world = Path(args.world)
        if not (world / 'nuscenes_infos_val.pkl').is_file():
            print(f'--world {world}: no nuscenes_infos_val.pkl (render it with '
                  'iabev make-synthetic --image-size 900 1600 + iabev '
                  'create-data nuscenes, or leave --world out)',
                  file=sys.stderr)
            return 2
    else:
        tmp = tempfile.TemporaryDirectory()
        t0 = time.perf_counter()
        world = render_world(Path(tmp.name) / 'world')
        print(f'rendered the world in {time.perf_counter() - t0:.0f} s',
              flush=True)
    rows = []
    record = dict(benchmark='export_dcn_parity', threads=args.threads,
                  world=dict(WORLD, image_size=list(WORLD['image_size'])),
                  torch=torch.__version__,
                  onnxruntime=onnxruntime.__version__,
                  python=platform.python_version(),
                  machine=platform.machine(), rows=rows, complete=False)
    for name in args.models:
        rows.append(run(name, world, args.threads))
        # after every model: a long run cut short keeps what it measured
        with atomic_write(args.output) as f:
            json.dump(record, f, indent=2)
            f.write('\n')
    print('\n| model | input | head max abs | head max rel | decoded matched '
          '| boxes max abs | scores max abs | passed (<= 1e-3) |')
    print('|---|---|---:|---:|---:|---:|---:|---|')
    for r in rows:
        imgs = 'x'.join(str(s) for s in r['input_shapes']['imgs'][1:])
        d = r['decoded']
        print(f"| {r['model']} | imgs (B, {imgs}) | {r['head_max_abs']:.2e} "
              f"| {r['head_max_rel']:.2e} | {d['matched_fraction']:.3f} | "
              f"{d['boxes_max_abs']:.2e} | {d['scores_max_abs']:.2e} | "
              f"{r['passed']} |")
    record['complete'] = True
    with atomic_write(args.output) as f:
        json.dump(record, f, indent=2)
        f.write('\n')
    print(f'\nwrote {args.output}')
    if tmp is not None:
        tmp.cleanup()
    return 0 if all(r['passed'] for r in rows) else 1


if __name__ == '__main__':
    sys.exit(main())
