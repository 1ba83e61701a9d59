"""Nested builds of our components under a foreign default scope.

A fake foreign project (scope ``foreignscope``, a child of mmengine's root
registries, as mmdet3d's are) is registered here, so these tests need no
mmdet3d.  Under ``default_scope='foreignscope'`` a component of ours must
build its children in scope ``iabev``: unscoped children, fully scoped
children, a child of the foreign scope itself (SPM wrapping a foreign depth
net, whose own unscoped children resolve in the foreign scope), and the whole
IA-BEV detector with its data preprocessor.  Every model built under the
foreign scope is compared number for number with the same config built under
``iabev``.
"""
import sys
import types
from pathlib import Path

import pytest
import torch
import torch.nn as nn
from mmengine.config import Config
from mmengine.registry import DATASETS as MMENGINE_DATASETS
from mmengine.registry import MODELS as MMENGINE_MODELS
from mmengine.registry import TRANSFORMS as MMENGINE_TRANSFORMS
from mmengine.registry import DefaultScope, Registry

import iabev_plugin  # noqa: F401  (what custom_imports=['iabev_plugin'] does)
from iabev_plugin.models.data_preprocessors import BEVDataPreprocessor
from iabev_plugin.models.depth import DepthNet, StructuralPriorsDepthNet
from iabev_plugin.models.detectors import IABEV
from iabev_plugin.registry import MODELS, build_model, resolve_scope

FOREIGN = 'foreignscope'
REPO = Path(__file__).resolve().parents[2]
TINY_IABEV = REPO / 'configs' / 'tests' / 'iabev_tiny_synthetic.py'
NUM_BINS, MID, CTX, C_IN = 6, 8, 4, 16
BATCH, NUM_CAMS, FEAT_HW = 1, 2, (3, 5)


def depth_cfg(type_name='DepthNet', **kw):
    return dict(type=type_name, in_channels=C_IN, mid_channels=MID,
                context_channels=CTX, depth_channels=NUM_BINS, **kw)


def spm_cfg(child):
    return dict(type='iabev.StructuralPriorsDepthNet', depth_net=child,
                num_groups=3, decoder_mode='category')


# ------------------------------------------------------- the foreign scope --
class ForeignBlock(nn.Module):
    """A module only the foreign scope knows (a foreign net's child)."""

    def __init__(self, channels: int):
        super().__init__()
        self.scale = nn.Parameter(torch.full((channels,), 2.0))

    def forward(self, x):
        return x * self.scale[:, None, None]


class ForeignDepthNet(DepthNet):
    """A foreign depth net with SPM's interface; builds an unscoped child of
    its own scope with its own registry (as mmdet3d modules do)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.block = FOREIGN_MODELS[0].build(
            dict(type='ForeignBlock', channels=self.context_channels))

    def forward_features(self, x, mlp_input):
        out = super().forward_features(x, mlp_input)
        return dict(out, context=self.block(out['context']))


class DepthNetOfForeignScope(DepthNet):
    """Registered in the foreign scope under our name ``DepthNet``."""


FOREIGN_MODELS = []


@pytest.fixture(scope='module')
def foreign():
    """The foreign scope's MODELS / DATASETS / TRANSFORMS and its
    ``foreignscope.registry`` module (all removed afterwards)."""
    models = Registry('model', parent=MMENGINE_MODELS, scope=FOREIGN)
    datasets = Registry('dataset', parent=MMENGINE_DATASETS, scope=FOREIGN)
    transforms = Registry('transform', parent=MMENGINE_TRANSFORMS,
                          scope=FOREIGN)
    models.register_module(module=ForeignBlock)
    models.register_module(module=ForeignDepthNet)
    models.register_module(name='DepthNet', module=DepthNetOfForeignScope)
    FOREIGN_MODELS.append(models)
    package = types.ModuleType(FOREIGN)
    package.registry = types.ModuleType(f'{FOREIGN}.registry')
    package.registry.MODELS = models
    package.registry.DATASETS = datasets
    package.registry.TRANSFORMS = transforms
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, FOREIGN, package)
        mp.setitem(sys.modules, f'{FOREIGN}.registry', package.registry)
        yield models
    FOREIGN_MODELS.clear()
    for root in (MMENGINE_MODELS, MMENGINE_DATASETS, MMENGINE_TRANSFORMS):
        root._children.pop(FOREIGN, None)


def build_under(scope, registry, cfg, seed=0):
    torch.manual_seed(seed)
    with DefaultScope.overwrite_default_scope(scope):
        return registry.build(cfg)


def depth_inputs(seed=1):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(BATCH * NUM_CAMS, C_IN, *FEAT_HW, generator=g)
    mlp = torch.randn(BATCH, NUM_CAMS, 27, generator=g)
    return x, mlp


def assert_same_weights(a: nn.Module, b: nn.Module):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


# ------------------------------------------------------------------- tests --
@pytest.mark.parametrize('child_type', ['DepthNet', 'iabev.DepthNet'])
def test_spm_builds_our_child_under_a_foreign_scope(foreign, child_type):
    """Unscoped and fully scoped children resolve in iabev, even though the
    foreign scope has a ``DepthNet`` of its own."""
    reference = build_under('iabev', MODELS, spm_cfg(depth_cfg()))
    spm = build_under(FOREIGN, foreign, spm_cfg(depth_cfg(child_type)))
    assert type(spm) is StructuralPriorsDepthNet
    assert type(spm.depth_net) is DepthNet       # not DepthNetOfForeignScope
    assert_same_weights(spm, reference)
    spm.eval(), reference.eval()
    x, mlp = depth_inputs()
    out, ref = spm(x, mlp), reference(x, mlp)
    assert out['depth_logits'].shape == (BATCH * NUM_CAMS, NUM_BINS, *FEAT_HW)
    torch.testing.assert_close(out['depth_logits'], ref['depth_logits'],
                               rtol=0, atol=0)


def test_spm_wraps_a_child_of_the_foreign_scope(foreign):
    """An unscoped name only the caller's scope knows is built there, and so
    are that child's own unscoped children; ``foreignscope.DepthNet`` picks
    the foreign class that shares our name."""
    for child in (depth_cfg('ForeignDepthNet'),
                  depth_cfg(f'{FOREIGN}.ForeignDepthNet')):
        spm = build_under(FOREIGN, foreign, spm_cfg(child))
        assert type(spm.depth_net) is ForeignDepthNet
        assert type(spm.depth_net.block) is ForeignBlock
        spm.eval()
        x, mlp = depth_inputs()
        plain = DepthNet.forward_features(spm.depth_net, x, mlp)['context']
        # the foreign child's context is its block's (x 2) of the trunk's
        torch.testing.assert_close(spm(x, mlp)['context'], 2.0 * plain)
    spm = build_under(FOREIGN, foreign, spm_cfg(depth_cfg(f'{FOREIGN}.DepthNet')))
    assert type(spm.depth_net) is DepthNetOfForeignScope
    # with _scope_ (mmengine's own mechanism) as well
    spm = build_under(FOREIGN, foreign,
                      spm_cfg(dict(depth_cfg('DepthNet'), _scope_=FOREIGN)))
    assert type(spm.depth_net) is DepthNetOfForeignScope


def test_unknown_child_names_both_registries(foreign):
    with pytest.raises(KeyError, match=r'NoSuchNet is not in the '
                       r'iabev::model registry nor in the '
                       r'foreignscope::model registry'):
        build_under(FOREIGN, foreign, spm_cfg(depth_cfg('NoSuchNet')))


def test_resolve_scope_rules(foreign):
    assert resolve_scope(MODELS, 'DepthNet', FOREIGN) == 'iabev'
    assert resolve_scope(MODELS, 'iabev.DepthNet', FOREIGN) == 'iabev'
    assert resolve_scope(MODELS, 'ForeignDepthNet', FOREIGN) == FOREIGN
    assert resolve_scope(MODELS, f'{FOREIGN}.DepthNet', None) == FOREIGN
    assert resolve_scope(MODELS, DepthNet, FOREIGN) == 'iabev'
    # a dotted import path is not a scope: looked up as mmengine does
    assert resolve_scope(MODELS, 'torch.nn.Identity', FOREIGN) == 'iabev'
    assert type(build_model(dict(type='torch.nn.Identity'))) is nn.Identity
    with pytest.raises(KeyError):
        resolve_scope(MODELS, 'ForeignDepthNet', None)


def tiny_iabev_cfg(depth_child=None) -> dict:
    model = Config.fromfile(str(TINY_IABEV)).model.to_dict()
    model['type'] = 'iabev.IABEV'
    if depth_child is not None:
        model['depth_net']['depth_net'] = dict(model['depth_net']['depth_net'],
                                               type=depth_child)
    return model


def test_full_iabev_builds_under_a_foreign_scope(foreign):
    """No ``_scope_`` anywhere: backbone, neck, SPM + DepthNet, parser, SBL,
    LSS, BEV encoder, CenterHead (its coder from TASK_UTILS), losses and the
    data preprocessor all resolve in iabev."""
    cfg = tiny_iabev_cfg()
    model = build_under(FOREIGN, foreign, cfg)
    reference = build_under('iabev', MODELS, dict(cfg, type='IABEV'))
    assert type(model) is IABEV
    assert type(model.data_preprocessor) is BEVDataPreprocessor
    assert type(model.depth_net.depth_net) is DepthNet
    for module in model.modules():
        assert type(module).__module__.split('.')[0] in (
            'iabev_plugin', 'torch', 'mmengine'), type(module)
    assert_same_weights(model, reference)


def test_nested_foreign_child_inside_the_full_model(foreign):
    """IABEV -> SPM (built in iabev) -> ForeignDepthNet: the caller's scope
    stays the fallback two levels down."""
    model = build_under(FOREIGN, foreign, tiny_iabev_cfg('ForeignDepthNet'))
    assert type(model.depth_net) is StructuralPriorsDepthNet
    assert type(model.depth_net.depth_net) is ForeignDepthNet
    assert type(model.depth_net.depth_net.block) is ForeignBlock


def test_dataset_pipeline_and_wrapper_resolve_in_iabev(foreign, tmp_path):
    """Our dataset builds its unscoped pipeline in iabev, and CBGS its
    unscoped dataset, under the foreign scope (lazy: nothing is read)."""
    from iabev_plugin.datasets import CBGSDataset, NuScenesTemporalDataset
    from iabev_plugin.datasets.transforms import PackTemporalInputs
    root = MMENGINE_DATASETS
    inner = dict(type='NuScenesTemporalDataset',
                 ann_file=str(tmp_path / 'missing.pkl'), lazy_init=True,
                 pipeline=[dict(type='PackTemporalInputs')])
    with DefaultScope.overwrite_default_scope(FOREIGN):
        dataset = root.build(dict(inner, type='iabev.NuScenesTemporalDataset'))
        wrapped = root.build(dict(type='iabev.CBGSDataset', dataset=inner,
                                  lazy_init=True))
    assert type(dataset) is NuScenesTemporalDataset
    assert [type(t) for t in dataset.pipeline.transforms] == [
        PackTemporalInputs]
    assert type(wrapped) is CBGSDataset
    assert type(wrapped.dataset) is NuScenesTemporalDataset
