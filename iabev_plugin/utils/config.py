"""Loading a config and building its runner: what the train / test / browse
commands, the demo and the benchmarks share."""
from __future__ import annotations

import difflib
import inspect
import os.path as osp
from typing import Any, Dict, Optional, Set

from mmengine.config import Config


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
    if not osp.isfile(path):
        raise FileNotFoundError(f'config file {path!r} does not exist')
    cfg = Config.fromfile(path)
    check_overrides(cfg, options)
    if options:
        cfg.merge_from_dict(options)
    if work_dir is not None:
        cfg.work_dir = work_dir
    elif cfg.get('work_dir') is None:
        cfg.work_dir = osp.join('work_dirs', osp.splitext(osp.basename(path))[0])
    return cfg


# What Python says when a constructor is called with arguments it does not
# take / without ones it needs: in a Runner build, that is a config mistake.
_ARGUMENT_ERRORS = ('unexpected keyword argument', 'required positional argument',
                    'required keyword-only argument')


def build_runner(cfg: Config):
    """``Runner.from_cfg`` that reports a wrong module argument in the config
    (a typo such as ``mid_chanels``) as a KeyError naming it."""
    from mmengine.runner import Runner
    try:
        return Runner.from_cfg(cfg)
    except TypeError as err:
        if any(pattern in str(err) for pattern in _ARGUMENT_ERRORS):
            raise KeyError(f'config: {err}') from err
        raise
