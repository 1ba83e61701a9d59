"""mmdet3d 1.4 on mmcv-lite 2.1: a stand-in for the compiled ``mmcv._ext``.

mmdet3d 1.4.0 imports ``mmcv.ops`` at module level (``structures/bbox_3d/
base_box3d.py``, open-mmlab/mmdetection3d#3093) and so do ``mmdet3d.utils``,
``mmdet3d.engine`` and ``mmdet3d.models``; mmcv-lite has no compiled
``mmcv._ext``, so each of those imports dies with ``ModuleNotFoundError: No
module named 'mmcv._ext'`` - in mmdet3d's ``tools/train.py`` and in any
``Runner`` whose default scope is ``'mmdet3d'``.  There is no prebuilt full
mmcv 2.1 for our torch.

Importing this module (opt-in; ``import iabev_plugin`` never does) puts a
stand-in ``mmcv._ext`` into ``sys.modules`` when the real one is missing.
Every attribute mmcv asks of it is a function that, when *called*, raises
:class:`MmcvLiteOpUnavailable` naming the op and saying that mmcv-lite lacks
it; mmcv's ``load_ext`` checks pass, so every mmcv / mmdet / mmdet3d module
imports, and a compiled op fails loudly the moment it is used (rotated NMS,
rotated 3D IoU, voxelisation, sparse convolution, ...).  Nothing in
``iabev_plugin`` calls one: our models are pure PyTorch.

The stand-in's ``__spec__`` has no loader, so ``pkgutil.find_loader(
'mmcv._ext')`` stays ``None``: mmengine's ``mmcv_full_available()`` and
mmcv's ``check_ops_exist()`` keep answering ``False``, and nothing takes the
stand-in for a full mmcv.  With a full (compiled) mmcv installed, importing
this module does nothing.

Use it from an mmdet3d config::

    custom_imports = dict(imports=['iabev_plugin',
                                   'iabev_plugin.compat.mmcv_lite'],
                          allow_failed_imports=False)

or, for mmdet3d's own ``tools/train.py`` (which imports ``mmdet3d.utils``
before it reads the config), run the script through this module::

    python -m iabev_plugin.compat.mmcv_lite TOOLS/train.py CONFIG [ARGS...]
"""
from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import os
import runpy
import sys
import types
from typing import List, Optional, Set

EXT_NAME = 'mmcv._ext'
INSTALL_HINT = ('make install-mmdet3d (pure wheels: mmcv-lite 2.1.0, mmdet '
                '3.3.0, mmdet3d 1.4.0, --no-deps)')

__all__ = ['MmcvLiteOpUnavailable', 'install', 'is_stand_in', 'requested_ops',
           'EXT_NAME']


class MmcvLiteOpUnavailable(RuntimeError):
    """A compiled mmcv op was called, but only mmcv-lite is installed."""


def _unavailable_op(name: str):
    """A function standing for the compiled op ``mmcv._ext.<name>``."""

    def op(*args, **kwargs):
        raise MmcvLiteOpUnavailable(
            f'{EXT_NAME}.{name} is a compiled mmcv op, and mmcv-lite has no '
            f'compiled ops (it is stood in by iabev_plugin.compat.mmcv_lite '
            f'so that mmdet3d imports); install a full mmcv built for this '
            f'torch to use {name}, or configure a module that does not '
            f'need it')

    op.__name__ = op.__qualname__ = name
    op.__doc__ = f'Stand-in for the compiled op {EXT_NAME}.{name}: raises.'
    return op


def _make_stand_in() -> types.ModuleType:
    module = types.ModuleType(
        EXT_NAME, 'stand-in for the compiled ops mmcv-lite lacks '
        '(iabev_plugin.compat.mmcv_lite): every op raises when called')
    requested: Set[str] = set()

    def __getattr__(name: str):
        if name.startswith('__'):        # dunder probes (copy, pickle, ...)
            raise AttributeError(name)
        op = _unavailable_op(name)
        setattr(module, name, op)        # one function per name
        requested.add(name)
        return op

    module.__getattr__ = __getattr__
    # a spec without a loader: importlib.util.find_spec answers (mmengine's
    # environment report) and pkgutil.find_loader gives None (no full mmcv)
    module.__spec__ = importlib.machinery.ModuleSpec(EXT_NAME, None)
    module.IS_STAND_IN = True
    module.REQUESTED_OPS = requested
    return module


def is_stand_in(module: Optional[types.ModuleType] = None) -> bool:
    """Whether ``module`` (default: the ``mmcv._ext`` in ``sys.modules``) is
    this module's stand-in."""
    module = sys.modules.get(EXT_NAME) if module is None else module
    return bool(getattr(module, 'IS_STAND_IN', False))


def requested_ops() -> List[str]:
    """The compiled ops mmcv (or anything else) has looked up on the stand-in
    so far, sorted; empty with a real ``mmcv._ext``."""
    module = sys.modules.get(EXT_NAME)
    return sorted(getattr(module, 'REQUESTED_OPS', ())) \
        if is_stand_in(module) else []


def install() -> bool:
    """Put the stand-in ``mmcv._ext`` into ``sys.modules`` unless a real one
    imports; idempotent.

    Returns:
        True when the stand-in is in place, False when mmcv's compiled
        extension is real.

    Raises:
        ImportError: mmcv is not installed at all.
    """
    if is_stand_in():
        return True
    if importlib.util.find_spec('mmcv') is None:
        raise ImportError(f'iabev_plugin.compat.mmcv_lite: mmcv is not '
                          f'installed; {INSTALL_HINT}')
    try:
        importlib.import_module(EXT_NAME)
        return False                      # a full mmcv: nothing to stand in
    except ModuleNotFoundError as exc:
        if exc.name != EXT_NAME:          # something else is missing
            raise
    sys.modules[EXT_NAME] = _make_stand_in()
    import mmcv
    mmcv._ext = sys.modules[EXT_NAME]     # ``from mmcv import _ext`` works too
    return True


STAND_IN = install()


def main(argv: Optional[List[str]] = None) -> int:
    """``python -m iabev_plugin.compat.mmcv_lite SCRIPT [ARGS...]``: run
    ``SCRIPT`` (e.g. mmdet3d's ``tools/train.py``) as ``__main__`` with the
    stand-in in place, ``sys.argv`` = ``[SCRIPT, ARGS...]``."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ('-h', '--help'):
        print(__doc__.strip().splitlines()[0])
        print('usage: python -m iabev_plugin.compat.mmcv_lite SCRIPT '
              '[ARGS...]')
        return 0 if argv else 2
    script = argv[0]
    if not os.path.isfile(script):
        print(f'error: script {script!r} does not exist', file=sys.stderr)
        return 2
    sys.argv = list(argv)
    # the script reads the config before it imports iabev_plugin: let
    # `iabev::` bases resolve
    from iabev_plugin.utils.packaged_configs import enable_iabev_config_scope
    enable_iabev_config_scope()
    # as ``python SCRIPT`` would: the script's folder first on the path
    sys.path.insert(0, os.path.dirname(os.path.abspath(script)))
    runpy.run_path(script, run_name='__main__')
    return 0


if __name__ == '__main__':
    sys.exit(main())
