"""NonFiniteGuardHook: a NaN / inf loss or gradient skips the step, too many
stop the run naming the iteration and the loss term, and no checkpoint of
non-finite weights is ever written."""
import pytest
import torch
import torch.nn as nn
from mmengine.model import BaseModel
from torch.utils.data import Dataset

import iabev_plugin  # noqa: F401
from iabev_plugin.engine import CheckedRunner, NonFiniteGuardHook, NonFiniteLossError


class _Data(Dataset):
    def __len__(self):
        return 64

    def __getitem__(self, i):
        return dict(x=torch.full((3,), float(i % 5) + 1.0))


class _Model(BaseModel):
    """A linear model whose loss terms are spoiled at chosen iterations
    (``bad[i]`` = 'loss' for a NaN loss term, 'grad' for a finite loss whose
    gradient is infinite)."""

    def __init__(self, bad=None):
        super().__init__()
        self.lin = nn.Linear(3, 1)
        self.bad = dict(bad or {})
        self.calls = 0

    def forward(self, x, mode='tensor'):
        self.calls += 1
        out = self.lin(x).mean()
        spoil = self.bad.get(self.calls)
        losses = dict(loss_fit=(out - 1.0) ** 2)
        if spoil == 'loss':
            losses['loss_aux'] = out * float('nan')
        elif spoil == 'grad':   # sqrt'(0) = inf: finite loss, inf gradient
            losses['loss_aux'] = torch.sqrt(self.lin.weight.sum() * 0.0)
        else:
            losses['loss_aux'] = out * 0.0
        return losses


def _runner(work_dir, model, max_iters=6, max_skipped_steps=1, interval=100):
    return CheckedRunner(
        model=model, work_dir=str(work_dir),
        train_dataloader=dict(dataset=_Data(), batch_size=2,
                              sampler=dict(type='DefaultSampler', shuffle=False),
                              collate_fn=dict(type='default_collate')),
        optim_wrapper=dict(optimizer=dict(type='SGD', lr=0.01)),
        train_cfg=dict(by_epoch=False, max_iters=max_iters, val_interval=1000),
        default_hooks=dict(checkpoint=dict(type='CheckpointHook', by_epoch=False,
                                           interval=interval),
                           logger=dict(type='LoggerHook', interval=1)),
        custom_hooks=[dict(type='NonFiniteGuardHook',
                           max_skipped_steps=max_skipped_steps)],
        randomness=dict(seed=0), default_scope='iabev',
        experiment_name=f'guard_{work_dir.name}')   # one logger per run


def _weights(model):
    return [p.detach().clone() for p in model.parameters()]


@pytest.mark.parametrize('spoil', ['loss', 'grad'])
def test_a_non_finite_step_is_skipped(tmp_path, spoil):
    model = _Model(bad={3: spoil})
    runner = _runner(tmp_path, model, max_iters=5)
    seen = {}

    # the weights right before and after iteration 3 (model call 3)
    def forward_hook(module, args, output):
        if module.calls in (3, 4, 5):
            seen[module.calls] = _weights(module)
    model.register_forward_hook(forward_hook)
    runner.train()
    for a, b in zip(seen[3], seen[4]):
        assert torch.equal(a, b)           # iteration 3 did not move them
    assert not torch.equal(seen[4][0], seen[5][0])   # iteration 4 did
    assert all(torch.isfinite(p).all() for p in model.parameters())
    log = next(tmp_path.glob('*/*.log')).read_text()
    assert 'skipped step 1 of at most 1' in log
    if spoil == 'loss':
        assert 'loss_aux=nan at iteration 3' in log
    else:
        assert 'gradient(s) are not finite' in log and 'lin.weight' in log


def test_too_many_non_finite_steps_stop_training(tmp_path):
    model = _Model(bad={2: 'loss', 4: 'loss'})
    runner = _runner(tmp_path, model, max_iters=6, max_skipped_steps=1,
                     interval=1)
    with pytest.raises(NonFiniteLossError) as info:
        runner.train()
    message = str(info.value)
    assert 'loss_aux=nan at iteration 4' in message
    assert 'max_skipped_steps=1' in message
    # checkpoints of iterations 1-3 only: iteration 4 stopped before its own
    assert sorted(p.name for p in tmp_path.glob('iter_*.pth')) == \
        ['iter_1.pth', 'iter_2.pth', 'iter_3.pth']


def test_zero_skips_stop_at_the_first(tmp_path):
    runner = _runner(tmp_path, _Model(bad={1: 'loss'}), max_skipped_steps=0)
    with pytest.raises(NonFiniteLossError, match='at iteration 1'):
        runner.train()
    assert not list(tmp_path.glob('*.pth'))


def test_a_step_that_poisons_the_model_stops_at_once(tmp_path):
    """A non-finite forward pass that left NaN in the model (batch-norm
    statistics do that) cannot recover: stop there, skips left or not."""
    model = _Model()
    runner = _runner(tmp_path, model, max_iters=6, max_skipped_steps=3,
                     interval=1)

    def poison(module, args):            # before the forward of iteration 2
        if module.calls == 1:
            module.lin.bias.data.fill_(float('nan'))
    model.register_forward_pre_hook(poison)
    with pytest.raises(NonFiniteLossError,
                       match=r"iteration 2.*holds NaN / inf in 1 tensor.*lin\.bias"):
        runner.train()
    assert [p.name for p in tmp_path.glob('*.pth')] == ['iter_1.pth']


def test_no_checkpoint_of_non_finite_weights(tmp_path):
    model = _Model()
    model.register_buffer('stat', torch.zeros(1))   # not in the loss
    runner = _runner(tmp_path, model, max_iters=2, interval=2)

    def poison(module, args, output):
        if module.calls == 2:
            module.stat.fill_(float('inf'))
    model.register_forward_hook(poison)
    with pytest.raises(NonFiniteLossError, match=r"refusing to save.*'stat'"):
        runner.train()
    assert not list(tmp_path.glob('*.pth'))


def test_hook_arguments_and_removal():
    with pytest.raises(ValueError, match='max_skipped_steps'):
        NonFiniteGuardHook(max_skipped_steps=-1)
    with pytest.raises(ValueError, match='max_skipped_steps'):
        NonFiniteGuardHook(max_skipped_steps=1.5)


def test_guard_is_removed_after_training(tmp_path):
    runner = _runner(tmp_path, _Model(), max_iters=1)
    runner.train()
    assert 'step' not in vars(runner.optim_wrapper)
    assert 'backward' not in vars(runner.optim_wrapper)


def test_guard_keeps_the_schedulers_step_counter(tmp_path, recwarn):
    """mmengine's parameter schedulers count ``optim_wrapper.step`` calls
    (an instance attribute): the guard wraps it and puts it back."""
    runner = _runner(tmp_path, _Model(bad={1: 'loss'}), max_iters=3)
    runner.param_schedulers = [dict(type='LinearLR', start_factor=0.5,
                                    by_epoch=False, begin=0, end=3)]
    runner.train()
    assert not [w for w in recwarn if 'overridden' in str(w.message)]
    assert getattr(vars(runner.optim_wrapper)['step'], '_with_counter', False)


def test_a_run_whose_every_iteration_was_skipped_fails(tmp_path):
    """3 iterations, all non-finite, within max_skipped_steps=3: nothing was
    trained, so no 'iter_3.pth' of the initial weights and no exit 0."""
    model = _Model(bad={1: 'loss', 2: 'loss', 3: 'loss'})
    runner = _runner(tmp_path, model, max_iters=3, max_skipped_steps=3,
                     interval=3)
    with pytest.raises(NonFiniteLossError,
                       match=r'all 3 iteration\(s\) of this run were '
                             r'non-finite.*never updated'):
        runner.train()
    assert not list(tmp_path.glob('*.pth'))


def test_a_run_with_one_good_iteration_saves(tmp_path):
    """The control: 2 of 3 skipped, one step taken: the checkpoint is saved."""
    model = _Model(bad={1: 'loss', 2: 'loss'})
    runner = _runner(tmp_path, model, max_iters=3, max_skipped_steps=3,
                     interval=3)
    runner.train()
    assert [p.name for p in tmp_path.glob('*.pth')] == ['iter_3.pth']
