"""Hooks of the training engine."""
from __future__ import annotations

import functools
from typing import Dict, List, Optional

import numpy as np
import torch
from mmengine.hooks import Hook

from iabev_plugin.registry import HOOKS


def iteration_seed(base_seed: int, iteration: int) -> int:
    """A 63-bit seed for ``iteration`` of a run seeded with ``base_seed``
    (numpy's SeedSequence mixes the pair, so neighbouring iterations get
    unrelated streams)."""
    state = np.random.SeedSequence([int(base_seed) & (2 ** 63 - 1),
                                    int(iteration)]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


@HOOKS.register_module()
class IterationSeedHook(Hook):
    """Re-seed torch's global RNG before every training iteration.

    Why: stochastic layers (the DepthNet's ASPP dropout) draw from torch's
    global generator, whose state mmengine does not checkpoint, and whose
    position after a resume differs from the uninterrupted run (the model
    never ran the skipped iterations; the data loader draws from it whenever
    it re-creates its iterator).  Seeding iteration ``i`` from
    ``(runner.seed, i)`` makes its random numbers a function of the
    iteration alone, so a resumed run reproduces the uninterrupted one.
    ``runner.seed`` already differs per rank when
    ``randomness.diff_rank_seed=True``.

    The data pipeline's numpy / python RNGs are left alone: mmengine
    reproduces them on resume by re-running the skipped batches.

    ``torch.manual_seed`` seeds the CPU and every accelerator generator.
    """

    priority = 'VERY_HIGH'  # before any hook that could draw random numbers

    def before_train_iter(self, runner, batch_idx: int,
                          data_batch: Optional[dict] = None) -> None:
        seed = runner.seed
        if seed is None:  # mmengine always sets one; be safe for bare runners
            return
        torch.manual_seed(iteration_seed(seed, runner.iter))


# Non-finite loss terms named in a message before "(and N more)".
SHOWN_TERMS = 4


class NonFiniteLossError(FloatingPointError):
    """Training produced a non-finite loss / gradient / weight (the
    ``iabev`` CLI prints it in one line)."""


def _is_finite(value) -> bool:
    if torch.is_tensor(value):
        return bool(torch.isfinite(value.detach()).all())
    try:
        return bool(np.isfinite(np.asarray(value, dtype=np.float64)).all())
    except (TypeError, ValueError):
        return True          # not a number: nothing to check


def _fmt(value) -> str:
    if torch.is_tensor(value):
        value = value.detach().float().mean().item() if value.numel() else 0.
    try:
        return f'{float(value):.4g}'
    except (TypeError, ValueError):
        return repr(value)


_ADVICE = ('Lower the learning rate (optim_wrapper.optimizer.lr) or clip '
           'gradients (optim_wrapper.clip_grad)')


def _non_finite_state(runner) -> List[str]:
    """Names of the model's floating-point parameters / buffers that hold
    NaN or inf (all-reduced under DDP: ['<another rank>'] when only another
    replica is affected, so that every rank stops together)."""
    from mmengine.dist import all_reduce, get_world_size
    from mmengine.model import is_model_wrapper
    model = runner.model.module if is_model_wrapper(runner.model) \
        else runner.model
    tensors = [(n, t) for n, t in model.state_dict(keep_vars=False).items()
               if torch.is_tensor(t) and t.is_floating_point()]
    if not tensors:
        return []
    finite = torch.stack([torch.isfinite(t).all() for _, t in tensors])
    bad = [n for (n, _), ok in zip(tensors, finite.tolist()) if not ok]
    if get_world_size() > 1:
        flag = torch.tensor(float(bool(bad)), device=tensors[0][1].device)
        all_reduce(flag, op='max')
        if flag.item() > 0 and not bad:
            bad = ['<another rank>']
    return bad


class _StepGuard:
    """Wraps one optim wrapper's ``backward`` / ``step`` (instance
    attributes): a non-finite loss or gradient skips ``optimizer.step``
    (``update_params`` then zeroes the gradients as usual).

    The gradients are checked before ``step`` clips them, on every rank;
    under DDP the decision is all-reduced so that all replicas skip
    together.  ``AmpOptimWrapper``'s loss scaler skips inf/NaN float16
    gradients itself (and lowers the scale), so only the loss is checked
    there.
    """

    def __init__(self, wrapper, param_names: Dict[int, str]) -> None:
        from mmengine.optim import AmpOptimWrapper
        self.wrapper = wrapper
        self.param_names = param_names
        self.check_grads = not isinstance(wrapper, AmpOptimWrapper)
        self.loss_finite = True       # of every backward since the last step
        self.skipped: Optional[str] = None   # why the last step was skipped
        # what was there before (mmengine's parameter schedulers put a
        # call-counting ``step`` on the wrapper instance), put back by remove
        self._saved = {name: wrapper.__dict__.get(name)
                       for name in ('backward', 'step')}
        self._backward, self._step = wrapper.backward, wrapper.step
        # functools.wraps keeps the attributes of the wrapped callables (the
        # schedulers look for ``step._with_counter``)
        wrapper.backward = functools.wraps(self._backward)(
            lambda loss, **kwargs: self.backward(loss, **kwargs))
        wrapper.step = functools.wraps(self._step)(
            lambda **kwargs: self.step(**kwargs))

    def remove(self) -> None:
        for name, saved in self._saved.items():
            if saved is None:
                self.wrapper.__dict__.pop(name, None)   # the class method again
            else:
                setattr(self.wrapper, name, saved)

    def backward(self, loss: torch.Tensor, **kwargs) -> None:
        self.loss_finite &= _is_finite(loss)
        self._backward(loss, **kwargs)

    def _bad_grads(self) -> List[str]:
        params = [p for group in self.wrapper.optimizer.param_groups
                  for p in group['params'] if p.grad is not None]
        if not params:
            return []
        finite = torch.stack([torch.isfinite(p.grad).all() for p in params])
        return [self.param_names.get(id(p), '<unnamed>')
                for p, ok in zip(params, finite.tolist()) if not ok]

    def step(self, **kwargs) -> None:
        reasons = []
        if not self.loss_finite:
            reasons.append('the loss is not finite')
        bad = self._bad_grads() if self.check_grads else []
        if bad:
            reasons.append(f'{len(bad)} parameter gradient(s) are not finite, '
                           f'e.g. {bad[:3]}')
        skip = bool(reasons)
        from mmengine.dist import all_reduce, get_world_size
        if get_world_size() > 1:   # every replica skips, or none
            flag = torch.tensor(float(skip),
                                device=next(iter(self._devices()), 'cpu'))
            all_reduce(flag, op='max')
            if flag.item() > 0 and not skip:
                reasons.append('another rank had a non-finite loss / gradient')
            skip = flag.item() > 0
        self.loss_finite = True
        if skip:
            self.skipped = '; '.join(reasons)
            return
        self._step(**kwargs)

    def _devices(self):
        for group in self.wrapper.optimizer.param_groups:
            for p in group['params']:
                yield p.device


@HOOKS.register_module()
class NonFiniteGuardHook(Hook):
    """Stop training on a non-finite loss or gradient; never save NaN weights.

    mmengine trains on after the loss turned NaN: every later step writes
    NaN into the weights, the run saves a checkpoint of them and exits 0.
    With this hook (in ``default_runtime.py``'s ``custom_hooks``; the
    ``iabev`` commands add it to a config that lacks it):

    * an iteration whose loss or gradients are not finite does not update
      the weights (the optimizer step is skipped, with a warning naming the
      iteration and the loss terms);
    * after more than ``max_skipped_steps`` such iterations in a run, or as
      soon as one left NaN / inf in the model (batch-norm statistics of a
      non-finite forward pass: no later iteration could be finite), training
      stops with :class:`NonFiniteLossError` naming the iteration and the
      non-finite loss terms, before any checkpoint of that iteration is
      written;
    * a checkpoint whose weights hold NaN / inf is never written (e.g. batch
      norm statistics poisoned by a NaN forward pass).

    Args:
        max_skipped_steps: how many non-finite iterations a run may skip
            before it stops (0: stop at the first).
    """

    priority = 'ABOVE_NORMAL'   # after_train_iter before logger / checkpoint

    def __init__(self, max_skipped_steps: int = 3) -> None:
        if int(max_skipped_steps) != max_skipped_steps or max_skipped_steps < 0:
            raise ValueError(f'NonFiniteGuardHook.max_skipped_steps: expected '
                             f'an integer >= 0, got {max_skipped_steps!r}')
        self.max_skipped_steps = int(max_skipped_steps)
        self.num_skipped = 0
        self._first_skip: Optional[str] = None
        self._guards: List[_StepGuard] = []
        self._bad_terms: List[str] = []

    def before_train(self, runner) -> None:
        from mmengine.model import is_model_wrapper
        from mmengine.optim import OptimWrapperDict
        self.num_skipped, self._first_skip = 0, None
        self._start_iter = runner.iter
        model = runner.model.module if is_model_wrapper(runner.model) \
            else runner.model
        names = {id(p): n for n, p in model.named_parameters()}
        wrapper = runner.optim_wrapper
        wrappers = list(wrapper.optim_wrappers.values()) \
            if isinstance(wrapper, OptimWrapperDict) else [wrapper]
        self._guards = [_StepGuard(w, names) for w in wrappers]

    def after_train(self, runner) -> None:
        for guard in self._guards:
            guard.remove()
        self._guards = []
        self._refuse_untrained(runner, runner.iter)

    def _refuse_untrained(self, runner, done_iter: int) -> None:
        """A run whose every iteration was skipped trained nothing: its
        'result' would be the initial weights under a trained name."""
        ran = done_iter - getattr(self, '_start_iter', 0)
        if self.num_skipped and self.num_skipped >= ran:
            raise NonFiniteLossError(
                f'training failed: all {ran} iteration(s) of this run were '
                f'non-finite and skipped (the first: {self._first_skip}), so '
                'the weights were never updated; no checkpoint of them was '
                f'written. {_ADVICE}')

    def after_train_iter(self, runner, batch_idx: int,
                         data_batch: Optional[dict] = None,
                         outputs: Optional[dict] = None) -> None:
        iteration = runner.iter + 1          # as the log's Iter(train) [i/N]
        terms = [f'{k}={_fmt(v)}' for k, v in (outputs or {}).items()
                 if 'loss' in k and not _is_finite(v)]
        if terms:
            shown = ', '.join(terms[:SHOWN_TERMS]) + (
                f' (and {len(terms) - SHOWN_TERMS} more)'
                if len(terms) > SHOWN_TERMS else '')
            self._bad_terms.append(f'{shown} at iteration {iteration}')
        reasons = [g.skipped for g in self._guards if g.skipped]
        if not reasons:
            return
        for guard in self._guards:
            guard.skipped = None
        self.num_skipped += 1
        what = (f'non-finite loss term(s) {"; ".join(self._bad_terms)}'
                if self._bad_terms else
                f'iteration {iteration}: the loss terms are finite')
        self._bad_terms = []
        detail = f'{what}; {"; ".join(reasons)}'
        if self._first_skip is None:
            self._first_skip = detail
        if self.num_skipped > self.max_skipped_steps:
            raise NonFiniteLossError(
                f'training stopped: {detail}; this is non-finite iteration '
                f'{self.num_skipped} of at most max_skipped_steps='
                f'{self.max_skipped_steps} (NonFiniteGuardHook). No '
                f'checkpoint of this state was written. {_ADVICE}')
        poisoned = _non_finite_state(runner)
        if poisoned:
            # e.g. batch-norm statistics of the non-finite forward pass:
            # every later iteration would be non-finite too
            raise NonFiniteLossError(
                f'training stopped: {detail}; after it the model holds NaN / '
                f'inf in {len(poisoned)} tensor(s), e.g. {poisoned[:3]}, so '
                'skipping more steps cannot recover. No checkpoint of this '
                f'state was written. {_ADVICE}')
        runner.logger.warning(
            f'{detail}: the weights were not updated (skipped step '
            f'{self.num_skipped} of at most {self.max_skipped_steps})')

    def before_save_checkpoint(self, runner, checkpoint: dict) -> None:
        # (called from CheckpointHook.after_train_iter: iteration runner.iter
        # is done, the counter not yet advanced)
        self._refuse_untrained(runner, runner.iter + 1)
        state = checkpoint.get('state_dict', {})
        bad = [k for k, v in state.items()
               if torch.is_tensor(v) and v.is_floating_point()
               and not bool(torch.isfinite(v).all())]
        if bad:
            history = (f'; {self.num_skipped} non-finite iteration(s) were '
                       f'skipped before, the first: {self._first_skip}'
                       if self._first_skip else '')
            raise NonFiniteLossError(
                f'training stopped at iteration {runner.iter + 1}: refusing to '
                f'save a checkpoint, {len(bad)} weight tensor(s) hold NaN or '
                f'infinite values, e.g. {bad[:3]}{history}. {_ADVICE}')
