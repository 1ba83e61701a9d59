"""The configs shipped with the package, OpenMMLab's ``.mim`` convention.

``iabev_plugin/.mim/configs`` is the repository's ``configs/`` (a symlink in
the repository, copied into a wheel) and ``iabev_plugin/.mim/model-index.yml``
lists the methods' ``metafile.yml``.  Importing the package
(:func:`enable_iabev_config_scope`) makes

* ``_base_ = ['iabev::iabev/iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py']``
  resolve from any directory (mmengine's ``scope::path`` bases);
* ``iabev train / test / demo CONFIG`` accept ``iabev::REL``, and a
  ``configs/REL`` path that does not exist where they run is looked up in
  the packaged configs (so the commands' defaults work outside the
  repository).
"""
from __future__ import annotations

import os
import os.path as osp
from typing import Optional

SCOPE = 'iabev'
PACKAGE = 'iabev_plugin'
PACKAGE_DIR = osp.dirname(osp.dirname(osp.abspath(__file__)))
MIM_DIR = osp.join(PACKAGE_DIR, '.mim')
CONFIG_ROOT = osp.join(MIM_DIR, 'configs')


def packaged_config(rel: str) -> str:
    """Absolute path of packaged config ``rel`` (e.g. ``'iabev/x.py'``).

    Raises:
        FileNotFoundError: no such packaged config (names the folder).
    """
    path = osp.join(CONFIG_ROOT, rel)
    if not osp.isfile(path):
        raise FileNotFoundError(
            f'config {SCOPE}::{rel}: no such packaged config in '
            f'{CONFIG_ROOT}')
    return path


def resolve_config_path(path: str) -> str:
    """``iabev::REL`` -> the packaged file; ``configs/REL`` that does not
    exist here but is packaged -> the packaged file; anything else as given
    (the caller reports a missing file)."""
    if path.startswith(f'{SCOPE}::'):
        return packaged_config(path[len(SCOPE) + 2:])
    if osp.exists(path):
        return path
    norm = path.replace(os.sep, '/')
    if norm.startswith('configs/') and \
            osp.isfile(osp.join(CONFIG_ROOT, norm[len('configs/'):])):
        return osp.join(CONFIG_ROOT, norm[len('configs/'):])
    return path


def _installed_path(original):
    """mmengine's ``get_installed_path``, except for this package: mmengine
    joins the distribution's location with the module name, which is wrong
    for an editable install or a PYTHONPATH checkout; the imported
    package's own folder is always right."""
    def get_installed_path(package: str) -> str:
        if package == PACKAGE:
            return PACKAGE_DIR
        return original(package)
    get_installed_path.iabev_wrapped = True
    return get_installed_path


def enable_iabev_config_scope(config_module: Optional[object] = None) -> None:
    """Let mmengine resolve ``iabev::`` config bases; idempotent."""
    import mmengine.config.config as mm_config
    from mmengine.config.utils import MODULE2PACKAGE
    MODULE2PACKAGE.setdefault(SCOPE, PACKAGE)
    module = config_module or mm_config
    if not getattr(module.get_installed_path, 'iabev_wrapped', False):
        module.get_installed_path = _installed_path(module.get_installed_path)
