"""``iabev export``: ONNX export of a trained BEVDepth / IA-BEV and its
onnxruntime parity against PyTorch eager.

:func:`export_model` (the command) builds the model of a config, loads a
checkpoint strictly, exports :class:`~.graph.ExportableDetector` with
``torch.onnx.export(dynamo=True)`` (dynamic batch and number of objects),
then runs onnxruntime and the eager ``predict`` on the first K samples of the
config's test split and writes::

    DIR/model.onnx    the inference graph (spec in its metadata, key
                      'iabev.spec': inputs, outputs, task sizes, config)
    DIR/parity.json   per-output max abs / rel difference, the decoded
                      candidates' agreement, mAP / NDS of both on the K
                      samples, and the targets

Everything is written into a temporary sibling folder that is renamed to
``DIR`` at the end; bad input (config, checkpoint, a model the export does
not cover) is refused before anything is created.
"""
from __future__ import annotations

import copy
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from .graph import DET_OUTPUTS, ExportableDetector
from .inputs import graph_inputs, postprocess

__all__ = ['export_model', 'export_onnx', 'OrtModel', 'load_model',
           'compare_outputs', 'compare_decoded', 'OUTPUT_FILES', 'PARITY_TARGETS',
           'DEFAULT_OPSET', 'MIN_OPSET']

MODEL_FILE = 'model.onnx'
PARITY_FILE = 'parity.json'
OUTPUT_FILES = (MODEL_FILE, PARITY_FILE)
# ScatterElements(reduction='add') of the BEV pooling needs opset 16; the
# dynamo exporter's op library targets 18.
DEFAULT_OPSET = 18
MIN_OPSET = 18
PARITY_TARGETS = dict(head_max_abs=1e-3, map_abs=1e-3)
SPEC_KEY = 'iabev.spec'
MAX_BATCH = 1024
MAX_OBJECTS = 1 << 20
# Unreferenced objects appended to the export example, so that the number of
# objects is >= 2 there (torch.export specialises dimensions of size 0 / 1).
_EXAMPLE_PAD_OBJECTS = 2

# What runs outside the graph, and why (also in parity.json).
OUTSIDE_GRAPH = {
    'InstanceParser': (
        'pre-processing: the 2D instance masks are turned into the '
        'per-cell object map (object_map, object_labels, object_boxes) by '
        'the model\'s own parser (iabev_plugin.deploy.inputs.'
        'instance_inputs); the graph rebuilds its ObjectPixels exactly'),
    'circle NMS, inv(bda)': (
        'post-processing (iabev_plugin.deploy.inputs.postprocess): '
        'ops.nms.greedy_keep iterates to a fixed point with a data-'
        'dependent stop (torch.equal + break), which torch.export cannot '
        'trace; the graph gives the top-K candidates per task with '
        'det_valid, the same NMS then runs on them'),
}


def _require_deploy():
    try:
        import onnx
        import onnxruntime
    except ImportError as err:
        raise ValueError(
            f'iabev export needs onnx and onnxruntime (the [deploy] extra: '
            f'pip install -e ".[deploy]"); import failed: {err}') from err
    return onnx, onnxruntime


# ------------------------------------------------------------------ model --
def load_model(cfg, checkpoint: str) -> torch.nn.Module:
    """Build ``cfg.model`` and load ``checkpoint`` strictly (eval mode).

    Raises:
        FileNotFoundError: no checkpoint file.
        ValueError: not a checkpoint, or its state dict does not fit the
            model (missing / unexpected keys, shape mismatches: named).
    """
    from mmengine.registry import DefaultScope

    from iabev_plugin.engine import safe_torch_load
    from iabev_plugin.registry import MODELS
    if not os.path.isfile(checkpoint):
        raise FileNotFoundError(f'checkpoint {checkpoint!r} does not exist')
    if 'model' not in cfg:
        raise KeyError(f'config {cfg.filename!r} has no model')
    with DefaultScope.overwrite_default_scope('iabev'):
        model = MODELS.build(copy.deepcopy(cfg.model))
    try:
        state = safe_torch_load(checkpoint, map_location='cpu')
    except Exception as err:  # noqa: BLE001 (pickle / zip errors vary)
        raise ValueError(f'checkpoint {checkpoint!r} could not be read as a '
                         f'torch checkpoint: {err}') from err
    state_dict = state.get('state_dict', state) if isinstance(state, dict) \
        else None
    if not isinstance(state_dict, dict) or not all(
            isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise ValueError(f'checkpoint {checkpoint!r}: expected a state dict '
                         f"(or a dict with 'state_dict') of tensors")
    # NaN weights export to a NaN graph whose parity with torch "holds"
    from iabev_plugin.utils.validation import check_finite_state_dict
    check_finite_state_dict(state_dict, f'checkpoint {checkpoint}')
    own = model.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    shapes = [f'{k}: checkpoint {tuple(state_dict[k].shape)}, model '
              f'{tuple(own[k].shape)}' for k in sorted(set(own) & set(state_dict))
              if tuple(own[k].shape) != tuple(state_dict[k].shape)]
    if missing or unexpected or shapes:
        def some(items):
            return ', '.join(items[:5]) + (f' (+{len(items) - 5} more)'
                                           if len(items) > 5 else '')
        parts = []
        if missing:
            parts.append(f'{len(missing)} missing keys: {some(missing)}')
        if unexpected:
            parts.append(f'{len(unexpected)} unexpected keys: '
                         f'{some(unexpected)}')
        if shapes:
            parts.append(f'{len(shapes)} shape mismatches: {some(shapes)}')
        raise ValueError(f'checkpoint {checkpoint!r} does not match the '
                         f'model of config {cfg.filename!r} '
                         f'({type(model).__name__}): ' + '; '.join(parts))
    model.load_state_dict(state_dict, strict=True)
    return model.eval()


# ----------------------------------------------------------------- export --
def _dynamic_shapes(input_names: Sequence[str]) -> Dict[str, Dict[int, Any]]:
    from torch.export import Dim
    batch = Dim('batch', min=1, max=MAX_BATCH)
    objects = Dim('num_objects', min=0, max=MAX_OBJECTS)
    return {name: ({0: objects} if name in ('object_labels', 'object_boxes')
                   else {0: batch}) for name in input_names}


def _pad_example(inputs: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    inputs = dict(inputs)
    if 'object_labels' in inputs:
        k = _EXAMPLE_PAD_OBJECTS
        inputs['object_labels'] = torch.cat([
            inputs['object_labels'],
            torch.zeros(k, dtype=inputs['object_labels'].dtype)])
        inputs['object_boxes'] = torch.cat([
            inputs['object_boxes'],
            torch.tensor([[0.0, 0.0, 16.0, 16.0]] * k)])
    return inputs


def export_onnx(wrapper: ExportableDetector,
                example: Dict[str, torch.Tensor], path: str,
                opset: int = DEFAULT_OPSET,
                metadata: Optional[dict] = None,
                optimize: bool = True) -> None:
    """``torch.onnx.export(dynamo=True)`` of ``wrapper`` on ``example``
    (batch >= 2) with a dynamic batch and number of objects, checked with
    ``onnx.checker``; ``metadata`` goes into the model's metadata_props
    under ``'iabev.spec'`` (JSON)."""
    onnx, _ = _require_deploy()
    if opset < MIN_OPSET:
        raise ValueError(f'--opset {opset}: the export needs opset >= '
                         f'{MIN_OPSET}')
    names = wrapper.input_names()
    if example['imgs'].shape[0] < 2:
        raise ValueError('export_onnx: the example batch must have >= 2 '
                         'samples (a size-1 dimension would be specialised)')
    example = _pad_example(example)
    with torch.no_grad():
        torch.onnx.export(
            wrapper, (), path, kwargs={n: example[n] for n in names},
            input_names=names, output_names=wrapper.output_names(),
            opset_version=opset, dynamo=True,
            dynamic_shapes=_dynamic_shapes(names), external_data=False,
            optimize=optimize, verbose=False)
    proto = onnx.load(path)
    onnx.checker.check_model(proto)
    if metadata is not None:
        entry = proto.metadata_props.add()
        entry.key = SPEC_KEY
        entry.value = json.dumps(metadata, sort_keys=True)
        onnx.save(proto, path)


class OrtModel:
    """An onnxruntime CPU session of an exported model.

    Args:
        path: the ``.onnx`` file.
        threads: intra-op threads (default: torch's).
    """

    def __init__(self, path: str, threads: Optional[int] = None) -> None:
        _, ort = _require_deploy()
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads or torch.get_num_threads())
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(
            str(path), options, providers=['CPUExecutionProvider'])
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        meta = self.session.get_modelmeta().custom_metadata_map
        # the export's spec (inputs, outputs, task_topk, ...), {} if absent
        self.spec = json.loads(meta[SPEC_KEY]) if SPEC_KEY in meta else {}

    def __call__(self, inputs: Dict[str, Any]) -> Dict[str, np.ndarray]:
        missing = [n for n in self.input_names if n not in inputs]
        if missing:
            raise KeyError(f'OrtModel: inputs {missing} are missing')
        feed = {n: np.ascontiguousarray(
            inputs[n].numpy() if isinstance(inputs[n], torch.Tensor)
            else inputs[n]) for n in self.input_names}
        return dict(zip(self.output_names, self.session.run(None, feed)))


# ----------------------------------------------------------------- parity --
def compare_outputs(ort: Dict[str, np.ndarray],
                    eager: Dict[str, torch.Tensor],
                    names: Sequence[str]) -> Dict[str, dict]:
    """Per output: ``max_abs`` = max |ort - eager|, ``max_rel`` = max_abs /
    max |eager| (relative to the output's range, as the benchmarks define
    it), ``max_eager``."""
    out = {}
    for name in names:
        a = np.asarray(ort[name], np.float64)
        b = eager[name].detach().double().numpy()
        if a.shape != b.shape:
            raise ValueError(f'output {name}: onnxruntime shape {a.shape}, '
                             f'eager {b.shape}')
        diff = float(np.abs(a - b).max()) if a.size else 0.0
        scale = float(np.abs(b).max()) if b.size else 0.0
        out[name] = dict(max_abs=diff, max_rel=diff / scale if scale else diff,
                         max_eager=scale)
    return out


def compare_decoded(ort: Dict[str, np.ndarray],
                    eager: Dict[str, torch.Tensor],
                    task_topk: Sequence[int]) -> dict:
    """The decoded candidates of both, matched by (sample, task,
    det_index): near-equal scores may swap ranks, so rows are compared by
    identity, not by position.

    Returns:
        ``matched_fraction`` (of eager's candidates found in onnxruntime's;
        the rest are ties at the top-K boundary), ``boxes_max_abs``,
        ``scores_max_abs`` over the matched ones, and the counts of matched
        candidates whose ``det_labels`` / ``det_valid`` differ.
    """
    task = np.repeat(np.arange(len(task_topk), dtype=np.int64), task_topk)
    matched = total = 0
    stats = dict(boxes_max_abs=0.0, scores_max_abs=0.0, labels_mismatch=0,
                 valid_mismatch=0)
    for b in range(eager['det_index'].shape[0]):
        e_key = eager['det_index'][b].numpy() + (task << 40)
        o_key = np.asarray(ort['det_index'][b]).astype(np.int64) + (task << 40)
        common, e_pos, o_pos = np.intersect1d(e_key, o_key,
                                              return_indices=True)
        total += len(e_key)
        matched += len(common)
        for name, key in (('det_boxes', 'boxes_max_abs'),
                          ('det_scores', 'scores_max_abs')):
            e = eager[name][b].double().numpy()[e_pos]
            o = np.asarray(ort[name][b], np.float64)[o_pos]
            if e.size:
                stats[key] = max(stats[key], float(np.abs(e - o).max()))
        for name, key in (('det_labels', 'labels_mismatch'),
                          ('det_valid', 'valid_mismatch')):
            stats[key] += int((eager[name][b].numpy()[e_pos]
                               != np.asarray(ort[name][b])[o_pos]).sum())
    stats['matched_fraction'] = matched / total if total else 1.0
    return stats


def _metric_cfgs(cfg) -> List[dict]:
    evaluators = cfg.get('test_evaluator')
    if evaluators is None:
        raise KeyError(f'config {cfg.filename!r} has no test_evaluator '
                       f'(the parity scores mAP / NDS with its '
                       f'NuScenesDetectionMetric)')
    if isinstance(evaluators, dict):
        evaluators = [evaluators]
    found = [dict(e) for e in evaluators
             if str(e.get('type', '')).split('.')[-1]
             == 'NuScenesDetectionMetric']
    if not found:
        raise KeyError(f'config {cfg.filename!r}: test_evaluator has no '
                       f'NuScenesDetectionMetric')
    return found[:1]


def _score(metric_cfg: dict, dataset, samples: List) -> Dict[str, float]:
    from mmengine.registry import DefaultScope

    from iabev_plugin.registry import METRICS
    with DefaultScope.overwrite_default_scope('iabev'):
        metric = METRICS.build(copy.deepcopy(metric_cfg))
    metric.dataset_meta = dataset.metainfo
    metric.process(None, [s.to_dict() for s in samples])
    flat = metric.compute_metrics(metric.results)
    return {k.split('/')[-1]: float(v) for k, v in flat.items()
            if isinstance(v, (int, float))}


def run_parity(model, wrapper: ExportableDetector, ort_model: OrtModel,
               dataset, num_samples: int, metric_cfg: dict) -> dict:
    """onnxruntime vs eager ``predict`` on the first ``num_samples`` samples
    of ``dataset`` (one sample per run, batch 1)."""
    from mmengine.dataset import pseudo_collate
    if not wrapper.decode:
        raise ValueError('run_parity needs the decoded outputs '
                         '(ExportableDetector(decode=True))')
    raw_names = [n for n in wrapper.output_names() if n not in DET_OUTPUTS]
    names = wrapper.input_names()
    per_output: Dict[str, dict] = {}
    decoded: Dict[str, Any] = {}
    eager_samples, ort_samples, tokens = [], [], []
    times = dict(onnxruntime=[], eager=[])
    for i in range(num_samples):
        batch = pseudo_collate([dataset[i]])
        inputs, data = graph_inputs(model, copy.deepcopy(batch), names)
        t0 = time.perf_counter()
        ort_out = ort_model(inputs)
        times['onnxruntime'].append(time.perf_counter() - t0)
        captured: List = []
        hook = model.bbox_head.register_forward_hook(
            lambda mod, args, out: captured.append(out))
        try:
            t0 = time.perf_counter()
            with torch.no_grad():
                samples = model(**data, mode='predict')
            times['eager'].append(time.perf_counter() - t0)
        finally:
            hook.remove()
        preds = captured[0]
        eager_out = {f'task{t}_{n}': preds[t][n]
                     for t, maps in enumerate(wrapper.task_maps)
                     for n in maps}
        with torch.no_grad():
            eager_out.update(zip(DET_OUTPUTS, wrapper.decode_topk(preds)))
        for name, stats in compare_outputs(ort_out, eager_out,
                                           raw_names).items():
            agg = per_output.setdefault(name, dict(max_abs=0.0, max_rel=0.0,
                                                   max_eager=0.0))
            for key in agg:
                agg[key] = max(agg[key], stats[key])
        dec = compare_decoded(ort_out, eager_out, wrapper.task_topk)
        for key, value in dec.items():
            if key == 'matched_fraction':
                decoded.setdefault(key, []).append(value)
            elif key.endswith('mismatch'):
                decoded[key] = decoded.get(key, 0) + value
            else:
                decoded[key] = max(decoded.get(key, 0.0), value)
        ort_pred = postprocess(ort_out, model.bbox_head, inputs['bda'],
                               wrapper.task_topk)
        for sample, pred in zip(samples, ort_pred):
            tokens.append(sample.metainfo['token'])
            eager_samples.append(sample)
            twin = sample.clone()
            twin.pred_instances_3d = pred
            ort_samples.append(twin)
    if 'matched_fraction' in decoded:
        decoded['matched_fraction'] = float(np.mean(
            decoded['matched_fraction']))
    metrics = dict(eager=_score(metric_cfg, dataset, eager_samples),
                   onnxruntime=_score(metric_cfg, dataset, ort_samples))
    keep = ('mAP', 'NDS', 'mATE', 'mASE', 'mAOE', 'mAVE', 'mAAE')
    metrics = {k: {m: v[m] for m in keep if m in v} for k, v in
               metrics.items()}
    metrics['mAP_abs_diff'] = abs(metrics['eager']['mAP']
                                  - metrics['onnxruntime']['mAP'])
    metrics['NDS_abs_diff'] = abs(metrics['eager']['NDS']
                                  - metrics['onnxruntime']['NDS'])
    head_max_abs = max(v['max_abs'] for v in per_output.values())
    passed = bool(head_max_abs <= PARITY_TARGETS['head_max_abs']
                  and metrics['mAP_abs_diff'] <= PARITY_TARGETS['map_abs'])
    return dict(
        samples=num_samples, sample_tokens=tokens, outputs=per_output,
        head_max_abs=head_max_abs, decoded=decoded, metrics=metrics,
        targets=dict(PARITY_TARGETS), passed=passed,
        seconds_per_sample={k: float(np.median(v)) for k, v in times.items()})


# ------------------------------------------------------------- the command --
def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f'--out {str(out)!r} exists and is not a folder')
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir()
                         if p.name not in OUTPUT_FILES)
        if foreign:
            raise ValueError(
                f'--out {str(out)!r} holds files that are not an export '
                f'({", ".join(foreign[:5])}); pick an empty or new folder')


def _replace_dir(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``; an existing ``out`` (a previous export) is
    moved aside first and removed after the rename."""
    from iabev_plugin.utils.signals import deferred_signals
    old = None
    try:
        # an interrupt between the renames would leave neither export: it
        # is raised after both
        with deferred_signals():
            if out.exists():
                old = Path(tempfile.mkdtemp(prefix=f'.{out.name}.old-',
                                            dir=out.parent))
                os.rmdir(old)
                os.replace(out, old)
            os.replace(tmp, out)
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def export_model(config: str, checkpoint: str, out_dir: str,
                 opset: int = DEFAULT_OPSET, samples: int = 8,
                 cfg_options: Optional[dict] = None,
                 threads: Optional[int] = None) -> dict:
    """Export ``config`` + ``checkpoint`` to ``out_dir/model.onnx`` and write
    ``out_dir/parity.json`` (module docstring); returns the parity record.

    Raises:
        FileNotFoundError / ValueError / KeyError on bad input, before any
        file or folder is created.
    """
    from mmengine.registry import DefaultScope

    from iabev_plugin.utils.config import load_config
    from iabev_plugin.registry import DATASETS
    _require_deploy()
    import onnx
    import onnxruntime
    if samples < 1:
        raise ValueError(f'--samples: expected >= 1, got {samples}')
    if opset < MIN_OPSET:
        raise ValueError(f'--opset {opset}: the export needs opset >= '
                         f'{MIN_OPSET}')
    out = Path(out_dir)
    _check_out_dir(out)
    cfg = load_config(config, cfg_options)
    if not os.path.isfile(checkpoint):
        raise FileNotFoundError(f'checkpoint {checkpoint!r} does not exist')
    model = load_model(cfg, checkpoint)
    wrapper = ExportableDetector(model).eval()
    metric_cfg = _metric_cfgs(cfg)[0]
    if 'test_dataloader' not in cfg or 'dataset' not in cfg.test_dataloader:
        raise KeyError(f'config {config!r} has no test_dataloader.dataset '
                       f'(the parity samples)')
    with DefaultScope.overwrite_default_scope('iabev'):
        dataset = DATASETS.build(copy.deepcopy(cfg.test_dataloader.dataset))
    if len(dataset) == 0:
        raise ValueError(f'config {config!r}: the test dataset is empty')
    num_samples = min(samples, len(dataset))

    from mmengine.dataset import pseudo_collate
    picks = [0, 1] if len(dataset) > 1 else [0, 0]
    example, _ = graph_inputs(model, pseudo_collate([dataset[i]
                                                     for i in picks]),
                              wrapper.input_names())
    spec = dict(
        format='iabev-onnx', version=1, model=type(model).__name__,
        config=str(config), checkpoint=str(checkpoint), opset=opset,
        inputs={n: dict(shape=['B' if d == 0 else int(s) for d, s in
                               enumerate(example[n].shape)]
                        if n not in ('object_labels', 'object_boxes') else
                        ['O'] + [int(s) for s in example[n].shape[1:]],
                        dtype=str(example[n].dtype).replace('torch.', ''))
                for n in wrapper.input_names()},
        input_names=wrapper.input_names(),
        outputs=wrapper.output_names(), task_topk=wrapper.task_topk,
        task_maps=[list(m) for m in wrapper.task_maps],
        outside_graph=OUTSIDE_GRAPH)

    # through a link to a previous export: replace the folder it points to
    # (moving the link aside would leave it behind); the umask's mode, not
    # mkdtemp's 0700
    from iabev_plugin.utils.io import make_temporary_dir
    out = Path(os.path.realpath(out))
    tmp = make_temporary_dir(out.parent, prefix=f'.{out.name}.tmp-')
    try:
        model_path = tmp / MODEL_FILE
        t0 = time.perf_counter()
        export_onnx(wrapper, example, str(model_path), opset, spec)
        export_seconds = time.perf_counter() - t0
        ort_model = OrtModel(str(model_path), threads)
        record = run_parity(model, wrapper, ort_model, dataset, num_samples,
                            metric_cfg)
        record = dict(
            model=type(model).__name__, config=str(config),
            checkpoint=str(checkpoint), opset=opset,
            versions=dict(torch=torch.__version__, onnx=onnx.__version__,
                          onnxruntime=onnxruntime.__version__),
            export_seconds=export_seconds, inputs=spec['inputs'],
            outside_graph=OUTSIDE_GRAPH, **record)
        with open(tmp / PARITY_FILE, 'w') as f:
            json.dump(record, f, indent=2)
            f.write('\n')
        _replace_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return record
