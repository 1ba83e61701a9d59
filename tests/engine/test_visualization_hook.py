"""``iabev test --out RESULTS --show-dir DIR --score-thr T`` on the tiny
IA-BEV: the pickle holds the model's predictions (checked against a forward
pass of our own), the pictures are the visualizer's drawing of those
predictions with that threshold."""
import os
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from mmengine.config import Config
from mmengine.dataset import pseudo_collate
from mmengine.registry import DefaultScope

import iabev_plugin  # noqa: F401
from iabev_plugin.cli import main
from iabev_plugin.registry import DATASETS, MODELS, VISUALIZERS

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / 'configs' / 'tests' / 'iabev_tiny_synthetic.py'


@pytest.fixture()
def tiny_env(synthetic_infos, monkeypatch):
    monkeypatch.setenv('IABEV_TINY_DATA_ROOT', f"{synthetic_infos['root']}/")
    monkeypatch.setenv('IABEV_TINY_INFO_ROOT',
                       f"{Path(synthetic_infos['val']).parent}/")
    monkeypatch.setenv('IABEV_CPU_THREADS', '1')
    return synthetic_infos


def _model_and_data(checkpoint: Path):
    cfg = Config.fromfile(str(TINY))
    with DefaultScope.overwrite_default_scope('iabev'):
        torch.manual_seed(0)
        model = MODELS.build(cfg.model.to_dict())
        dataset = DATASETS.build(cfg.test_dataloader.dataset.to_dict())
    torch.save(dict(state_dict=model.state_dict(), meta=dict()), checkpoint)
    return model.eval(), dataset


def test_out_show_dir_and_score_thr(tiny_env, tmp_path):
    model, dataset = _model_and_data(tmp_path / 'tiny.pth')
    item = dataset[0]
    with torch.no_grad():
        expected = model.test_step(pseudo_collate([item]))[0]
    scores = expected.pred_instances_3d.scores_3d
    # a threshold that keeps some predictions and drops others
    thr = float(scores.median())
    assert (scores >= thr).any() and (scores < thr).any()

    out, show = tmp_path / 'results.pkl', tmp_path / 'show'
    code = main(['test', str(TINY), str(tmp_path / 'tiny.pth'),
                 '--work-dir', str(tmp_path / 'work'), '--out', str(out),
                 '--show-dir', str(show), '--score-thr', f'{thr!r}'])
    assert code == 0

    results = pickle.loads(out.read_bytes())
    assert len(results) == len(dataset)
    first = results[0]
    assert first['sample_idx'] == expected.metainfo['sample_idx']
    pred = expected.pred_instances_3d
    assert first['bboxes_3d'].shape == (len(pred.scores_3d), 9)
    np.testing.assert_allclose(first['bboxes_3d'], pred.bboxes_3d.numpy(),
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(first['scores_3d'], pred.scores_3d.numpy(),
                               rtol=1e-4, atol=1e-6)
    assert np.array_equal(first['labels_3d'], pred.labels_3d.numpy())

    names = sorted(p.name for p in show.iterdir())
    stems = [f"sample_idx_{r['sample_idx']}" for r in results]
    assert names == sorted([f'{s}_cameras_bev.png' for s in stems]
                           + [f'{s}_depth.png' for s in stems])
    # the picture of sample 0 is the visualizer's drawing of the model's
    # predictions at --score-thr (tolerance: boxes from two forward passes)
    visualizer = VISUALIZERS.get('BEVDetLocalVisualizer')(
        name='check', bev_range=(-51.2, -51.2, 51.2, 51.2))
    imgs = item['inputs']['imgs'][0]
    drawn = visualizer.draw_sample(imgs, expected, thr, stems[0])
    written = cv2.imread(str(show / f'{stems[0]}_cameras_bev.png'))[..., ::-1]
    assert written.shape == drawn['cameras_bev'].shape
    close = np.abs(written.astype(int) - drawn['cameras_bev']) <= 1
    assert close.mean() > 0.999
    # and the threshold matters: drawing every prediction differs
    everything = visualizer.draw_sample(imgs, expected, 0.0, stems[0])
    assert (np.abs(everything['cameras_bev'].astype(int)
                   - drawn['cameras_bev']) > 1).mean() > 0.001
    depth = cv2.imread(str(show / f'{stems[0]}_depth.png'))[..., ::-1]
    assert depth.shape == drawn['depth'].shape


def test_bad_flags_are_clear_errors(tiny_env, tmp_path):
    from iabev_plugin.commands.test import add_dump_results, enable_show_dir
    cfg = Config(dict(test_evaluator=[dict(type='iabev.DepthMetric')]))
    with pytest.raises(ValueError, match=r'--out: expected a'):
        add_dump_results(cfg, str(tmp_path / 'results.json'))
    with pytest.raises(FileNotFoundError, match='--out: folder'):
        add_dump_results(cfg, str(tmp_path / 'absent' / 'results.pkl'))
    with pytest.raises(ValueError, match='--score-thr'):
        enable_show_dir(cfg, str(tmp_path), 1.5)
    add_dump_results(cfg, str(tmp_path / 'r.pkl'))
    assert [e['type'] for e in cfg.test_evaluator] == \
        ['iabev.DepthMetric', 'iabev.DumpDetResults']
    enable_show_dir(cfg, str(tmp_path / 'pics'), 0.4)
    hook = cfg.default_hooks.visualization
    assert hook.draw and hook.score_thr == 0.4
    assert hook.test_out_dir == os.path.abspath(tmp_path / 'pics')
    assert cfg.visualizer.type == 'iabev.BEVDetLocalVisualizer'
