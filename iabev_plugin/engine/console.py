"""What a person sees on the console: one progress bar per phase.

mmengine's Runner logs its environment, the whole config and a line every
few iterations at INFO level to the console *and* to the log file in the
work dir (``<work_dir>/<timestamp>/<timestamp>.log``).  In quiet mode (the
commands' default; ``--verbose`` switches it off):

* :class:`ConsoleFilter` on every console handler of mmengine's loggers lets
  only warnings and errors through; the log file keeps everything (the
  filter sits on the console handlers, never on the logger or the file
  handler);
* :class:`ConsoleProgressHook` draws one bar (tqdm: count, elapsed time,
  estimate) for each training run and each test / val pass instead of
  mmengine's log lines.

Library use is untouched until a command calls :func:`set_verbose`
(``verbose`` is True by default): importing the plugin changes no output.
"""
from __future__ import annotations

import contextlib
import logging
import sys
from typing import Any, Iterator, List, Optional

from mmengine.hooks import Hook

from iabev_plugin.registry import HOOKS

_DEFAULTS = dict(verbose=True, label=None, bars=True)
_STATE = dict(_DEFAULTS)


def console_state() -> dict:
    """A copy of the console state (verbose, bars, label)."""
    return dict(_STATE)


def restore_console_state(state: Optional[dict] = None) -> None:
    """Put back a :func:`console_state` (None: the library defaults).
    ``iabev_plugin.cli.main`` calls it when a command ends, so that a
    second in-process command (or the library use after it) does not
    inherit the first one's ``--verbose`` / ``--no-progress``."""
    _STATE.clear()
    _STATE.update(_DEFAULTS if state is None else state)


def set_verbose(verbose: bool) -> None:
    """True: mmengine's full console output, no bars (library default).
    False: bars, and only warnings / errors of mmengine on the console."""
    _STATE['verbose'] = bool(verbose)
    if not verbose:
        from mmengine.logging import MMLogger
        # loggers that exist already (mmengine's default instance, a runner
        # built before); later runners' are filtered by CheckedRunner
        for name in list(MMLogger._instance_dict):
            filter_console(MMLogger.get_instance(name))


def set_bars(enabled: bool) -> None:
    """False: no progress bars (``--no-progress``); the filter stays."""
    _STATE['bars'] = bool(enabled)


def is_verbose() -> bool:
    return bool(_STATE['verbose'])


def add_verbose_argument(parser) -> None:
    """``--verbose``: mmengine's full console output (environment, config,
    log lines) instead of one progress bar per phase."""
    parser.add_argument(
        '--verbose', action='store_true',
        help="mmengine's full console output (environment and config dumps, "
        'log lines); by default they go to the log file in the work dir and '
        'the console shows one progress bar per phase')


# mmengine's notices about its own deprecated APIs (repeated by every runner,
# nothing a user of the plugin can act on): log file only while quiet
_DEPRECATION = ('will be deprecated', 'is the alias of')


class ConsoleFilter(logging.Filter):
    """Drops records below WARNING, and mmengine's deprecation notices,
    while quiet (see the module doc)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if is_verbose():
            return True
        if record.levelno >= logging.ERROR:
            return True
        return record.levelno >= logging.WARNING and not any(
            text in record.getMessage() for text in _DEPRECATION)


def _is_console(handler: logging.Handler) -> bool:
    # FileHandler is a StreamHandler too: the log file keeps everything
    return isinstance(handler, logging.StreamHandler) and \
        not isinstance(handler, logging.FileHandler)


def filter_console(logger: logging.Logger) -> logging.Logger:
    """Put one :class:`ConsoleFilter` on each console handler of ``logger``
    (idempotent); returns ``logger``."""
    for handler in logger.handlers:
        if _is_console(handler) and not any(
                isinstance(f, ConsoleFilter) for f in handler.filters):
            handler.addFilter(ConsoleFilter())
    return logger


@contextlib.contextmanager
def label(text: str) -> Iterator[None]:
    """Name the bars of the runs started inside (e.g. ``'BEVDepth'``)."""
    old = _STATE['label']
    _STATE['label'] = text
    try:
        yield
    finally:
        _STATE['label'] = old


def progress_bar(total: Optional[int], desc: str, unit: str = 'it',
                 initial: int = 0):
    """A tqdm bar on stderr: count, elapsed time and estimate (redrawn at
    most every 0.5 s on a terminal, every 30 s into a file or pipe, which
    keeps every redraw)."""
    from tqdm import tqdm
    tty = getattr(sys.stderr, 'isatty', lambda: False)()
    return tqdm(total=total, desc=desc, unit=unit, initial=initial,
                file=sys.stderr, dynamic_ncols=True,
                mininterval=0.5 if tty else 30.0, leave=True)


def _loss(runner) -> Optional[float]:
    try:
        return float(runner.message_hub.get_scalar('train/loss').current())
    except (KeyError, AttributeError, TypeError, ValueError):
        return None


@HOOKS.register_module()
class ConsoleProgressHook(Hook):
    """One bar per training run and per val / test pass (quiet mode only;
    in verbose mode mmengine's log lines show the progress)."""

    priority = 'VERY_LOW'

    def __init__(self, desc: Optional[str] = None) -> None:
        self.desc = desc
        self._bar = None

    def _name(self, runner, phase: str) -> str:
        import os.path as osp
        name = self.desc or _STATE['label']
        if not name:
            # the work dir's name; `iabev ablate`'s runs: <arm>/seed<N>
            parent, name = osp.split(osp.normpath(runner.work_dir))
            if name.startswith('seed'):
                name = f'{osp.basename(parent)}/{name}'
        return f'{name} {phase}'

    def _open(self, runner, phase: str, total: Optional[int],
              initial: int = 0) -> None:
        self._close()
        if not is_verbose() and _STATE['bars']:
            self._bar = progress_bar(total, self._name(runner, phase),
                                     initial=initial)

    def _step(self, **postfix: Any) -> None:
        if self._bar is not None:
            if postfix:
                self._bar.set_postfix(postfix, refresh=False)
            self._bar.update(1)

    def _close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def close(self) -> None:
        """End every open bar (a run that raised: the error message then
        starts a line of its own)."""
        self._close()
        pending, self._pending = getattr(self, '_pending', None), None
        if pending is not None:
            pending.close()

    def before_train(self, runner) -> None:
        self._open(runner, 'train', runner.max_iters, initial=runner.iter)

    def after_train_iter(self, runner, batch_idx: int, data_batch=None,
                         outputs=None) -> None:
        loss = _loss(runner)
        self._step(**({} if loss is None else {'loss': f'{loss:.3f}'}))

    def after_train(self, runner) -> None:
        self._close()

    def _loader_len(self, loader) -> Optional[int]:
        try:
            return len(loader)
        except TypeError:
            return None

    def before_val_epoch(self, runner) -> None:
        self._pending = self._bar    # val inside training: pause the bar
        self._bar = None
        if not is_verbose() and _STATE['bars']:
            self._bar = progress_bar(self._loader_len(runner.val_dataloader),
                                     self._name(runner, 'val'))

    def after_val_iter(self, runner, batch_idx: int, data_batch=None,
                       outputs=None) -> None:
        self._step()

    def after_val_epoch(self, runner, metrics=None) -> None:
        self._close()
        self._bar, self._pending = getattr(self, '_pending', None), None

    def before_test_epoch(self, runner) -> None:
        self._open(runner, 'test', self._loader_len(runner.test_dataloader))

    def after_test_iter(self, runner, batch_idx: int, data_batch=None,
                        outputs=None) -> None:
        self._step()

    def after_test_epoch(self, runner, metrics=None) -> None:
        self._close()


def add_progress_hook(cfg: Any) -> None:
    """Add :class:`ConsoleProgressHook` to ``cfg.custom_hooks`` unless it is
    there (called for every runner the plugin builds)."""
    hooks: List[dict] = list(cfg.get('custom_hooks', None) or [])
    if not any(str(h.get('type', '')).endswith('ConsoleProgressHook')
               for h in hooks):
        hooks.append(dict(type='iabev.ConsoleProgressHook'))
    cfg.custom_hooks = hooks


def close_bars_on_error(runner) -> None:
    """Wrap ``runner.train / val / test`` so that an exception first ends
    the open bars of its :class:`ConsoleProgressHook` (mmengine calls no
    hook then; the bar's line would swallow the start of the error line)."""
    hooks = [h for h in runner.hooks if isinstance(h, ConsoleProgressHook)]
    if not hooks:
        return
    for name in ('train', 'val', 'test'):
        method = getattr(runner, name)

        def wrapped(*args, __method=method, **kwargs):
            try:
                return __method(*args, **kwargs)
            except BaseException:
                for hook in hooks:
                    hook.close()
                raise
        setattr(runner, name, wrapped)
