"""The demo's protocol in miniature: one cached BEVDepth warm start on its
own world, BEVDepth and IA-BEV fine-tuned from it at an equal budget on the
demo world, each tested once; and one real run end to end on tiny worlds."""
import json
from pathlib import Path

import pytest

from iabev_plugin.apis import demo

REPO = Path(__file__).resolve().parents[2]
TINY_BEVDEPTH = str(REPO / 'configs' / 'tests' / 'bevdepth_tiny_synthetic.py')
TINY_IABEV = str(REPO / 'configs' / 'tests' / 'iabev_tiny_synthetic.py')
REAL_DIGEST = demo.config_digest        # the recorder replaces it
TINY_WORLD = dict(num_scenes=2, samples_per_scene=4, image_size=(96, 176))


@pytest.fixture
def recorder(monkeypatch, tmp_path):
    """train_and_evaluate replaced by a recorder that writes a checkpoint."""
    calls = []

    def fake(config, work_dir, data_root, cfg_options=None, *, seed=None,
             iters=None, load_from=None, num_pictures=demo.NUM_PICTURES):
        calls.append(dict(config=config, work_dir=work_dir,
                          data_root=data_root, seed=seed, iters=iters,
                          load_from=load_from, num_pictures=num_pictures))
        Path(work_dir).mkdir(parents=True, exist_ok=True)
        ckpt = Path(work_dir) / f'iter_{iters}.pth'
        ckpt.write_bytes(b'weights')
        return dict(config=config, model='IABEV' if 'iabev' in config
                    else 'BEVDepth', max_iters=iters, load_from=load_from,
                    checkpoint=str(ckpt), seconds=dict(train=1.0, test=0.1),
                    metrics={'NuScenes/NDS': 0.1, 'NuScenes/mAP': 0.05},
                    pictures=[])

    def fake_warm(config, work_dir, data_root, *, seed=None, iters=None,
                  load_from=None, cfg_options=None, test=True, **kw):
        calls.append(dict(config=config, work_dir=work_dir,
                          data_root=data_root, seed=seed, iters=iters,
                          load_from=load_from, test=test))
        Path(work_dir).mkdir(parents=True, exist_ok=True)
        ckpt = Path(work_dir) / f'iter_{iters}.pth'
        ckpt.write_bytes(b'weights')
        return None, dict(checkpoint=str(ckpt), train_seconds=1.0,
                          metrics={}, cpu_threads=[1])

    rendered = []

    def fake_render(root, **kw):
        rendered.append((root, kw['seed']))
        Path(root).mkdir(parents=True, exist_ok=True)
        (Path(root) / 'synthetic_world.json').write_text(json.dumps(dict(
            num_scenes=kw['num_scenes'], seed=kw['seed'],
            samples_per_scene=kw['samples_per_scene'],
            image_size=list(kw['image_size']))))

    monkeypatch.setattr(demo, 'train_and_evaluate', fake)
    monkeypatch.setattr('iabev_plugin.apis.training.train_then_test', fake_warm)
    monkeypatch.setattr(demo, 'ensure_synthetic_dataset', fake_render)
    monkeypatch.setattr(demo, 'config_digest', lambda c, o=None: 'digest-' + c)
    monkeypatch.setattr(demo, '_cpu_precision', lambda c, o=None: 'float32')
    return calls, rendered


def _run(tmp_path, **kw):
    args = dict(work_dir=str(tmp_path / 'work'),
                data_root=str(tmp_path / 'world'), config=TINY_IABEV,
                baseline_config=TINY_BEVDEPTH, warm_start_config=None,
                warm_start_iters=7, iters=3, warm_start_world='pretrain',
                progress=False, **TINY_WORLD)
    args.update(kw)
    return demo.run_demo(**args)


def test_both_arms_fine_tune_the_one_warm_start_at_equal_budget(tmp_path,
                                                                recorder):
    calls, rendered = recorder
    summary = _run(tmp_path)
    assert rendered == [(str(tmp_path / 'world'), 0),
                        (str(tmp_path / 'world') + '_pretrain',
                         demo.PRETRAIN_SEED)]
    warm, bevdepth, iabev = calls
    assert warm['config'] == TINY_BEVDEPTH and warm['load_from'] is None
    assert warm['data_root'] == str(tmp_path / 'world') + '_pretrain'
    assert warm['iters'] == 7 and not warm['test']     # the budget: the arms
    assert [bevdepth['config'], iabev['config']] == [TINY_BEVDEPTH, TINY_IABEV]
    for arm in (bevdepth, iabev):
        assert arm['load_from'] == str(
            tmp_path / 'world_pretrain' / 'warm_start_bevdepth_7' / 'iter_7.pth')
        assert arm['data_root'] == str(tmp_path / 'world')
        assert (arm['iters'], arm['seed']) == (3, 0)
    assert bevdepth['work_dir'] != iabev['work_dir']
    written = json.loads((tmp_path / 'work' / 'demo_runs.json').read_text())
    assert written['protocol']['warm_start']['iters'] == 7
    assert written['protocol']['iters'] == 3
    assert [r['model'] for r in written['runs']] == ['BEVDepth', 'IABEV']
    assert json.loads(json.dumps(summary['protocol'])) == written['protocol']


def test_warm_start_is_cached_and_retrained_only_when_stale(tmp_path,
                                                             recorder,
                                                             monkeypatch):
    calls, rendered = recorder
    _run(tmp_path)
    _run(tmp_path)                          # cached: only the two arms
    assert len(rendered) == 4               # (rendering skips a world itself)
    assert [c['iters'] for c in calls] == [7, 3, 3, 3, 3]
    _run(tmp_path, train_seed=1)            # another seed: trained again
    assert [c['iters'] for c in calls][5:] == [7, 3, 3]
    (tmp_path / 'world_pretrain' / 'warm_start_bevdepth_7' /
     'iter_7.pth').unlink()                 # checkpoint gone: trained again
    _run(tmp_path, train_seed=1)
    assert [c['iters'] for c in calls][8:] == [7, 3, 3]
    # trained in float32, and this CPU would now train in bfloat16
    monkeypatch.setattr(demo, '_cpu_precision', lambda c, o=None: 'bfloat16')
    _run(tmp_path, train_seed=1)
    assert [c['iters'] for c in calls][11:] == [7, 3, 3]


def test_the_warm_start_cache_is_keyed_by_content_not_file_name(
        tmp_path, recorder, monkeypatch):
    """The old config name (an alias kept for one release) flattens to the
    same config as the new one: a warm start trained under either is reused
    under the other; a change of what is trained is trained again."""
    calls, _ = recorder
    monkeypatch.setattr(demo, 'config_digest', REAL_DIGEST)
    old = str(REPO / 'configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py')
    assert '# ALIAS (old name' in Path(old).read_text()
    new = str(REPO / demo.DEMO_CONFIGS['full']['bevdepth'])
    assert REAL_DIGEST(old) == REAL_DIGEST(new)
    pre = str(tmp_path / 'pre')
    first = demo.warm_start(pre, old, 7, 0)
    assert first.get('trained_now') and len(calls) == 1
    again = demo.warm_start(pre, new, 7, 0)
    assert 'trained_now' not in again and len(calls) == 1
    assert again['checkpoint'] == first['checkpoint']
    changed = demo.warm_start(pre, new, 7, 0, cfg_options={
        'optim_wrapper.optimizer.lr': 1e-3})
    assert changed.get('trained_now') and len(calls) == 2


def test_refuses_a_pretraining_world_equal_to_the_demo_world(tmp_path,
                                                              recorder):
    calls, rendered = recorder
    with pytest.raises(ValueError, match='--pretrain-seed 0'):
        _run(tmp_path, pretrain_seed=0)
    user = tmp_path / 'mine'
    user.mkdir()
    (user / 'notes.txt').write_text('keep')
    with pytest.raises(ValueError, match='--pretrain-data-root .*mine'):
        _run(tmp_path, pretrain_data_root=str(user))
    assert not calls and not rendered       # refused before any work
    assert (user / 'notes.txt').read_text() == 'keep'


def test_the_protocol_end_to_end_on_tiny_worlds(tmp_path, monkeypatch):
    """Real worlds, real training (2 + 2 + 2 iterations of the tiny configs)."""
    import mmengine.config.config as mm_config
    import torch
    monkeypatch.delenv('IABEV_TINY_DATA_ROOT', raising=False)
    monkeypatch.delenv('IABEV_TINY_INFO_ROOT', raising=False)
    # mmengine's yapf formatting of the config costs seconds per run
    monkeypatch.setattr(mm_config, 'FormatCode', lambda text, **kw: (text, False))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        summary = _run(tmp_path, warm_start_iters=2, iters=2)
    finally:
        torch.set_num_threads(threads)
    warm_dir = tmp_path / 'world_pretrain' / 'warm_start_bevdepth_2'
    record = json.loads((warm_dir / 'demo_warm_start.json').read_text())
    assert record['iters'] == 2 and Path(record['checkpoint']).is_file()
    assert record['cpu_threads'] == [1]
    assert len(record['config_digest']) == 64
    assert record['precision'] in ('float32', 'bfloat16')
    bevdepth, iabev = summary['runs']
    assert (bevdepth['model'], iabev['model']) == ('BEVDepth', 'IABEV')
    for run in summary['runs']:
        assert run['load_from'] == record['checkpoint']
        assert run['max_iters'] == 2
        assert Path(run['checkpoint']).is_file()
        assert 0.0 <= run['metrics']['NuScenes/NDS'] <= 1.0
        assert run['metrics']['depth/AbsRel'] > 0
        assert len(run['pictures']) == 2 * demo.NUM_PICTURES
        assert all(Path(p).is_file() for p in run['pictures'])
        # per drawn sample: its GT count and how many have a drawn prediction
        matches = run['picture_matches']
        assert len(matches) == demo.NUM_PICTURES
        for m in matches:
            assert m['gt'] >= 1 and 0 <= m['matched'] <= m['gt']
            assert m['unmatched_predictions'] >= 0
            assert (m['score_thr'], m['max_dist']) == (
                demo.PICTURE_SCORE_THR, demo.PICTURE_MATCH_DIST)
    # the IA-BEV arm's SPM decoders saw gradients from its instance losses
    per_loss = iabev['grad_diagnostics']['mean_grad_norm']
    assert any(v > 0 for row in per_loss.values()
               for g, v in row.items() if g == 'spm_decoders')



def test_a_warm_start_config_of_its_own(tmp_path, recorder):
    """--warm-start-config: the warm start trains that config, the arms
    still fine-tune their own from its checkpoint."""
    calls, _ = recorder
    _run(tmp_path, warm_start_config=TINY_IABEV)
    warm, bevdepth, iabev = calls
    assert warm['config'] == TINY_IABEV
    assert (bevdepth['config'], iabev['config']) == (TINY_BEVDEPTH,
                                                     TINY_IABEV)
    assert bevdepth['load_from'] == iabev['load_from']


def test_warm_start_on_the_demo_worlds_train_split(tmp_path, recorder):
    """--warm-start-world demo: one world is rendered, the
    warm start trains on its train split and is cached under it; both arms
    fine-tune from that checkpoint on the same world."""
    calls, rendered = recorder
    summary = _run(tmp_path, warm_start_world='demo')
    assert rendered == [(str(tmp_path / 'world'), 0)]
    warm, bevdepth, iabev = calls
    assert warm['data_root'] == str(tmp_path / 'world') and not warm['test']
    for arm in (bevdepth, iabev):
        assert arm['load_from'] == str(
            tmp_path / 'world' / 'warm_start_bevdepth_7' / 'iter_7.pth')
        assert arm['data_root'] == str(tmp_path / 'world')
    assert summary['protocol']['warm_start_world'] == 'demo'
    assert summary['protocol']['pretrain_world']['seed'] == 0
    _run(tmp_path, warm_start_world='demo')     # cached: only the two arms
    assert [c['iters'] for c in calls] == [7, 3, 3, 3, 3]
    assert demo.WARM_START_WORLD == 'pretrain'     # the protocol's design
    with pytest.raises(ValueError, match='--warm-start-world'):
        _run(tmp_path, warm_start_world='elsewhere')
