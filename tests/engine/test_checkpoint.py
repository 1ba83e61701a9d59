"""Checkpoint save / load / resume with mmengine 0.10.7 on torch >= 2.6."""
import os

import pytest
import torch
import torch.nn as nn
from mmengine.model import BaseModel
from mmengine.runner import Runner
from mmengine.runner.checkpoint import _load_checkpoint
from torch.utils.data import Dataset

import iabev_plugin  # noqa: F401  (registers the safe loader)
from iabev_plugin.engine import safe_torch_load


class _Data(Dataset):
    def __init__(self):
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(16, 3, generator=g)
        self.y = self.x @ torch.tensor([[1.0], [-2.0], [0.5]])

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return dict(x=self.x[i], y=self.y[i])


class _Model(BaseModel):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 1)

    def forward(self, x, y, mode='tensor'):
        out = self.lin(x)
        if mode == 'loss':
            return dict(loss=((out - y) ** 2).mean())
        return out


def _runner(work_dir, max_iters, resume=False, load_from=None):
    torch.manual_seed(0)  # the model is built before the Runner seeds
    return Runner(
        model=_Model(), work_dir=str(work_dir),
        train_dataloader=dict(
            # InfiniteSampler, as the iteration-based configs: with
            # DefaultSampler mmengine 0.10's loop sleeps 2 s at each epoch end
            dataset=_Data(), sampler=dict(type='InfiniteSampler', shuffle=True),
            batch_size=4, collate_fn=dict(type='default_collate')),
        optim_wrapper=dict(optimizer=dict(type='SGD', lr=0.05, momentum=0.9)),
        param_scheduler=dict(type='MultiStepLR', milestones=[3], by_epoch=False),
        train_cfg=dict(by_epoch=False, max_iters=max_iters, val_interval=1000),
        default_hooks=dict(checkpoint=dict(type='CheckpointHook', interval=2,
                                           by_epoch=False),
                           logger=dict(type='LoggerHook', interval=1)),
        randomness=dict(seed=0), resume=resume, load_from=load_from,
        default_scope='iabev')


def test_plain_torch_load_fails_but_safe_loader_works(tmp_path):
    runner = _runner(tmp_path / 'a', 2)
    runner.train()
    ckpt = tmp_path / 'a' / 'iter_2.pth'
    # The problem this fixes: torch's default weights-only load refuses it.
    with pytest.raises(Exception, match='Weights only load failed'):
        torch.load(ckpt)
    loaded = _load_checkpoint(str(ckpt), map_location='cpu')
    assert loaded['meta']['iter'] == 2
    state = runner.model.state_dict()
    for key, value in state.items():
        assert torch.equal(loaded['state_dict'][key], value)


def test_safe_loader_still_refuses_arbitrary_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ('echo should-not-run',))

    path = tmp_path / 'evil.pth'
    torch.save({'x': Evil()}, path)
    with pytest.raises(Exception, match='Weights only load failed'):
        safe_torch_load(path)


def test_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match='nope.pth'):
        _load_checkpoint(str(tmp_path / 'nope.pth'))


def test_resume_equals_uninterrupted_run(tmp_path):
    full = _runner(tmp_path / 'full', 6)
    full.train()
    first = _runner(tmp_path / 'part', 4)
    first.train()
    resumed = _runner(tmp_path / 'part', 6, resume=True,
                      load_from=str(tmp_path / 'part' / 'iter_4.pth'))
    resumed.train()
    assert resumed.iter == 6
    for (key, a), b in zip(full.model.state_dict().items(),
                           resumed.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6, msg=key)
    # The resumed run continued (a different state than at iteration 4).
    at4 = _load_checkpoint(str(tmp_path / 'part' / 'iter_4.pth'))['state_dict']
    assert not torch.equal(at4['lin.weight'], resumed.model.lin.weight)


def test_published_checkpoint_is_written_atomically(tmp_path, monkeypatch):
    """``published_keys``: mmengine wrote the published file in place; a
    failing write (a full disk) must leave no file under any name, and a
    good one the published keys only."""
    from mmengine.fileio.backends.local_backend import LocalBackend

    from iabev_plugin.engine.checkpoint import AtomicCheckpointHook
    src = tmp_path / 'iter_2.pth'
    torch.save({'meta': {'iter': 2}, 'state_dict': {'w': torch.ones(3)},
                'optimizer': {'x': 1}}, src)
    hook = AtomicCheckpointHook(published_keys=['meta', 'state_dict'])
    real_put = LocalBackend.put

    def full_disk(self, obj, filepath):
        with open(filepath, 'wb') as f:
            f.write(obj[:10])
        raise OSError(28, 'No space left on device', str(filepath))

    monkeypatch.setattr(LocalBackend, 'put', full_disk)
    with pytest.raises(OSError, match='No space left'):
        hook._publish_model(None, str(src))
    assert sorted(p.name for p in tmp_path.iterdir()) == ['iter_2.pth']
    monkeypatch.setattr(LocalBackend, 'put', real_put)
    hook._publish_model(None, str(src))
    published = [p for p in tmp_path.iterdir() if p.name != 'iter_2.pth']
    assert len(published) == 1 and published[0].name.startswith('iter_2-')
    doc = _load_checkpoint(str(published[0]))
    assert sorted(doc) == ['meta', 'state_dict']
    assert torch.equal(doc['state_dict']['w'], torch.ones(3))
