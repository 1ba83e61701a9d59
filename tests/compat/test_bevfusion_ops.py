"""iabev_plugin.compat.bevfusion_ops: stand-ins for BEVFusion's unbuilt
extension modules, used only where the compiled module is missing.

BEVFusion's project files are not needed: a package tree of the same names
(``projects.BEVFusion.bevfusion.ops.*``) is written here, whose
``__init__`` imports the extension the way BEVFusion's does."""
import importlib
import sys

import pytest

from iabev_plugin.compat import bevfusion_ops

BEV_POOL = 'projects.BEVFusion.bevfusion.ops.bev_pool.bev_pool_ext'
VOXEL = 'projects.BEVFusion.bevfusion.ops.voxel.voxel_layer'


@pytest.fixture
def tree(tmp_path, monkeypatch):
    """``projects/BEVFusion/bevfusion/ops/{bev_pool,voxel}`` packages that
    import their extension module; cleaned out of sys.modules after."""
    ops = tmp_path / 'projects' / 'BEVFusion' / 'bevfusion' / 'ops'
    for pkg, ext in (('bev_pool', 'bev_pool_ext'), ('voxel', 'voxel_layer')):
        (ops / pkg).mkdir(parents=True)
        (ops / pkg / '__init__.py').write_text(f'from . import {ext}\n')
    for part in (ops.parents[2], ops.parents[1], ops.parents[0], ops):
        (part / '__init__.py').touch()
    monkeypatch.syspath_prepend(str(tmp_path))
    yield ops
    for name in [n for n in sys.modules if n.startswith('projects')]:
        del sys.modules[name]


def test_a_missing_extension_is_stood_in_and_raises_by_name(tree):
    pool = importlib.import_module(BEV_POOL)
    voxel = importlib.import_module(VOXEL)
    assert bevfusion_ops.is_stand_in(BEV_POOL)
    assert bevfusion_ops.is_stand_in(VOXEL)
    with pytest.raises(bevfusion_ops.BEVFusionOpUnavailable,
                       match=r'voxel_layer\.hard_voxelize is a compiled op .*'
                             r'voxelisation.*setup\.py develop'):
        voxel.hard_voxelize(1, 2)
    with pytest.raises(bevfusion_ops.BEVFusionOpUnavailable,
                       match=r'bev_pool_ext\.bev_pool_forward .*BEV pooling'):
        pool.bev_pool_forward()
    assert bevfusion_ops.requested_ops(VOXEL) == [f'{VOXEL}.hard_voxelize']


def test_a_built_extension_is_the_one_imported(tree):
    # a module file of that name (as a built .so would be) wins: the stand-in
    # finder is consulted last
    (tree / 'voxel' / 'voxel_layer.py').write_text('REAL = True\n')
    voxel = importlib.import_module(VOXEL)
    assert getattr(voxel, 'REAL', False)
    assert not bevfusion_ops.is_stand_in(VOXEL)
    assert bevfusion_ops.is_stand_in(
        importlib.import_module(BEV_POOL).__name__)


def test_other_names_are_not_stood_in(tree):
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module('projects.BEVFusion.bevfusion.ops.voxel.other')
    bevfusion_ops.install()                       # idempotent
    assert sum(getattr(f, 'IS_BEVFUSION_STAND_IN', False)
               for f in sys.meta_path) == 1
