"""CheckedRunner: load_from / resume checkpoints are checked (named file,
finite weights, strict keys after the model's own load hooks)."""
import pytest
import torch
import torch.nn as nn
from mmengine.model import BaseModel
from torch.utils.data import Dataset

import iabev_plugin  # noqa: F401
from iabev_plugin.engine import CheckedRunner


class _Data(Dataset):
    def __len__(self):
        return 8

    def __getitem__(self, i):
        return dict(x=torch.full((3,), float(i)))


class _Model(BaseModel):
    def __init__(self, extra=False):
        super().__init__()
        self.head = nn.Linear(3, 1)
        if extra:
            self.extra = nn.Linear(3, 1)

    def forward(self, x, mode='tensor'):
        out = self.head(x).mean()
        return dict(loss=out ** 2) if mode == 'loss' else out


class _RenamingModel(_Model):
    """Reads checkpoints of an older version that called ``head`` ``fc``
    (a model-provided key remapping, like a BEVDepth -> IA-BEV load hook)."""

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for key in [k for k in state_dict if k.startswith(prefix + 'fc.')]:
            state_dict[prefix + 'head.' + key[len(prefix + 'fc.'):]] = \
                state_dict.pop(key)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def _runner(work_dir, model, load_from=None, strict=True, resume=False):
    runner = CheckedRunner(
        model=model, work_dir=str(work_dir), load_from=load_from, resume=resume,
        train_dataloader=dict(dataset=_Data(), batch_size=2,
                              sampler=dict(type='DefaultSampler', shuffle=False),
                              collate_fn=dict(type='default_collate')),
        optim_wrapper=dict(optimizer=dict(type='SGD', lr=0.01)),
        train_cfg=dict(by_epoch=False, max_iters=2, val_interval=1000),
        default_hooks=dict(checkpoint=dict(type='CheckpointHook', by_epoch=False,
                                           interval=2)),
        randomness=dict(seed=0), default_scope='iabev',
        experiment_name=f'runner_{work_dir.parent.name}_{work_dir.name}')
    runner.strict_load = strict
    return runner


def _save(path, state):
    torch.save({'meta': {'epoch': 0, 'iter': 0}, 'state_dict': state}, path)
    return str(path)


def test_matching_and_remapped_checkpoints_load(tmp_path):
    ref = _Model()
    ckpt = _save(tmp_path / 'a.pth', ref.state_dict())
    model = _Model()
    _runner(tmp_path / 'w1', model).load_checkpoint(ckpt)
    assert torch.equal(model.head.weight, ref.head.weight)
    # old key names, renamed by the model's own load hook: a match
    old = {k.replace('head.', 'fc.'): v for k, v in ref.state_dict().items()}
    model = _RenamingModel()
    _runner(tmp_path / 'w2', model).load_checkpoint(
        _save(tmp_path / 'old.pth', old))
    assert torch.equal(model.head.bias, ref.head.bias)


def test_other_model_is_an_error_unless_partial(tmp_path):
    ckpt = _save(tmp_path / 'small.pth', _Model().state_dict())
    with pytest.raises(ValueError, match=r"small\.pth.*missing.*'extra\.weight'"):
        _runner(tmp_path / 'w1', _Model(extra=True)).load_checkpoint(ckpt)
    big = _save(tmp_path / 'big.pth', _Model(extra=True).state_dict())
    with pytest.raises(ValueError, match=r"big\.pth.*does not have.*'extra\.bias'"):
        _runner(tmp_path / 'w2', _Model()).load_checkpoint(big)
    # --no-strict: the matching part loads, the rest is a warning
    ref = _Model(extra=True)
    model = _Model()
    runner = _runner(tmp_path / 'w3', model, strict=False)
    runner.load_checkpoint(_save(tmp_path / 'ref.pth', ref.state_dict()))
    assert torch.equal(model.head.weight, ref.head.weight)
    log = next((tmp_path / 'w3').glob('*/*.log')).read_text()
    assert 'partial load (--no-strict)' in log and "'extra.weight'" in log


def test_bad_checkpoint_files_are_named(tmp_path):
    runner = _runner(tmp_path / 'w', _Model())
    with pytest.raises(ValueError, match='is a folder'):
        runner.load_checkpoint(str(tmp_path))
    cut = tmp_path / 'cut.pth'
    cut.write_bytes(open(_save(tmp_path / 'a.pth', _Model().state_dict()),
                         'rb').read()[:300])
    with pytest.raises(ValueError, match=r'cut\.pth.*truncated'):
        runner.load_checkpoint(str(cut))
    state = _Model().state_dict()
    state['head.bias'] = torch.tensor([float('nan')])
    with pytest.raises(ValueError, match=r"nan\.pth.*'head\.bias'"):
        runner.load_checkpoint(_save(tmp_path / 'nan.pth', state))
    shape = {k: torch.zeros(2, *v.shape[1:]) for k, v in _Model().state_dict().items()}
    with pytest.raises(ValueError, match=r'shape\.pth.*size mismatch'):
        runner.load_checkpoint(_save(tmp_path / 'shape.pth', shape))


def test_resume_needs_a_training_checkpoint(tmp_path):
    path = tmp_path / 'weights.pth'
    torch.save({'state_dict': _Model().state_dict()}, path)
    runner = _runner(tmp_path / 'w', _Model(), load_from=str(path), resume=True)
    with pytest.raises(ValueError, match=r"weights\.pth: not a training checkpoint"):
        runner.train()
