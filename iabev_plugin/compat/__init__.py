"""Opt-in compatibility modules for running inside other OpenMMLab packages.

Nothing here is imported by ``import iabev_plugin``: each module changes the
interpreter's view of a third-party package and is named explicitly by the
user who wants that, e.g. in an mmdet3d config::

    custom_imports = dict(imports=['iabev_plugin',
                                   'iabev_plugin.compat.mmcv_lite'],
                          allow_failed_imports=False)

* :mod:`iabev_plugin.compat.mmcv_lite`: mmdet3d 1.4 on mmcv-lite 2.1 (no
  compiled ``mmcv._ext``).
"""
