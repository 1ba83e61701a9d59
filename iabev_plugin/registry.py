"""mmengine child registries of the ``iabev`` scope.

Every module of the package registers itself into one of these.  Their parents are
mmengine's root registries, so a config with ``default_scope='iabev'`` finds our
modules directly, and a config of any other scope reaches them with
``type='iabev.Name'`` once ``custom_imports=dict(imports=['iabev_plugin'])`` has
imported the package.  ``locations`` lets mmengine import the defining modules on
demand (``Registry.import_from_location``) when the scope is first used.
"""
from mmengine.registry import DATA_SAMPLERS as MMENGINE_DATA_SAMPLERS
from mmengine.registry import FUNCTIONS as MMENGINE_FUNCTIONS
from mmengine.registry import LOG_PROCESSORS as MMENGINE_LOG_PROCESSORS
from mmengine.registry import RUNNERS as MMENGINE_RUNNERS
from mmengine.registry import DATASETS as MMENGINE_DATASETS
from mmengine.registry import EVALUATOR as MMENGINE_EVALUATOR
from mmengine.registry import HOOKS as MMENGINE_HOOKS
from mmengine.registry import LOOPS as MMENGINE_LOOPS
from mmengine.registry import METRICS as MMENGINE_METRICS
from mmengine.registry import MODEL_WRAPPERS as MMENGINE_MODEL_WRAPPERS
from mmengine.registry import MODELS as MMENGINE_MODELS
from mmengine.registry import OPTIM_WRAPPERS as MMENGINE_OPTIM_WRAPPERS
from mmengine.registry import \
    OPTIM_WRAPPER_CONSTRUCTORS as MMENGINE_OPTIM_WRAPPER_CONSTRUCTORS
from mmengine.registry import OPTIMIZERS as MMENGINE_OPTIMIZERS
from mmengine.registry import PARAM_SCHEDULERS as MMENGINE_PARAM_SCHEDULERS
from mmengine.registry import TASK_UTILS as MMENGINE_TASK_UTILS
from mmengine.registry import TRANSFORMS as MMENGINE_TRANSFORMS
from mmengine.registry import VISBACKENDS as MMENGINE_VISBACKENDS
from mmengine.registry import VISUALIZERS as MMENGINE_VISUALIZERS
from mmengine.registry import WEIGHT_INITIALIZERS as MMENGINE_WEIGHT_INITIALIZERS
from mmengine.registry import Registry

SCOPE = 'iabev'

MODELS = Registry('model', parent=MMENGINE_MODELS, scope=SCOPE,
                  locations=['iabev_plugin.models'])
DATASETS = Registry('dataset', parent=MMENGINE_DATASETS, scope=SCOPE,
                    locations=['iabev_plugin.datasets'])
DATA_SAMPLERS = Registry('data sampler', parent=MMENGINE_DATA_SAMPLERS,
                         scope=SCOPE, locations=['iabev_plugin.datasets'])
TRANSFORMS = Registry('transform', parent=MMENGINE_TRANSFORMS, scope=SCOPE,
                      locations=['iabev_plugin.datasets.transforms'])
METRICS = Registry('metric', parent=MMENGINE_METRICS, scope=SCOPE,
                   locations=['iabev_plugin.evaluation'])
EVALUATOR = Registry('evaluator', parent=MMENGINE_EVALUATOR, scope=SCOPE,
                     locations=['iabev_plugin.evaluation'])
HOOKS = Registry('hook', parent=MMENGINE_HOOKS, scope=SCOPE,
                 locations=['iabev_plugin.engine'])
LOOPS = Registry('loop', parent=MMENGINE_LOOPS, scope=SCOPE,
                 locations=['iabev_plugin.engine'])
TASK_UTILS = Registry('task util', parent=MMENGINE_TASK_UTILS, scope=SCOPE,
                      locations=['iabev_plugin.models'])
MODEL_WRAPPERS = Registry('model_wrapper', parent=MMENGINE_MODEL_WRAPPERS,
                          scope=SCOPE, locations=['iabev_plugin.models'])
OPTIM_WRAPPERS = Registry('optim_wrapper', parent=MMENGINE_OPTIM_WRAPPERS,
                          scope=SCOPE, locations=['iabev_plugin.engine'])
PARAM_SCHEDULERS = Registry('parameter scheduler',
                            parent=MMENGINE_PARAM_SCHEDULERS, scope=SCOPE,
                            locations=['iabev_plugin.engine'])
OPTIMIZERS = Registry('optimizer', parent=MMENGINE_OPTIMIZERS, scope=SCOPE,
                      locations=['iabev_plugin.engine'])
OPTIM_WRAPPER_CONSTRUCTORS = Registry(
    'optimizer wrapper constructor', parent=MMENGINE_OPTIM_WRAPPER_CONSTRUCTORS,
    scope=SCOPE, locations=['iabev_plugin.engine'])
WEIGHT_INITIALIZERS = Registry('weight initializer',
                               parent=MMENGINE_WEIGHT_INITIALIZERS, scope=SCOPE,
                               locations=['iabev_plugin.models'])
LOG_PROCESSORS = Registry('log_processor', parent=MMENGINE_LOG_PROCESSORS,
                          scope=SCOPE, locations=['iabev_plugin.engine'])
RUNNERS = Registry('runner', parent=MMENGINE_RUNNERS, scope=SCOPE,
                   locations=['iabev_plugin.engine'])
FUNCTIONS = Registry('function', parent=MMENGINE_FUNCTIONS, scope=SCOPE,
                     locations=['iabev_plugin.datasets'])
VISUALIZERS = Registry('visualizer', parent=MMENGINE_VISUALIZERS, scope=SCOPE,
                       locations=['iabev_plugin.visualization'])
VISBACKENDS = Registry('vis_backend', parent=MMENGINE_VISBACKENDS, scope=SCOPE,
                       locations=['iabev_plugin.visualization'])

# mmengine finds a scope's registries by importing ``<scope>.registry``
# (``Registry.switch_scope_and_registry``); our scope is ``iabev`` but the
# package is ``iabev_plugin``, so expose this module under that name too.
# Without it every build in the ``iabev`` scope logs "Failed to import
# `iabev.registry`" and falls back to the root registries' lookup.
import sys as _sys  # noqa: E402
import types as _types  # noqa: E402

if SCOPE not in _sys.modules:
    _alias = _types.ModuleType(SCOPE, f'alias of {__package__} for mmengine')
    _alias.registry = _sys.modules[__name__]
    _alias.__path__ = []  # a package, so ``import iabev.registry`` resolves
    _sys.modules[SCOPE] = _alias
    _sys.modules[f'{SCOPE}.registry'] = _sys.modules[__name__]


# ------------------------------------------------------------------ scopes --
# A component of ours builds its children in scope ``iabev`` whatever the
# caller's default scope is (an mmdet3d config runs under 'mmdet3d', where an
# unscoped ``type='DepthNet'`` would not resolve).  A child that is not ours
# (``type='mmdet3d.X'``, ``_scope_='mmdet3d'``, or an unscoped name that only
# the caller's scope knows) is built in its own scope, so that *its* unscoped
# children resolve there.  ``_FOREIGN_SCOPE`` remembers the nearest caller
# scope that is not ours while our components build nested children.
from contextvars import ContextVar  # noqa: E402
from importlib import import_module  # noqa: E402
from typing import Any, Optional  # noqa: E402

from mmengine.registry import DefaultScope  # noqa: E402

_FOREIGN_SCOPE: ContextVar[Optional[str]] = ContextVar('iabev_foreign_scope',
                                                       default=None)


def _current_scope() -> Optional[str]:
    current = DefaultScope.get_current_instance()
    return None if current is None else current.scope_name


def _scope_registry(registry: Registry, scope: str) -> Optional[Registry]:
    """The registry of ``scope`` in ``registry``'s tree (None if absent),
    importing ``<scope>.registry`` first as mmengine does."""
    root = registry._get_root_registry()
    found = root._search_child(scope)
    if found is None:
        try:
            import_module(f'{scope}.registry')
        except Exception:  # noqa: BLE001  (not a package with a registry)
            return None
        found = root._search_child(scope)
    return found


def resolve_scope(registry: Registry, obj_type: Any,
                  fallback: Optional[str] = None) -> str:
    """The scope in which a child of type ``obj_type`` is built.

    * a class or callable: ours;
    * ``'scope.Name'`` with ``scope`` a registry scope of the tree: ``scope``;
    * ``'Name'`` known to our registry or its ancestors (mmengine's root):
      ours;
    * otherwise ``'Name'`` known to the ``fallback`` scope's registry:
      ``fallback`` (the caller's scope, e.g. SPM wrapping a foreign depth net).

    Raises:
        KeyError: ``Name`` is in neither scope.
    """
    if not isinstance(obj_type, str):
        return SCOPE
    prefix, name = Registry.split_scope_key(obj_type)
    if prefix is not None and _scope_registry(registry, prefix) is not None:
        return prefix
    if registry.get(obj_type) is not None:
        return SCOPE
    if fallback is not None and fallback != SCOPE:
        other = _scope_registry(registry, fallback)
        if other is not None and other.get(obj_type) is not None:
            return fallback
    where = f'the {SCOPE}::{registry.name} registry'
    if fallback is not None and fallback != SCOPE:
        where += f' nor in the {fallback}::{registry.name} registry'
    raise KeyError(f'{obj_type} is not in {where}; register it, or name its '
                   f"scope ('<scope>.{name}' or _scope_='<scope>')")


def build_in_scope(registry: Registry, cfg: dict,
                   default_args: Optional[dict] = None) -> Any:
    """Build a child of one of our components from ``cfg`` with ``registry``
    (one of this module's registries), under the scope of :func:`resolve_scope`.

    This is what every ``__init__`` of the package uses instead of
    ``registry.build(cfg)``: mmengine's plain build resolves an unscoped
    ``type`` in the caller's *default* scope, which inside an mmdet3d config
    is ``'mmdet3d'``.  An explicit ``_scope_`` in ``cfg`` is kept (mmengine's
    rule).  The caller's scope stays the fallback for the whole nested build.
    """
    if not isinstance(cfg, dict):
        raise TypeError(f'cfg: expected a config dict, got {type(cfg).__name__}')
    current = _current_scope()
    fallback = current if current not in (None, SCOPE) else _FOREIGN_SCOPE.get()
    args = dict(cfg)
    if '_scope_' not in args:
        obj_type = args.get('type', (default_args or {}).get('type'))
        if obj_type is None:
            raise KeyError(f'cfg: expected a "type" key, got {cfg}')
        args['_scope_'] = resolve_scope(registry, obj_type, fallback)
    token = _FOREIGN_SCOPE.set(fallback)
    try:
        return registry.build(args, default_args=default_args)
    finally:
        _FOREIGN_SCOPE.reset(token)


def build_model(cfg: dict, default_args: Optional[dict] = None) -> Any:
    """:func:`build_in_scope` with :data:`MODELS`."""
    return build_in_scope(MODELS, cfg, default_args)


def build_task_util(cfg: dict, default_args: Optional[dict] = None) -> Any:
    """:func:`build_in_scope` with :data:`TASK_UTILS`."""
    return build_in_scope(TASK_UTILS, cfg, default_args)
