"""mmdet3d interop tests: skipped without mmdet3d; the ``mmcv._ext`` stand-in.

mmdet3d 1.4.0 imports ``mmcv.ops`` at module level (``structures/bbox_3d/
base_box3d.py``, open-mmlab/mmdetection3d#3093), and mmcv-lite has no compiled
``mmcv._ext``.  When it is missing, this conftest (and nothing in the package)
puts a stand-in module in ``sys.modules`` while it imports the mmcv / mmdet /
mmdet3d modules the tests use: every attribute is a function that raises
:class:`CompiledOpUnavailable` when called, so mmcv's ``load_ext`` checks pass,
everything imports, and a compiled op fails loudly the moment it is used.
Then the stand-in leaves ``sys.modules`` again (the imported ops keep their
reference), so nothing else in the session - mmengine's
``mmcv_full_available()`` above all - ever sees a fake ``mmcv._ext``.  With a
full (compiled) mmcv installed, the real extension is used and no stand-in is
made.
"""
import importlib
import importlib.machinery
import importlib.util
import sys
import types

INSTALL_HINT = ('make install-mmdet3d (pure wheels: mmcv-lite 2.1.0, mmdet 3.3.0, '
                'mmdet3d 1.4.0, --no-deps)')
MISSING = [m for m in ('mmcv', 'mmdet', 'mmdet3d')
           if importlib.util.find_spec(m) is None]


class CompiledOpUnavailable(RuntimeError):
    """A compiled mmcv op was called, but mmcv._ext is the test stand-in."""


def _stand_in() -> types.ModuleType:
    module = types.ModuleType('mmcv._ext', 'test stand-in for the compiled '
                              'ops mmcv-lite lacks (tests/interop/conftest.py)')

    def __getattr__(name):
        if name.startswith('__'):
            raise AttributeError(name)

        def op(*args, **kwargs):
            raise CompiledOpUnavailable(
                f'mmcv._ext.{name} is a compiled op; mmcv-lite has none '
                f'(this is the tests\' stand-in)')
        op.__name__ = op.__qualname__ = name
        return op

    module.__getattr__ = __getattr__
    # a spec, so that importlib.util.find_spec('mmcv._ext') (mmengine's
    # environment report in every Runner) answers instead of raising
    module.__spec__ = importlib.machinery.ModuleSpec('mmcv._ext', None)
    module.IS_STAND_IN = True
    return module


# everything the interop tests import or build lazily (registry locations)
PRELOAD = ('mmcv.ops', 'mmdet.models', 'mmdet3d.structures', 'mmdet3d.models',
           'mmdet3d.datasets')
if not MISSING:
    try:
        importlib.import_module('mmcv._ext')
    except ImportError:
        sys.modules['mmcv._ext'] = _stand_in()
        try:
            for name in PRELOAD:
                importlib.import_module(name)
        finally:
            del sys.modules['mmcv._ext']

