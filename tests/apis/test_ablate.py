"""The fidelity protocol's bookkeeping: every arm from the one warm start at
equal budget, resume after interruption, outputs in the documented layout;
the selection split (held-out train scenes, never val); the arm groups
(Table 3 / 4 / 5, the readings) and the structure of their models; the
gradient diagnostics of every run.  Training is replaced by a recorder in
most tests (the runs themselves are the detectors' tests' business); one
tiny real run checks what a select run trains and tests on."""
import json
import pickle
import shutil

import numpy as np
import pytest

from iabev_plugin.apis import ablate

WORLD = dict(num_scenes=2, samples_per_scene=3, image_size=(32, 88))
FAKE_DIAG = dict(mean_grad_norm={'loss_heatmap': {'img_backbone': 2.0,
                                                  'bbox_head': 5.0},
                                 'loss_depth': {'depth_net': 7.5}},
                 mean_clip_factor=0.25, iterations=[1, 2])


@pytest.fixture
def recorder(monkeypatch):
    calls = []

    def fake_train(config, work_dir, data_root, seed, iters, load_from,
                   cfg_options=None, ann_files=None):
        calls.append(dict(config=config, data_root=data_root, seed=seed,
                          iters=iters, load_from=load_from,
                          cfg_options=cfg_options, ann_files=ann_files))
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
                    readings=dict(stereo_fusion='product'),
                    grad_diagnostics=dict(FAKE_DIAG, seed=seed))

    monkeypatch.setattr(ablate, '_train_and_test', fake_train)
    monkeypatch.setattr('iabev_plugin.apis.demo.ensure_synthetic_dataset',
                        lambda root, *a, **k: None)
    monkeypatch.setattr(ablate, '_checkpoint_exists', lambda p: True)
    monkeypatch.interrupt = False
    return calls, monkeypatch


def _run(tmp_path, out='fidelity.json', work='w', **kw):
    return ablate.run_ablation(
        out=str(tmp_path / 'res' / out),
        work_dir=str(tmp_path / work), data_dir=str(tmp_path / 'd'),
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
    # the final protocol: the config's own train / val files
    assert all(c['ann_files'] is None for c in calls)
    data = json.loads((tmp_path / 'res' / 'fidelity.json').read_text())
    assert set(data['arms']) == {'baseline', 'spm_only', 'sbl_only', 'iabev'}
    row = data['arms']['iabev']
    assert len(row['NDS']) == len(row['mAP']) == len(row['fg_AbsRel']) == 2
    assert row['NDS_std'] == pytest.approx(0.001 / 2 ** 0.5)
    assert data['complete'] and data['protocol']['iters'] == 5
    assert data['protocol']['seeds'] == [0, 1]
    assert data['protocol']['mode'] == 'final'
    assert 'split' not in data['protocol']
    assert (tmp_path / 'res' / 'fidelity.png').is_file()
    assert 'iabev' in (tmp_path / 'res' / 'fidelity.md').read_text()
    assert result['arms']['baseline']['seeds'] == [0, 1]


def test_grad_diagnostics_of_every_run_are_kept(tmp_path, recorder):
    _run(tmp_path)
    data = json.loads((tmp_path / 'res' / 'fidelity.json').read_text())
    for row in data['arms'].values():      # every seed in the JSON
        assert [d['seed'] for d in row['grad_diagnostics']] == [0, 1]
        assert row['grad_diagnostics'][0]['mean_clip_factor'] == 0.25
    assert data['warm_start']['grad_diagnostics']['iterations'] == [1, 2]
    state = json.loads((tmp_path / 'w' / 'ablation_state.json').read_text())
    assert state['runs']['iabev/seed1']['grad_diagnostics']['seed'] == 1
    # the table: the first seed's clip factor and largest gradient
    table = (tmp_path / 'res' / 'fidelity.md').read_text()
    assert 'clip (seed 1)' in table
    line = next(ln for ln in table.splitlines() if ln.startswith('| iabev '))
    assert '| 0.250 | loss_depth → depth_net 7.5 |' in line
    assert ablate.dominant_gradient(FAKE_DIAG) == ('loss_depth', 'depth_net',
                                                   7.5)
    assert ablate.dominant_gradient({}) is None
    assert [ablate.grad_interval(n) for n in (1, 3, 4, 200, 1000)] == \
        [1, 1, 1, 50, 250]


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
    with pytest.raises(ValueError, match='another protocol.*iters'):
        ablate.run_ablation(out=str(tmp_path / 'x.json'),
                            work_dir=str(tmp_path / 'w'),
                            data_dir=str(tmp_path / 'd'), iters=6, seeds=(0,),
                            pretrain_world=dict(WORLD, seed=23),
                            eval_world=dict(WORLD, seed=0))


def test_a_state_of_before_the_modes_resumes_as_final(tmp_path, recorder):
    calls, _ = recorder
    _run(tmp_path)
    path = tmp_path / 'w' / 'ablation_state.json'
    state = json.loads(path.read_text())
    del state['protocol']['mode']          # as written before this change
    path.write_text(json.dumps(state))
    calls.clear()
    _run(tmp_path)
    assert calls == []                     # nothing trained again


def test_the_warm_start_is_cached_for_other_work_dirs(tmp_path, recorder):
    calls, _ = recorder
    _run(tmp_path, arms=['baseline'])
    assert calls[0]['load_from'] is None
    calls.clear()
    _run(tmp_path, work='w2', out='other.json', arms=['iabev'])
    # the second ablation found the record in the pre-training world's folder
    assert [c['load_from'] is None for c in calls] == [False, False]


# the old config names (aliases kept for one release) of the defaults
OLD_NAMES = {
    ablate.BASELINE_CONFIG: 'configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py',
    ablate.IABEV_CONFIG: 'configs/iabev/iabev_r18_2key_synthetic_cpu.py',
    ablate.ARMS['spm_only']: 'configs/iabev/ablations/synthetic_cpu/'
                             'iabev_r18_synthetic_cpu_spm_only.py',
    ablate.ARMS['sbl_only']: 'configs/iabev/ablations/synthetic_cpu/'
                             'iabev_r18_synthetic_cpu_sbl_only.py'}


def test_the_old_names_are_aliases_of_the_defaults():
    for new, old in OLD_NAMES.items():
        assert ablate.canonical_config(old) == new
        assert ablate.canonical_config(new) == new
    assert ablate.canonical_config('no/such/config.py') == 'no/such/config.py'


def test_a_state_and_warm_start_of_the_old_names_resume(tmp_path, recorder):
    """Runs and the warm start recorded under the old config names (before
    the rename) are the same runs: nothing is trained again; a state of
    truly another arm is still refused."""
    calls, _ = recorder
    _run(tmp_path)
    path = tmp_path / 'w' / 'ablation_state.json'
    state = json.loads(path.read_text())
    state['protocol']['arms'] = {k: OLD_NAMES[v] for k, v in
                                 state['protocol']['arms'].items()}
    state['protocol']['warm_start_config'] = OLD_NAMES[ablate.BASELINE_CONFIG]
    path.write_text(json.dumps(state))
    records = list((tmp_path / 'd').rglob(ablate.WARM_START_RECORD))
    assert len(records) == 1
    record = json.loads(records[0].read_text())
    assert record['config'] == ablate.BASELINE_CONFIG
    record['config'] = OLD_NAMES[ablate.BASELINE_CONFIG]
    records[0].write_text(json.dumps(record))
    calls.clear()
    _run(tmp_path)
    assert calls == []                     # nothing trained again
    _run(tmp_path, work='w2', out='other.json', arms=['iabev'])
    assert [c['load_from'] is None for c in calls] == [False, False]
    state['protocol']['arms']['spm_only'] = OLD_NAMES[ablate.ARMS['sbl_only']]
    path.write_text(json.dumps(state))
    with pytest.raises(ValueError, match='another protocol.*arms'):
        _run(tmp_path)


def test_the_warm_start_world_must_differ(tmp_path, recorder):
    with pytest.raises(ValueError, match='must differ'):
        ablate.run_ablation(out=str(tmp_path / 'x.json'),
                            work_dir=str(tmp_path / 'w'),
                            pretrain_world=dict(WORLD, seed=0),
                            eval_world=dict(WORLD, seed=0))


# ------------------------------------------------------------- groups
def test_groups_resolve_to_configs_and_overrides():
    label, arms = ablate.resolve_arms(None)
    assert label == 'table3' and arms == ablate.ARMS
    label, arms = ablate.resolve_arms(['table4'])
    assert label == 'table4' and list(arms) == [
        'spm1_shared', 'spm2_parallel', 'spm3_category', 'spm4_category_abs',
        'spm5_category_abs_rel']
    label, arms = ablate.resolve_arms('table5')
    assert label == 'table5' and list(arms) == [f'sbl_rounds{r}'
                                                for r in range(4)]
    assert ablate.resolve_arms(['baseline', 'iabev'])[0] == 'table3'
    label, arms = ablate.resolve_arms(['baseline', 'readings', 'baseline'])
    assert label == 'custom' and list(arms)[:2] == ['baseline', 'iabev']
    assert len(arms) == 1 + len(ablate.READING_ARMS)
    with pytest.raises(ValueError, match="--arms: unknown 'table6'"):
        ablate.resolve_arms(['table6'])
    with pytest.raises(ValueError, match='an arm is a config path'):
        ablate.resolve_arms({'x': dict(cfg='a.py')})
    assert ablate.default_paths('table3', False) == (
        'benchmarks/results/fidelity.json', 'work_dirs/ablate')
    assert ablate.default_paths('table3', True) == (
        'benchmarks/results/fidelity_select.json', 'work_dirs/ablate_select')
    assert ablate.default_paths('table4', True) == (
        'benchmarks/results/fidelity_select_table4.json',
        'work_dirs/ablate_select_table4')


READING_KEYS = {
    'fusion_prob_sum': (('stereo_fusion',), 'prob_sum', 'stereo_fusion'),
    'fusion_logit_sum': (('stereo_fusion',), 'logit_sum', 'stereo_fusion'),
    'rel_as_printed': (('instance_depth_loss', 'rel_reading'),
                       'as_printed', 'rel_reading'),
    'loss_unit_bin': (('instance_depth_loss', 'unit'), 'bin', 'loss_unit'),
    'sigma_step': (('stereo', 'sigma_unit'), 'step', 'sigma_unit'),
    'stereo_both_frames': (('stereo_frames',), 'both', 'stereo_frames'),
    'cost_cell_mean': (('stereo', 'cost_sampling'), 'cell_mean',
                       'cost_sampling'),
}


def test_reading_variants_override_exactly_their_key():
    from iabev_plugin.utils.config import load_config
    arms = ablate.READING_ARMS
    assert set(arms) == {'iabev', *READING_KEYS}
    reference = ablate._readings(load_config(ablate.IABEV_CONFIG))
    assert reference == dict(stereo_fusion='product', sigma_unit='metre',
                             cost='group_correlation',
                             rel_reading='instance_offset', loss_unit='metre',
                             loss_weights=[0.5, 2.0], overlap='box_bottom',
                             cost_sampling='centre', stereo_frames='current')
    for name, (path, value, reading) in READING_KEYS.items():
        config, options = ablate.arm_config(arms[name])
        assert config == ablate.IABEV_CONFIG
        assert options == {'model.' + '.'.join(path): value}
        cfg = load_config(config, options)
        node = cfg.model
        for key in path:
            node = node[key]
        assert node == value
        readings = ablate._readings(cfg)
        assert readings == dict(reference, **{reading: value}), name


def _build(config):
    from mmengine.registry import DefaultScope

    from iabev_plugin.registry import MODELS
    from iabev_plugin.utils.config import load_config
    cfg = load_config(config)
    with DefaultScope.overwrite_default_scope('iabev'):
        return cfg, MODELS.build(cfg.model)


def _num_params(model):
    return sum(p.numel() for p in model.parameters())


@pytest.fixture(scope='module')
def bevdepth_params():
    return _num_params(_build(ablate.BASELINE_CONFIG)[1])


# (decoder_mode, number of decoders, loss_abs_weight, loss_rel_weight)
TABLE4_ROWS = {
    'spm1_shared': ('shared', 0, None, None),
    'spm2_parallel': ('parallel', 6, None, None),
    'spm3_category': ('category', 6, None, None),
    'spm4_category_abs': ('category', 6, 0.5, 0.0),
    'spm5_category_abs_rel': ('category', 6, 0.5, 2.0),
}


@pytest.mark.parametrize('name', list(TABLE4_ROWS))
def test_table4_models_have_the_structure_of_their_row(name, bevdepth_params):
    mode, decoders, w_abs, w_rel = TABLE4_ROWS[name]
    cfg, model = _build(ablate.TABLE4_ARMS[name])
    assert model.stereo is None and cfg.model.stereo is None
    assert not cfg.model.img_neck.return_stereo_feat
    assert model.depth_net.decoder_mode == mode
    assert len(model.depth_net.decoders or []) == decoders
    loss = model.instance_depth_loss
    assert (None if loss is None else loss.loss_abs_weight) == w_abs
    assert (None if loss is None else loss.loss_rel_weight) == w_rel
    if name == 'spm1_shared':     # the baseline: BEVDepth's parameters
        assert _num_params(model) == bevdepth_params
    else:
        assert _num_params(model) > bevdepth_params


@pytest.mark.parametrize('rounds', range(4))
def test_table5_models_iterate_their_rounds(rounds):
    cfg, model = _build(ablate.TABLE5_ARMS[f'sbl_rounds{rounds}'])
    assert model.stereo.rounds == rounds
    assert model.stereo.num_hypotheses[:rounds] == (12, 20, 20)[:rounds]
    # 0 rounds: no matcher, nothing is matched (zero stereo logits)
    assert (model.stereo.matcher is None) == (rounds == 0)
    assert (len(list(model.stereo.parameters())) == 0) == (rounds == 0)
    assert model.depth_net.decoder_mode == 'shared'
    assert model.depth_net.decoders is None
    assert model.instance_depth_loss is None
    # the default fusion: zero stereo logits leave the mono depth as it is
    # (tests/models/depth/test_self_boosting_stereo.py,
    # test_rounds_zero_is_off)
    assert model.stereo_fusion == 'product'


# ------------------------------------------------------ selection split
@pytest.fixture(scope='module')
def split_world(tmp_path_factory):
    """A tiny world with 3 train scenes and 1 val scene (2 samples each) and
    its infos, read-only."""
    from iabev_plugin.datasets.converters import create_nuscenes_infos
    from iabev_plugin.datasets.synthetic import make_synthetic_world
    root = make_synthetic_world(
        tmp_path_factory.mktemp('split') / 'world', num_scenes=4,
        num_val_scenes=1, samples_per_scene=2, num_cams=6,
        image_size=(96, 176), seed=0, version='v1.0-trainval',
        lidar_azimuth_bins=360, progress=False)
    create_nuscenes_infos(root, 'v1.0-trainval', root, progress=False)
    return root


def _copy_world(src, dst):
    shutil.copytree(src, dst)
    return dst


def _infos(path):
    with open(path, 'rb') as f:
        return pickle.load(f)


def test_the_split_partitions_the_train_scenes(split_world, tmp_path):
    from iabev_plugin.datasets.converters.infos import load_infos
    root = _copy_world(split_world, tmp_path / 'world')
    split = ablate.write_selection_split(str(root), 1)
    fit_file, hold_file = ablate.split_files(1)
    assert (split['fit_file'], split['holdout_file']) == (fit_file, hold_file)
    assert fit_file == 'nuscenes_infos_train_fit_h1.pkl'
    train = _infos(root / ablate.TRAIN_INFO)
    val = _infos(root / 'nuscenes_infos_val.pkl')
    fit = load_infos(root / fit_file)                   # valid info files
    hold = load_infos(root / hold_file)
    def scenes(infos):
        return {i['scene_name'] for i in infos['data_list']}

    assert len(scenes(train)) == 3 and len(scenes(val)) == 1
    assert scenes(fit) | scenes(hold) == scenes(train)
    assert not scenes(fit) & scenes(hold)
    assert not (scenes(fit) | scenes(hold)) & scenes(val)
    assert sorted(scenes(train))[-1:] == split['holdout_scenes'] == \
        sorted(scenes(hold))
    assert split['fit_scenes'] == sorted(scenes(fit))
    assert split['fit_samples'] == len(fit['data_list']) == 4
    assert split['holdout_samples'] == len(hold['data_list']) == 2
    assert split['fit_samples'] + split['holdout_samples'] == \
        len(train['data_list'])

    def tokens(infos):
        return [i['token'] for i in infos['data_list']]

    assert sorted(tokens(fit) + tokens(hold)) == sorted(tokens(train))
    for part in (fit, hold):
        data = part['data_list']
        assert [i['sample_idx'] for i in data] == list(range(len(data)))
        for info in data:    # prev links stay in the file and in the scene
            if info['prev_token']:
                prev = data[info['prev_idx']]
                assert prev['token'] == info['prev_token']
                assert prev['scene_name'] == info['scene_name']
            else:
                assert info['prev_idx'] == -1
    assert hold['metainfo']['subset'] == dict(
        source=ablate.TRAIN_INFO, role='holdout',
        scenes=split['holdout_scenes'])
    assert fit['metainfo']['source'] == train['metainfo']['source']
    # a second call finds the same split and leaves the files alone
    stamp = (root / fit_file).stat().st_mtime_ns
    blob = (root / fit_file).read_bytes()
    assert ablate.write_selection_split(str(root), 1) == split
    assert (root / fit_file).stat().st_mtime_ns == stamp
    # another count, other files: the first split stays as it is
    assert ablate.write_selection_split(str(root), 2)['fit_scenes'] == \
        split['fit_scenes'][:1]
    assert (root / fit_file).read_bytes() == blob
    assert not list(root.glob('.*.tmp'))


@pytest.mark.parametrize('holdout', [0, 3, 7])
def test_a_split_that_leaves_no_fit_scene_is_refused(split_world, tmp_path,
                                                     holdout):
    root = _copy_world(split_world, tmp_path / 'world')
    with pytest.raises(ValueError, match=f'--holdout-scenes {holdout}: .*3 '
                       'train scenes; expected 1 .. 2'):
        ablate.write_selection_split(str(root), holdout)
    assert not list(root.glob('nuscenes_infos_train_*'))


def test_the_metric_on_the_holdout_file_is_the_metric_of_its_scenes(
        split_world, tmp_path):
    """The detection metric takes its GT from the evaluator's ann_file: on the
    holdout file it equals the metric of the full train file restricted to
    the held-out scenes' samples."""
    from iabev_plugin.evaluation import NuScenesDetectionMetric
    root = _copy_world(split_world, tmp_path / 'world')
    split = ablate.write_selection_split(str(root), 1)
    train = _infos(root / ablate.TRAIN_INFO)
    rng = np.random.default_rng(0)
    samples = []
    for info in train['data_list']:
        if info['scene_name'] not in split['holdout_scenes']:
            continue
        inst = [i for i in info['instances'] if i['bbox_label_3d'] >= 0]
        boxes = np.array([list(i['bbox_3d']) + list(np.nan_to_num(
            i['velocity'])) for i in inst]).reshape(-1, 9)
        boxes[:, :2] += rng.normal(0, 0.5, (len(boxes), 2))
        samples.append(dict(
            metainfo=dict(token=info['token'], sample_idx=info['sample_idx']),
            pred_instances_3d=dict(
                bboxes_3d=boxes, scores_3d=rng.uniform(0.1, 1, len(boxes)),
                labels_3d=np.array([i['bbox_label_3d'] for i in inst]))))
    assert len(samples) == split['holdout_samples'] and any(
        len(s['pred_instances_3d']['scores_3d']) for s in samples)
    scores = []
    for ann in (split['holdout_file'], ablate.TRAIN_INFO):
        metric = NuScenesDetectionMetric(ann_file=str(root / ann))
        metric.process(None, samples)
        scores.append(metric.compute_metrics(metric.results))
    assert scores[0]['mAP'] > 0.1 and scores[0]['NDS'] > 0.1
    assert set(scores[0]) == set(scores[1])
    np.testing.assert_equal(scores[0], scores[1])    # exactly (NaN = NaN)


def test_select_runs_fit_on_fit_and_test_on_holdout(tmp_path, recorder,
                                                    split_world):
    calls, _ = recorder
    ev_root = ablate.world_root(str(tmp_path / 'd'), dict(
        ablate.EVAL_WORLD, **dict(WORLD, seed=0)))
    _copy_world(split_world, tmp_path / 'd' / ev_root.split('/')[-1])
    result = _run(tmp_path, out='fidelity_select.json', work='ws',
                  select=True, holdout_scenes=1, arms=['table4'])
    warm, arms = calls[0], calls[1:]
    assert warm['ann_files'] is None           # the other world, its own
    assert len(arms) == 10
    fit_file, hold_file = ablate.split_files(1)
    assert all(c['ann_files'] == dict(train=fit_file, test=hold_file)
               and c['data_root'] == ev_root for c in arms)
    protocol = result['protocol']
    assert protocol['mode'] == 'select'
    assert protocol['split']['holdout_scenes'] == \
        ablate.write_selection_split(ev_root, 1)['holdout_scenes']
    assert len(protocol['split']['fit_scenes']) == 2
    data = json.loads((tmp_path / 'res' / 'fidelity_select.json').read_text())
    assert data['protocol']['split'] == protocol['split']
    assert set(data['arms']) == set(ablate.TABLE4_ARMS)
    table = (tmp_path / 'res' / 'fidelity_select.md').read_text()
    assert table.startswith('Selection split (not val)')
    assert all(s in table for s in protocol['split']['holdout_scenes'])
    assert (tmp_path / 'res' / 'fidelity_select.png').is_file()
    # a select state / table is never mixed with the final ones, and back
    with pytest.raises(ValueError, match="holds runs of the 'select'"):
        _run(tmp_path, out='f.json', work='ws', arms=['table4'])
    with pytest.raises(ValueError, match="fidelity_select.json: holds the "
                       "'select' table"):
        _run(tmp_path, out='fidelity_select.json', work='wf')
    _run(tmp_path, out='fidelity.json', work='wf')
    with pytest.raises(ValueError, match="holds the 'final' table"):
        _run(tmp_path, out='fidelity.json', work='ws2', select=True,
             holdout_scenes=1)
    # another split in the same work dir is another protocol
    with pytest.raises(ValueError, match='another protocol.*split'):
        _run(tmp_path, out='fidelity_select.json', work='ws', select=True,
             holdout_scenes=2, arms=['table4'])


def test_variant_overrides_reach_the_run(tmp_path, recorder):
    calls, _ = recorder
    _run(tmp_path, arms=['iabev', 'sigma_step'],
         cfg_options={'model.stereo.sigma_thr': 2.0})
    by_arm = {c['cfg_options'] and c['cfg_options'].get(
        'model.stereo.sigma_unit'): c for c in calls[1:]}
    assert by_arm['step']['cfg_options'] == {
        'model.stereo.sigma_unit': 'step', 'model.stereo.sigma_thr': 2.0}
    assert by_arm[None]['cfg_options'] == {'model.stereo.sigma_thr': 2.0}
    assert all(c['config'] == ablate.IABEV_CONFIG for c in calls[1:])
    with pytest.raises(KeyError, match='arm sigma_step .*sigma_unt'):
        _run(tmp_path, work='w3', arms={'sigma_step': ablate.variant(
            ablate.IABEV_CONFIG, **{'model.stereo.sigma_unt': 'step'})})


# ------------------------------------------------------- a real tiny run
def test_a_real_select_run_trains_on_fit_and_tests_on_holdout(
        split_world, tmp_path):
    """The tiny IA-BEV config, 2 iterations: the runner's datasets are the
    split's files and the gradient diagnostics ran at iterations 1 and 2."""
    import torch
    root = _copy_world(split_world, tmp_path / 'world')
    split = ablate.write_selection_split(str(root), 1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = ablate._train_and_test(
            'configs/tests/iabev_tiny_synthetic.py', str(tmp_path / 'run'),
            str(root), seed=0, iters=2, load_from=None,
            ann_files=dict(train=split['fit_file'],
                           test=split['holdout_file']))
    finally:
        torch.set_num_threads(threads)
    assert result['train_samples'] == split['fit_samples'] == 4
    assert result['test_samples'] == split['holdout_samples'] == 2
    assert result['iters'] == 2
    diag = result['grad_diagnostics']
    assert diag['iterations'] == [1, 2]
    assert 0 < diag['mean_clip_factor'] <= 1
    assert any(v > 0 for row in diag['mean_grad_norm'].values()
               for v in row.values())
    assert 'loss_depth' in diag['mean_grad_norm']
    assert np.isfinite(result['metrics']['NuScenes/NDS'])
    assert (tmp_path / 'run' / 'grad_diagnostics.json').is_file()


def test_point_ann_files_on_the_cpu_config(tmp_path):
    from iabev_plugin.apis.demo import set_data_root
    from iabev_plugin.utils.config import load_config
    cfg = load_config(ablate.IABEV_CONFIG)
    root = str(tmp_path / 'world')
    set_data_root(cfg, cfg.data_root, root)
    fit_file, hold_file = ablate.split_files(2)
    ablate.point_ann_files(cfg, root, fit_file, hold_file)
    assert cfg.train_dataloader.dataset.ann_file == fit_file
    assert cfg.test_dataloader.dataset.ann_file == hold_file
    assert cfg.val_dataloader.dataset.ann_file == hold_file
    for key in ('val_evaluator', 'test_evaluator'):
        files = [e['ann_file'] for e in cfg[key] if 'ann_file' in e]
        assert files == [root + '/' + hold_file]
    # the devkit backend reads val by split name: refused, not misused
    cfg.test_evaluator[0]['backend'] = 'devkit'
    with pytest.raises(ValueError, match="test_evaluator: .*devkit"):
        ablate.point_ann_files(cfg, root, fit_file, hold_file)


def test_moving_share_reaches_both_worlds_and_the_protocol(tmp_path,
                                                          recorder):
    calls, mp = recorder
    rendered = []
    mp.setattr(ablate, 'ensure_moving_share_world',
               lambda root, world, progress=True: rendered.append(
                   (root, dict(world))))
    result = _run(tmp_path, arms=['baseline'], moving_share='nuscenes-mini')
    protocol = result['protocol']
    for key in ('pretrain_world', 'eval_world'):
        assert protocol[key]['moving_share'] == 'nuscenes-mini'
    roots = [r for r, _ in rendered]
    assert len(roots) == 2 and all(r.endswith('_ms-nuscenes-mini')
                                   for r in roots)
    assert {w['seed'] for _, w in rendered} == {0, 23}
    # every run trains on the moving-share world
    assert {c['data_root'] for c in calls} == set(roots)
    # a dict of shares is named by its pairs; a bad share fails first
    assert ablate.world_root('d', dict(WORLD, seed=1, moving_share=dict(
        pedestrian=0.5, car=0.3))).endswith('_ms-car0.3-pedestrian0.5')
    with pytest.raises(ValueError):
        _run(tmp_path, work='w2', out='f2.json', moving_share='mars')
    # without it the world dicts are as before (old states still resume)
    plain = _run(tmp_path, work='w3', out='f3.json', arms=['baseline'])
    assert 'moving_share' not in plain['protocol']['eval_world']


def test_cli_moving_share_flag_is_parsed_and_passed(monkeypatch):
    import argparse
    from iabev_plugin.commands import ablate as command
    seen = {}
    monkeypatch.setattr(ablate, 'run_ablation',
                        lambda **kw: seen.update(kw))
    parser = argparse.ArgumentParser()
    command.add_parser(parser.add_subparsers())
    for text, want in (('nuscenes-mini', 'nuscenes-mini'),
                       ('car=0.3,pedestrian=0.8',
                        {'car': 0.3, 'pedestrian': 0.8}), (None, None)):
        argv = ['ablate'] + ([] if text is None else ['--moving-share', text])
        args = parser.parse_args(argv)
        assert args.func(args) == 0
        assert seen['moving_share'] == want
