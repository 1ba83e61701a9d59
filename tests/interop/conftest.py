"""mmdet3d interop tests: skipped without mmdet3d.

mmdet3d 1.4.0 imports ``mmcv.ops`` at module level, and mmcv-lite has no
compiled ``mmcv._ext``.  The tests use what a user uses: the package's opt-in
:mod:`iabev_plugin.compat.mmcv_lite`, imported here once mmcv / mmdet /
mmdet3d are installed (with a full, compiled mmcv it does nothing).  Nothing
is stood in by the test suite itself.
"""
import importlib.util

INSTALL_HINT = ('make install-mmdet3d (pure wheels: mmcv-lite 2.1.0, mmdet 3.3.0, '
                'mmdet3d 1.4.0, --no-deps)')
MISSING = [m for m in ('mmcv', 'mmdet', 'mmdet3d')
           if importlib.util.find_spec(m) is None]

if not MISSING:
    import iabev_plugin.compat.mmcv_lite  # noqa: F401  (the package's module)
