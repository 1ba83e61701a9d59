"""The fidelity protocol's bookkeeping: every arm from the one warm start at
equal budget, resume after interruption, outputs in the documented layout.
Training is replaced by a recorder here (the runs themselves are the
detectors' tests' business)."""
import json

import pytest

from iabev_plugin.apis import ablate

WORLD = dict(num_scenes=2, samples_per_scene=3, image_size=(32, 88))


@pytest.fixture
def recorder(monkeypatch):
    calls = []

    def fake_train(config, work_dir, data_root, seed, iters, load_from,
                   cfg_options=None):
        calls.append(dict(config=config, data_root=data_root, seed=seed,
                          iters=iters, load_from=load_from))
        if len([c for c in calls if c['load_from']]) == 3 and \
                monkeypatch.interrupt:
            monkeypatch.interrupt = False
            raise KeyboardInterrupt
        arm_bonus = 0.01 * sorted(ablate.ARMS.values()).index(config) \
            if config in ablate.ARMS.values() else 0.0
        value = 0.1 + arm_bonus + 0.001 * seed
        return dict(metrics={'NuScenes/NDS': value, 'NuScenes/mAP': value / 2,
                             'depth/AbsRel': 0.3 - value,
                             'depth/fg_AbsRel': 0.5 - value},
                    train_seconds=1.0, test_seconds=0.1, iters=iters or 7,
                    checkpoint=f'{work_dir}/iter_{iters or 7}.pth',
                    readings=dict(stereo_fusion='product'))

    monkeypatch.setattr(ablate, '_train_and_test', fake_train)
    monkeypatch.setattr('iabev_plugin.apis.demo.ensure_synthetic_dataset',
                        lambda root, *a, **k: None)
    monkeypatch.setattr(ablate, '_checkpoint_exists', lambda p: True)
    monkeypatch.interrupt = False
    return calls, monkeypatch


def _run(tmp_path, **kw):
    return ablate.run_ablation(
        out=str(tmp_path / 'res' / 'fidelity.json'),
        work_dir=str(tmp_path / 'w'), data_dir=str(tmp_path / 'd'),
        pretrain_world=dict(WORLD, seed=23), eval_world=dict(WORLD, seed=0),
        iters=5, seeds=(0, 1), **kw)


def test_arms_share_the_warm_start_and_the_budget(tmp_path, recorder):
    calls, _ = recorder
    result = _run(tmp_path)
    warm, arms = calls[0], calls[1:]
    assert warm['load_from'] is None and 's23' in warm['data_root']
    assert len(arms) == 8
    ckpt = {c['load_from'] for c in arms}
    assert len(ckpt) == 1 and ckpt.pop().startswith(str(tmp_path / 'd'))
    assert {c['iters'] for c in arms} == {5}
    assert all('s0_' in c['data_root'] for c in arms)
    data = json.loads((tmp_path / 'res' / 'fidelity.json').read_text())
    assert set(data['arms']) == {'baseline', 'spm_only', 'sbl_only', 'iabev'}
    row = data['arms']['iabev']
    assert len(row['NDS']) == len(row['mAP']) == len(row['fg_AbsRel']) == 2
    assert row['NDS_std'] == pytest.approx(0.001 / 2 ** 0.5)
    assert data['complete'] and data['protocol']['iters'] == 5
    assert data['protocol']['seeds'] == [0, 1]
    assert (tmp_path / 'res' / 'fidelity.png').is_file()
    assert 'iabev' in (tmp_path / 'res' / 'fidelity.md').read_text()
    assert result['arms']['baseline']['seeds'] == [0, 1]


def test_resume_after_interruption_trains_only_what_is_missing(tmp_path,
                                                               recorder):
    calls, mp = recorder
    mp.interrupt = True
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path)
    done_before = len(calls) - 1          # the interrupted run did not finish
    partial = json.loads((tmp_path / 'res' / 'fidelity.json').read_text())
    assert not partial['complete']
    calls.clear()
    _run(tmp_path)
    # no new warm start, only the runs that had not finished
    assert all(c['load_from'] for c in calls)
    assert len(calls) == 8 - (done_before - 1)
    with pytest.raises(ValueError, match='another protocol'):
        ablate.run_ablation(out=str(tmp_path / 'x.json'),
                            work_dir=str(tmp_path / 'w'),
                            data_dir=str(tmp_path / 'd'), iters=6, seeds=(0,),
                            pretrain_world=dict(WORLD, seed=23),
                            eval_world=dict(WORLD, seed=0))


def test_the_warm_start_world_must_differ(tmp_path, recorder):
    with pytest.raises(ValueError, match='must differ'):
        ablate.run_ablation(out=str(tmp_path / 'x.json'),
                            work_dir=str(tmp_path / 'w'),
                            pretrain_world=dict(WORLD, seed=0),
                            eval_world=dict(WORLD, seed=0))
