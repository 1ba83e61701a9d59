"""``iabev export`` end to end on the tiny configs: the ONNX model, its
parity record, onnxruntime on other batch sizes and without objects, and
bad input refused with nothing left in --out."""
import copy
import json
import os

import numpy as np
import pytest
import torch
from mmengine.dataset import pseudo_collate

pytest.importorskip('onnx')
pytest.importorskip('onnxruntime')

from iabev_plugin.cli import main  # noqa: E402
from iabev_plugin.deploy import ExportableDetector  # noqa: E402
from iabev_plugin.deploy.inputs import graph_inputs  # noqa: E402
from iabev_plugin.deploy.onnx_export import (SPEC_KEY, OrtModel,  # noqa: E402
                                             _check_out_dir, _replace_dir)
from export_helpers import CONFIGS  # noqa: E402

NUM_SAMPLES = 2
HEAD_ATOL = 1e-5

# The AVX2 / thread-count passes of `make test` skip this module: most of
# its cost is the two ONNX exports (tracing, not numerics), onnxruntime's
# kernels follow neither ATEN_CPU_CAPABILITY nor IABEV_CPU_THREADS, and the
# torch side of the same graph against eager predict runs in those passes
# (test_export_graph.py).
pytestmark = pytest.mark.main_pass_only(
    reason='ONNX export + onnxruntime: not on the torch kernel path the '
    'passes vary; test_export_graph.py covers it')


@pytest.fixture(scope='module')
def exports(checkpoints, tmp_path_factory):
    """Both tiny models exported by the command (one export each)."""
    out = {}
    for name in ('bevdepth', 'iabev'):
        folder = tmp_path_factory.mktemp(f'export_{name}') / 'out'
        rc = main(['export', str(CONFIGS[name]), str(checkpoints[name]),
                   '--out', str(folder), '--samples', str(NUM_SAMPLES)])
        assert rc == 0
        out[name] = folder
    return out


@pytest.mark.parametrize('name', ['bevdepth', 'iabev'])
def test_export_writes_model_and_parity(exports, name):
    import onnx
    folder = exports[name]
    assert sorted(p.name for p in folder.iterdir()) == ['model.onnx',
                                                        'parity.json']
    assert not [p for p in folder.parent.iterdir() if p.name.startswith('.')]
    # the umask's modes, not mkdtemp's 0700 (issue 22 item 7)
    umask = os.umask(0o022)
    os.umask(umask)
    assert folder.stat().st_mode & 0o777 == 0o777 & ~umask
    assert (folder / 'parity.json').stat().st_mode & 0o777 == 0o666 & ~umask
    record = json.loads((folder / 'parity.json').read_text())
    assert record['model'] == ('IABEV' if name == 'iabev' else 'BEVDepth')
    assert record['samples'] == NUM_SAMPLES == len(record['sample_tokens'])
    assert record['passed'] is True
    # 6 tasks x 6 maps, each within float rounding (targets are 1e-3)
    assert len(record['outputs']) == 36
    for stats in record['outputs'].values():
        assert stats['max_abs'] <= HEAD_ATOL and stats['max_eager'] > 0
    assert record['head_max_abs'] == max(s['max_abs'] for s in
                                         record['outputs'].values())
    dec = record['decoded']
    assert dec['matched_fraction'] > 0.99 and dec['labels_mismatch'] == 0
    assert dec['scores_max_abs'] <= 1e-5
    metrics = record['metrics']
    assert metrics['mAP_abs_diff'] <= 1e-3 and metrics['NDS_abs_diff'] <= 1e-3
    assert 0 <= metrics['eager']['NDS'] <= 1
    proto = onnx.load(str(folder / 'model.onnx'))
    spec = json.loads({p.key: p.value for p in proto.metadata_props}[SPEC_KEY])
    assert spec['model'] == record['model']
    assert [i.name for i in proto.graph.input] == spec['input_names']
    assert [o.name for o in proto.graph.output] == spec['outputs']


def _eager_and_ort(model, ort_model, samples):
    wrapper = ExportableDetector(model).eval()
    inputs, data = graph_inputs(model, pseudo_collate(copy.deepcopy(samples)),
                                wrapper.input_names())
    with torch.no_grad():
        ref = dict(zip(wrapper.output_names(), wrapper(**inputs)))
    return inputs, ort_model(inputs), ref, wrapper


@pytest.mark.parametrize('batch', [1, 3])
def test_onnx_model_on_other_batch_sizes(exports, tiny_models, val_sets,
                                         batch):
    """The export example had batch 2; B is dynamic (and so are the number
    of objects and object pixels)."""
    model = tiny_models['iabev']
    ort_model = OrtModel(str(exports['iabev'] / 'model.onnx'))
    samples = [val_sets['iabev'][i] for i in (3, 2, 0)[:batch]]
    inputs, out, ref, wrapper = _eager_and_ort(model, ort_model, samples)
    assert out['task0_heatmap'].shape[0] == batch
    assert ort_model.spec['task_topk'] == wrapper.task_topk
    captured = []
    hook = model.bbox_head.register_forward_hook(
        lambda mod, args, o: captured.append(o))
    data = model.data_preprocessor(pseudo_collate(copy.deepcopy(samples)),
                                   False)
    with torch.no_grad():
        model(**data, mode='predict')
    hook.remove()
    for t, maps in enumerate(wrapper.task_maps):
        for name in maps:
            np.testing.assert_allclose(out[f'task{t}_{name}'],
                                       captured[0][t][name].numpy(),
                                       rtol=0, atol=HEAD_ATOL)


def test_onnx_model_without_objects(exports, tiny_models, val_sets):
    model = tiny_models['iabev']
    ort_model = OrtModel(str(exports['iabev'] / 'model.onnx'))
    samples = copy.deepcopy([val_sets['iabev'][i] for i in (0, 1)])
    for sample in samples:
        del sample['data_samples'].instances_2d
    inputs, out, ref, _ = _eager_and_ort(model, ort_model, samples)
    assert inputs['object_labels'].shape == (0,)
    for name, value in ref.items():       # the raw maps (det_* rows may
        if not name.startswith('det_'):   # swap ranks on near-ties)
            np.testing.assert_allclose(out[name], value.numpy(), rtol=0,
                                       atol=HEAD_ATOL, err_msg=name)


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines()
             if ln.startswith('iabev export: error:')]
    assert len(lines) == 1, err
    return lines[0]


def test_bad_input_is_refused_and_leaves_nothing(checkpoints, tmp_path,
                                                 capsys):
    out = tmp_path / 'out'
    # an IA-BEV config with a BEVDepth checkpoint: the keys are named
    rc = main(['export', str(CONFIGS['iabev']), str(checkpoints['bevdepth']),
               '--out', str(out)])
    assert rc == 2
    line = _error_line(capsys)
    assert 'does not match' in line and 'missing keys' in line
    assert 'depth_net.decoders.0' in line or 'stereo.' in line
    # missing files
    rc = main(['export', str(tmp_path / 'nope.py'),
               str(checkpoints['iabev']), '--out', str(out)])
    assert rc == 2 and 'nope.py' in _error_line(capsys)
    rc = main(['export', str(CONFIGS['iabev']), str(tmp_path / 'nope.pth'),
               '--out', str(out)])
    assert rc == 2 and 'nope.pth' in _error_line(capsys)
    # a file that is no checkpoint
    junk = tmp_path / 'junk.pth'
    junk.write_text('not a checkpoint')
    rc = main(['export', str(CONFIGS['iabev']), str(junk), '--out', str(out)])
    assert rc == 2 and 'junk.pth' in _error_line(capsys)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ['junk.pth']
    # a folder with other files is not overwritten
    (out / 'keep').mkdir(parents=True)
    rc = main(['export', str(CONFIGS['iabev']), str(checkpoints['iabev']),
               '--out', str(out)])
    assert rc == 2 and 'keep' in _error_line(capsys)
    assert [p.name for p in out.iterdir()] == ['keep']


def test_replace_dir_swaps_a_previous_export(tmp_path):
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'model.onnx').write_text('old')
    _check_out_dir(out)                      # a previous export: accepted
    new = tmp_path / '.out.tmp-x'
    new.mkdir()
    (new / 'model.onnx').write_text('new')
    (new / 'parity.json').write_text('{}')
    _replace_dir(new, out)
    assert (out / 'model.onnx').read_text() == 'new'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out']
