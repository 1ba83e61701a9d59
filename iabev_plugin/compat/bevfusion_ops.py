"""mmdetection3d's BEVFusion project without its compiled extension modules.

``projects/BEVFusion/bevfusion/ops`` imports two C++/CUDA extensions that
``python projects/BEVFusion/setup.py develop`` builds inside an mmdetection3d
checkout: ``ops.bev_pool.bev_pool_ext`` (BEVFusion's own BEV pooling, used by
its ``DepthLSSTransform`` / ``LSSTransform``) and ``ops.voxel.voxel_layer``
(voxelisation and dynamic scatter of the LiDAR branch).  Without them
``import projects.BEVFusion.bevfusion`` dies with ``ImportError: cannot
import name 'bev_pool_ext'``, so not even the camera branch with our pure
PyTorch :class:`~iabev_plugin.models.view_transformers.BEVFusionViewTransform`
can be built.

Importing this module (opt-in; ``import iabev_plugin`` never does) installs
the mmcv-lite stand-in (:mod:`iabev_plugin.compat.mmcv_lite`) and appends an
import finder to ``sys.meta_path`` for exactly those two module names.  It
is consulted *last*: a compiled extension that is there is always the one
imported.  When it is missing, the stand-in module answers every attribute
with a function that, when *called*, raises :class:`BEVFusionOpUnavailable`
naming the op and how to build it.  List it before BEVFusion in a config::

    custom_imports = dict(imports=['iabev_plugin.compat.bevfusion_ops',
                                   'projects.BEVFusion.bevfusion',
                                   'iabev_plugin'],
                          allow_failed_imports=False)
"""
from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
import types
from typing import Dict, List, Optional, Set

from iabev_plugin.compat import mmcv_lite  # noqa: F401  (mmdet3d imports)

# extension module -> what it computes (for the error message)
EXT_MODULES: Dict[str, str] = {
    'projects.BEVFusion.bevfusion.ops.bev_pool.bev_pool_ext':
        "BEVFusion's BEV pooling (DepthLSSTransform / LSSTransform)",
    'projects.BEVFusion.bevfusion.ops.voxel.voxel_layer':
        "BEVFusion's voxelisation / dynamic scatter (the LiDAR branch)",
}
BUILD_HINT = ('build it in the mmdetection3d checkout with `python '
              'projects/BEVFusion/setup.py develop` (a C++ compiler; CUDA for '
              'bev_pool)')

__all__ = ['BEVFusionOpUnavailable', 'EXT_MODULES', 'install',
           'is_stand_in', 'requested_ops']


class BEVFusionOpUnavailable(RuntimeError):
    """A compiled op of BEVFusion's extension modules was called, but the
    extension is not built (only this module's stand-in is there)."""


def _unavailable_op(module: str, name: str):
    def op(*args, **kwargs):
        raise BEVFusionOpUnavailable(
            f'{module}.{name} is a compiled op of {EXT_MODULES[module]}, and '
            'that extension module is not built (it is stood in by '
            'iabev_plugin.compat.bevfusion_ops so that BEVFusion imports); '
            f'{BUILD_HINT}, or configure a module that does not need it '
            '(iabev.BEVFusionViewTransform is pure PyTorch)')

    op.__name__ = op.__qualname__ = name
    op.__doc__ = f'Stand-in for the compiled op {module}.{name}: raises.'
    return op


class _StandInLoader(importlib.abc.Loader):
    def create_module(self, spec):
        module = types.ModuleType(
            spec.name, 'stand-in for a compiled BEVFusion extension '
            '(iabev_plugin.compat.bevfusion_ops): every op raises when '
            'called')
        requested: Set[str] = set()

        def __getattr__(name: str):
            if name.startswith('__'):
                raise AttributeError(name)
            op = _unavailable_op(spec.name, name)
            setattr(module, name, op)
            requested.add(name)
            return op

        module.__getattr__ = __getattr__
        module.IS_STAND_IN = True
        module.REQUESTED_OPS = requested
        return module

    def exec_module(self, module):
        pass


class _StandInFinder(importlib.abc.MetaPathFinder):
    """Finds the two extension names only; last on ``sys.meta_path``, so
    only where no real (compiled) module was found."""

    IS_BEVFUSION_STAND_IN = True

    def find_spec(self, fullname, path, target=None):
        if fullname not in EXT_MODULES:
            return None
        return importlib.machinery.ModuleSpec(fullname, _StandInLoader())


def install() -> None:
    """Append the finder to ``sys.meta_path`` (idempotent)."""
    if not any(getattr(f, 'IS_BEVFUSION_STAND_IN', False)
               for f in sys.meta_path):
        sys.meta_path.append(_StandInFinder())


def is_stand_in(name: str) -> bool:
    """Whether the imported module ``name`` is this module's stand-in."""
    return bool(getattr(sys.modules.get(name), 'IS_STAND_IN', False))


def requested_ops(name: Optional[str] = None) -> List[str]:
    """``module.op`` of every op looked up on the stand-ins so far."""
    names = [name] if name else list(EXT_MODULES)
    return sorted(f'{n}.{op}' for n in names if is_stand_in(n)
                  for op in sys.modules[n].REQUESTED_OPS)


install()
