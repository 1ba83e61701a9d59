"""``iabev demo --head``: picks both default configs (the light-head pair by
default, BEVDepth's full head with ``--head full``); an explicit --config /
--baseline-config wins over it; an unknown head is refused by its flag."""
import pytest

from iabev_plugin.apis.demo import DEMO_CONFIGS
from iabev_plugin.cli import main


@pytest.fixture
def captured(monkeypatch):
    seen = {}

    def fake_run_demo(**kw):
        seen.update(kw)
        return {}
    import iabev_plugin.apis as apis
    monkeypatch.setattr(apis, 'run_demo', fake_run_demo)
    return seen


@pytest.mark.parametrize('argv,head', [([], 'light'),
                                       (['--head', 'light'], 'light'),
                                       (['--head', 'full'], 'full')])
def test_head_picks_both_configs(tmp_path, captured, argv, head):
    assert main(['demo', '--no-progress', '--work-dir', str(tmp_path / 'w'),
                 '--data-root', str(tmp_path / 'd'), *argv]) == 0
    assert captured['config'] == DEMO_CONFIGS[head]['iabev']
    assert captured['baseline_config'] == DEMO_CONFIGS[head]['bevdepth']
    assert ('lighthead' in captured['config']) == (head == 'light')


def test_explicit_configs_win_over_head(tmp_path, captured):
    mine = str(tmp_path / 'mine.py')
    assert main(['demo', '--no-progress', '--work-dir', str(tmp_path / 'w'),
                 '--data-root', str(tmp_path / 'd'), '--head', 'full',
                 '--config', mine]) == 0
    assert captured['config'] == mine
    assert captured['baseline_config'] == DEMO_CONFIGS['full']['bevdepth']


def test_unknown_head_is_refused_by_its_flag(tmp_path, capsys):
    assert main(['demo', '--head', 'tiny', '--work-dir',
                 str(tmp_path / 'w')]) == 2
    err = capsys.readouterr().err
    assert "--head: invalid choice: 'tiny'" in err
