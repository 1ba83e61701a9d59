"""``diagnose_stereo`` end to end on the tiny IA-BEV model and world."""
from pathlib import Path

import pytest
import torch

import iabev_plugin  # noqa: F401
from iabev_plugin.apis.diagnose import diagnose_stereo

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / 'configs' / 'tests' / 'iabev_tiny_synthetic.py'


def test_diagnose_stereo_on_the_tiny_model(synthetic_infos, tmp_path,
                                           monkeypatch):
    from mmengine.config import Config
    from mmengine.registry import DefaultScope

    from iabev_plugin.registry import MODELS
    monkeypatch.setenv('IABEV_TINY_DATA_ROOT', f"{synthetic_infos['root']}/")
    monkeypatch.setenv('IABEV_TINY_INFO_ROOT',
                       f"{Path(synthetic_infos['val']).parent}/")
    torch.manual_seed(0)
    with DefaultScope.overwrite_default_scope('iabev'):
        model = MODELS.build(Config.fromfile(str(TINY)).model)
    model.init_weights()
    ckpt = tmp_path / 'init.pth'
    torch.save(dict(state_dict=model.state_dict(), meta={}), ckpt)
    out = tmp_path / 'diag.json'
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = diagnose_stereo(str(TINY), str(ckpt), max_samples=2,
                              out=str(out), progress=False)
    finally:
        torch.set_num_threads(threads)
    assert out.is_file()
    a = res['all']
    assert a['cells'] > 0
    assert 0.0 <= a['range_miss'] <= 1.0 and a['mu_AbsRel'] > 0
    shares = [v for k, v in a.items() if k.startswith('settled_round')]
    assert sum(shares) + a['unsettled'] == pytest.approx(1.0)
    with pytest.raises(ValueError, match='no stereo'):
        diagnose_stereo(str(TINY), str(ckpt), max_samples=1,
                        cfg_options={'model.stereo': None})
