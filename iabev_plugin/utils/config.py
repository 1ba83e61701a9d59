"""Loading a config and building its runner: what the train / test / browse
commands, the demo and the benchmarks share."""
from __future__ import annotations

import argparse
import ast
import difflib
import inspect
import os.path as osp
from typing import Any, Dict, Optional, Set

from mmengine.config import Config, DictAction


class CfgOptionsAction(DictAction):
    """mmengine's ``DictAction`` that refuses a malformed item with a usage
    error naming it: no ``=`` (mmengine raises a bare ``ValueError``), an
    unbalanced bracket (mmengine fails an ``assert``)."""

    def __call__(self, parser: argparse.ArgumentParser,
                 namespace: argparse.Namespace, values, option_string=None):
        flag = option_string or self.dest
        for item in values or []:
            if '=' not in item or item.startswith('='):
                parser.error(f'{flag}: expected KEY=VALUE, got {item!r}')
            problem = _bracket_problem(item.split('=', 1)[1])
            if problem:
                parser.error(f'{flag}: {item!r}: {problem} in the value')
        try:
            super().__call__(parser, namespace, values, option_string)
        except (AssertionError, ValueError, SyntaxError, IndexError,
                RecursionError) as err:
            parser.error(f'{flag}: cannot parse {" ".join(values)!r}: '
                         f'{err or type(err).__name__}')


def _bracket_problem(value: str) -> str:
    """What is wrong with the brackets of a ``--cfg-options`` value ('' if
    nothing): mmengine's parser asserts on unbalanced ones and recurses
    without end on interleaved ones (``(1,[2)]``)."""
    pairs = {')': '(', ']': '['}
    stack = []
    for ch in value:
        if ch in '([':
            stack.append(ch)
        elif ch in pairs:
            if not stack:
                return f'unbalanced {pairs[ch]}{ch} brackets'
            if stack.pop() != pairs[ch]:
                return f'mismatched brackets (a {ch!r} closes a ' \
                    f'{"(" if pairs[ch] == "[" else "["!r})'
    if stack:
        return f'unbalanced {stack[-1]}{")" if stack[-1] == "(" else "]"} ' \
            'brackets'
    return ''


def _flatten(cfg: Any, prefix: str = '') -> Dict[str, Any]:
    out = {}
    if isinstance(cfg, dict):
        for key, value in cfg.items():
            path = f'{prefix}.{key}' if prefix else str(key)
            out[path] = value
            out.update(_flatten(value, path))
    elif isinstance(cfg, (list, tuple)):
        for i, value in enumerate(cfg):
            path = f'{prefix}.{i}'
            out[path] = value
            out.update(_flatten(value, path))
    return out


def _constructor_params(type_name: Any) -> Optional[Set[str]]:
    """Keyword arguments the registered class ``type_name`` accepts, or None
    when that is unknown (not found in exactly one of the ``iabev``
    registries and their mmengine parents, not a class, or takes ``**kwargs``)."""
    from mmengine.registry import Registry

    from iabev_plugin import registry as iabev_registry
    if not isinstance(type_name, str):
        return None
    registries = {id(r): r for r in vars(iabev_registry).values()
                  if isinstance(r, Registry)}.values()
    found = {r.get(type_name) for r in registries} - {None}
    if len(found) != 1:
        return None
    cls = found.pop()
    if not inspect.isclass(cls):
        return None
    params = inspect.signature(cls.__init__).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params if p.name != 'self'}


def check_overrides(cfg: Config, options: Optional[Dict[str, Any]]) -> None:
    """Refuse ``--cfg-options`` keys that the config does not have.

    mmengine silently adds unknown keys, so a typo (``optim_wrapper.optimizer.
    lf=0.1``) would train with the default and nobody would notice.
    """
    if not options:
        return
    known = _flatten(cfg.to_dict())
    for key in options:
        if key in known:
            continue
        parent = key.rsplit('.', 1)[0] if '.' in key else ''
        name = key.rsplit('.', 1)[-1]
        if parent and isinstance(known.get(parent), dict) and \
                'type' in known[parent] and name not in known[parent]:
            # A new keyword argument of a registered module is legitimate
            # (e.g. a default-valued argument the config does not spell out)
            # if the module's constructor takes it.
            params = _constructor_params(known[parent]['type'])
            if params is None or name in params:
                continue
            close = difflib.get_close_matches(name, sorted(params), n=3)
            hint = f'; did you mean {", ".join(close)}?' if close else ''
            raise KeyError(f'--cfg-options {key}: {known[parent]["type"]} '
                           f'has no argument {name!r}{hint}')
        close = difflib.get_close_matches(key, list(known), n=3)
        hint = f'; did you mean {", ".join(close)}?' if close else ''
        raise KeyError(f'--cfg-options: the config has no key {key!r}{hint}')


def load_config(path: str, options: Optional[Dict[str, Any]] = None,
                work_dir: Optional[str] = None) -> Config:
    """Read a config file, apply checked overrides and pick the work dir."""
    from iabev_plugin.utils.packaged_configs import resolve_config_path
    from iabev_plugin.utils.validation import check_input_file
    path = resolve_config_path(path)   # iabev::REL, packaged configs/REL
    check_input_file(path, 'config file')
    cfg = read_config(path)
    check_overrides(cfg, options)
    if options:
        cfg.merge_from_dict(options)
    if work_dir is not None:
        cfg.work_dir = work_dir
    elif cfg.get('work_dir') is None:
        cfg.work_dir = osp.join('work_dirs', osp.splitext(osp.basename(path))[0])
    return cfg


def read_config(path: str) -> Config:
    """``Config.fromfile`` whose failures name the config file: a syntax
    error (with its line), a missing ``_base_`` file, a name the file does
    not define, ... (mmengine reports some as ``"<unknown>", line 2``).
    ``iabev::REL`` and packaged ``configs/REL`` paths are resolved first."""
    from iabev_plugin.utils.packaged_configs import resolve_config_path
    path = resolve_config_path(path)
    try:
        return Config.fromfile(path)
    except FileNotFoundError as err:
        raise FileNotFoundError(f'config {path}: {err}') from err
    except SyntaxError as err:
        # mmengine passes ast's error on as '"<unknown>", line 2'; say which
        # file (the config itself, or else one of its _base_ files).
        cause = err.__context__ if isinstance(err.__context__, SyntaxError) \
            else err
        try:
            with open(path, encoding='utf-8') as f:
                ast.parse(f.read())
            where = f'a _base_ file of config {path}'
        except SyntaxError:
            where = f'config {path}'
        line = f', line {cause.lineno}' if cause.lineno else ''
        raise ValueError(f'{where}{line}: syntax error: '
                         f'{cause.msg or err}') from err
    except Exception as err:   # NameError, ImportError, a bad _base_, ...
        raise ValueError(f'config {path} cannot be read: '
                         f'{type(err).__name__}: {err}') from err


def check_train_schedule(cfg: Config) -> None:
    """The numbers that decide what training does: ``train_cfg.max_iters`` /
    ``max_epochs`` / ``val_interval`` positive integers (mmengine runs zero
    iterations for -1 and exits 0, and reports ``abc`` without the key), the
    learning rate a finite number >= 0.

    Raises:
        ValueError: naming the key and the value.
    """
    from iabev_plugin.utils.validation import check_number
    train_cfg = cfg.get('train_cfg') or {}
    for key in ('max_iters', 'max_epochs', 'val_interval', 'val_begin'):
        if key not in train_cfg:
            continue
        value = train_cfg[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f'train_cfg.{key}: expected a positive integer, '
                             f'got {value!r}')
    optimizer = (cfg.get('optim_wrapper') or {}).get('optimizer') or {}
    if 'lr' in optimizer:
        check_number(optimizer['lr'], 'optim_wrapper.optimizer.lr', low=0.0)


# Optimizer arguments and their ranges (None: unbounded on that side).
_OPTIMIZER_RANGES = {'lr': (0.0, None), 'weight_decay': (0.0, None),
                     'momentum': (0.0, 1.0), 'eps': (0.0, None)}
# Data loader arguments that must be integers >= the bound.
_LOADER_INTEGERS = {'batch_size': 1, 'num_workers': 0}


def _optim_wrappers(cfg: Config) -> Dict[str, Any]:
    """``{key prefix: wrapper dict}``: the ``optim_wrapper`` or, for a dict
    of wrappers (``OptimWrapperDict``-style constructors), each of them."""
    wrapper = cfg.get('optim_wrapper')
    if not isinstance(wrapper, dict):
        return {}
    if 'optimizer' in wrapper or 'type' in wrapper:
        return {'optim_wrapper': wrapper}
    return {f'optim_wrapper.{k}': v for k, v in wrapper.items()
            if isinstance(v, dict)}


def check_config_values(cfg: Config) -> None:
    """The numbers of a config that decide what a run does, checked before
    anything is built (mmengine passes them on unchecked):

    * ``train_cfg`` counts (:func:`check_train_schedule`);
    * ``optim_wrapper.clip_grad.max_norm`` finite and > 0 (a negative norm
      flips every gradient), ``norm_type`` > 0; optimizer ``lr`` /
      ``weight_decay`` / ``eps`` finite and >= 0, ``momentum`` in [0, 1],
      each of ``betas`` in [0, 1);
    * ``model.data_preprocessor`` ``mean`` finite, ``std`` finite and > 0
      (a zero std makes every input infinite: every step is skipped);
    * ``randomness.seed`` an integer >= 0 (or None);
    * the data loaders' ``batch_size`` >= 1 and ``num_workers`` >= 0
      integers.

    Raises:
        ValueError: naming the key, the value and what was expected.
    """
    from iabev_plugin.utils.validation import check_integer, check_number
    check_train_schedule(cfg)
    for prefix, wrapper in _optim_wrappers(cfg).items():
        clip = wrapper.get('clip_grad')
        if isinstance(clip, dict):
            if 'max_norm' in clip:
                number = check_number(clip['max_norm'],
                                      f'{prefix}.clip_grad.max_norm')
                if number <= 0:
                    raise ValueError(f'{prefix}.clip_grad.max_norm: expected a '
                                     f'number > 0, got {clip["max_norm"]!r} (a '
                                     'negative norm flips every gradient; '
                                     'clip_grad=None turns clipping off)')
            if 'norm_type' in clip and clip['norm_type'] != 'inf':
                if check_number(clip['norm_type'],
                                f'{prefix}.clip_grad.norm_type') <= 0:
                    raise ValueError(f'{prefix}.clip_grad.norm_type: expected '
                                     f'a number > 0, got {clip["norm_type"]!r}')
        elif clip is not None:
            raise ValueError(f'{prefix}.clip_grad: expected a dict (e.g. '
                             f'dict(max_norm=35)) or None, got {clip!r}')
        optimizer = wrapper.get('optimizer') or {}
        if not isinstance(optimizer, dict):
            continue
        for key, (low, high) in _OPTIMIZER_RANGES.items():
            if key in optimizer:
                check_number(optimizer[key], f'{prefix}.optimizer.{key}',
                             low=low, high=high)
        if 'betas' in optimizer:
            betas = optimizer['betas']
            if not isinstance(betas, (list, tuple)) or len(betas) != 2:
                raise ValueError(f'{prefix}.optimizer.betas: expected two '
                                 f'numbers in [0, 1), got {betas!r}')
            for i, beta in enumerate(betas):
                if check_number(beta, f'{prefix}.optimizer.betas[{i}]',
                                low=0.0) >= 1:
                    raise ValueError(f'{prefix}.optimizer.betas[{i}]: '
                                     f'expected a number in [0, 1), got '
                                     f'{beta!r}')
    preprocessor = (cfg.get('model') or {}).get('data_preprocessor')
    if isinstance(preprocessor, dict):
        for key in ('mean', 'std'):
            if preprocessor.get(key) is None:
                continue
            values = preprocessor[key]
            where = f'model.data_preprocessor.{key}'
            if not isinstance(values, (list, tuple)):
                values = [values]
            for i, v in enumerate(values):
                number = check_number(v, f'{where}[{i}]')
                if key == 'std' and number <= 0:
                    raise ValueError(f'{where}[{i}]: expected a number > 0 '
                                     f'(images are divided by it), got {v!r}')
    randomness = cfg.get('randomness')
    if isinstance(randomness, dict) and randomness.get('seed') is not None:
        check_integer(randomness['seed'], 'randomness.seed', low=0)
    for loader in ('train_dataloader', 'val_dataloader', 'test_dataloader'):
        loader_cfg = cfg.get(loader)
        if not isinstance(loader_cfg, dict):
            continue
        for key, low in _LOADER_INTEGERS.items():
            if key in loader_cfg:
                check_integer(loader_cfg[key], f'{loader}.{key}', low=low)


def ensure_guard_hook(cfg: Config) -> None:
    """Add ``NonFiniteGuardHook`` (default arguments) to a config whose
    ``custom_hooks`` lack it, so that no run trains on after a NaN loss."""
    hooks = list(cfg.get('custom_hooks') or [])
    names = {h.get('type') for h in hooks if isinstance(h, dict)}
    if not names & {'NonFiniteGuardHook', 'iabev.NonFiniteGuardHook'}:
        hooks.append(dict(type='iabev.NonFiniteGuardHook'))
        cfg.custom_hooks = hooks


# What Python says when a constructor is called with arguments it does not
# take / without ones it needs: in a Runner build, that is a config mistake.
_ARGUMENT_ERRORS = ('unexpected keyword argument', 'required positional argument',
                    'required keyword-only argument')


def build_runner(cfg: Config):
    """:class:`~iabev_plugin.engine.CheckedRunner` of a config: checked
    checkpoint loading (``cfg.load_strict``, default True), the non-finite
    loss guard, the work dir checked, and a wrong module argument in the
    config (a typo such as ``mid_chanels``) reported as a KeyError naming
    it.  The console shows one progress bar per run and pass
    (:mod:`iabev_plugin.engine.console`)."""
    from iabev_plugin.engine.console import (add_progress_hook,
                                             close_bars_on_error)
    from iabev_plugin.engine.runner import CheckedRunner
    from iabev_plugin.utils.validation import check_output_dir
    check_output_dir(cfg.work_dir, 'work dir')
    check_config_values(cfg)
    ensure_guard_hook(cfg)
    add_progress_hook(cfg)
    try:
        runner = CheckedRunner.from_cfg(cfg)
    except TypeError as err:
        if any(pattern in str(err) for pattern in _ARGUMENT_ERRORS):
            raise KeyError(f'config: {err}') from err
        raise
    close_bars_on_error(runner)
    return runner
