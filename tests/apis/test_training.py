"""``train_then_test`` on the tiny synthetic world: one evaluation per run."""
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TINY_BEVDEPTH = str(REPO / 'configs' / 'tests' / 'bevdepth_tiny_synthetic.py')


@pytest.fixture
def tiny_env(synthetic_infos, monkeypatch):
    monkeypatch.setenv('IABEV_TINY_DATA_ROOT', f"{synthetic_infos['root']}/")
    monkeypatch.setenv('IABEV_TINY_INFO_ROOT',
                       f"{Path(synthetic_infos['train']).parent}/")
    monkeypatch.setenv('IABEV_CPU_THREADS', '1')
    return synthetic_infos


@pytest.mark.parametrize('test', [True, False])
def test_no_val_pass_at_the_end_of_training(tiny_env, tmp_path, monkeypatch,
                                            test):
    """mmengine's loop validates at its last iteration whatever
    ``val_interval`` says; ``train_then_test`` evaluates once (its test pass)
    or, with ``test=False``, not at all."""
    from mmengine.runner import TestLoop, ValLoop

    from iabev_plugin.apis.training import train_then_test
    runs = []
    for loop in (ValLoop, TestLoop):
        real = loop.run
        monkeypatch.setattr(
            loop, 'run', lambda self, _real=real, _n=loop.__name__:
            (runs.append(_n), _real(self))[1])
    _, result = train_then_test(TINY_BEVDEPTH, str(tmp_path / 'run'),
                                str(tiny_env['root']), seed=0, iters=2,
                                test=test)
    assert runs == (['TestLoop'] if test else [])
    assert result['iters'] == 2 and Path(result['checkpoint']).is_file()
    assert bool(result['metrics']) == test
    if test:
        assert 0.0 <= result['metrics']['NuScenes/mAP'] <= 1.0
