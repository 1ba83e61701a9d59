"""The package's layers: every import of ``iabev_plugin`` runs downwards
(docs/architecture.md, "Layers"), except the arrows listed here with their
reason.  Found by parsing every module's imports (function-local ones too)."""
import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / 'iabev_plugin'
# bottom (0) to top (3); one rank may not import the same rank's other
# packages either, except in rank 0 and 3
RANK = {'registry': 0, 'utils': 0, 'structures': 0, 'ops': 0,
        'datasets': 1, 'models': 1, 'evaluation': 1, 'visualization': 1,
        'engine': 2,
        'apis': 3, 'commands': 3, 'cli': 3, 'deploy': 3, '__main__': 3,
        # opt-in glue for mmdet3d on mmcv-lite: imports none of ours, and
        # nothing of ours imports it
        'compat': 3}
ALLOWED = {
    ('models/backbones/pretrained.py', 'engine.checkpoint'):
        'one torch.load(weights_only=True) allow-list for every checkpoint read',
    ('utils/validation.py', 'engine.checkpoint'):
        'the checked checkpoint reader uses that same allow-list (inside the '
        'function)',
    ('utils/config.py', 'engine.runner'):
        'build_runner builds the CheckedRunner (inside the function)',
    ('utils/config.py', 'engine.console'):
        'build_runner adds the console progress hook to the runner it builds '
        '(inside the function)',
    ('evaluation/nuscenes_metric.py', 'datasets.converters.infos'):
        'the metric reads info files through their one validating reader',
    ('evaluation/nuscenes_metric.py', 'datasets.converters.nuscenes_converter'):
        'attribute names in the converter\'s order',
    ('evaluation/nuscenes_format.py', 'datasets.converters.nuscenes_converter'):
        'attribute names in the converter\'s order',
    ('evaluation/stereo_diagnostics.py', 'models.losses.instance_depth_loss'):
        'object-pixel GT depth D_gt exactly as the instance losses define it',
}


def _imports(path: Path):
    """Absolute ``iabev_plugin.*`` module names imported by ``path``."""
    rel = path.relative_to(PKG.parent).with_suffix('')
    parts = list(rel.parts)
    package = parts[:-1]          # a module's package; __init__'s is its own
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                yield '.'.join(base + ([node.module] if node.module else []))
            elif node.module:
                yield node.module


def _arrows():
    """(file, imported module) pairs that do not run downwards."""
    found = set()
    for path in sorted(PKG.rglob('*.py')):
        rel = path.relative_to(PKG).as_posix()
        src = rel.split('/')[0].removesuffix('.py')
        if src == '__init__':
            continue                      # the package imports every layer
        for mod in _imports(path):
            if not mod.startswith('iabev_plugin.'):
                continue
            dst = mod.split('.')[1]
            if dst == src:
                continue
            a, b = RANK[src], RANK[dst]
            if b > a or (a == b and a in (1, 2)):
                found.add((rel, mod[len('iabev_plugin.'):]))
    return found


def test_every_module_has_a_layer():
    tops = {p.relative_to(PKG).as_posix().split('/')[0].removesuffix('.py')
            for p in PKG.rglob('*.py')} - {'__init__'}
    assert tops <= set(RANK), f'layer unknown for {tops - set(RANK)}'


def test_imports_run_downwards_except_the_documented_arrows():
    arrows = _arrows()
    assert arrows - set(ALLOWED) == set(), 'new upward / sideways imports'
    # an exception that no longer exists is removed from the list (and docs)
    assert set(ALLOWED) - arrows == set()


def test_the_parser_sees_relative_and_function_local_imports(tmp_path):
    src = PKG / 'models' / 'backbones' / 'pretrained.py'
    assert 'iabev_plugin.engine.checkpoint' in set(_imports(src))
    init = PKG / 'engine' / '__init__.py'
    assert 'iabev_plugin.engine.threads' in set(_imports(init))
