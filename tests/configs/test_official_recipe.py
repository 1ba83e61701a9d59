"""The nuScenes configs hold every value of the table in
docs/official_recipe.md (each row cites the official BEVDepth file and line);
the two training setups differ only in their schedule; the CPU demo configs
take none of the nuScenes-only values.  With ``IABEV_BEVDEPTH_ROOT`` set to a
BEVDepth checkout, every citation is checked against the official text."""
import ast
import importlib
import math
import os
import re
from pathlib import Path

import pytest
from mmengine.config import Config

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / 'configs'
DOC = REPO / 'docs' / 'official_recipe.md'
ABSENT = object()

NUS_CONFIGS = sorted(
    p.relative_to(CONFIGS).as_posix() for p in CONFIGS.rglob('*.py')
    if (p.name.endswith('_nus.py') and p.parent.name in ('bevdepth', 'iabev'))
    or (p.parent.name == 'ablations' and p.name.startswith('iabev_r50_')))
CPU_CONFIGS = sorted(
    p.relative_to(CONFIGS).as_posix() for p in CONFIGS.rglob('*.py')
    if 'synthetic' in p.name and '_base_' not in p.parts)

SCOPES = {
    'nus': lambda rel: True,
    'r50': lambda rel: '_r50_' in rel,
    'convnext': lambda rel: 'convnext' in rel,
    '256': lambda rel: '_r50_' in rel,
    '512': lambda rel: '512x1408' in rel,
    '640': lambda rel: '640x1600' in rel,
    'main': lambda rel: '_20e_cbgs_ema_' in rel,
    '24e': lambda rel: '_20e_cbgs_ema_' not in rel,
    'compat': lambda rel: 'official-conventions' in rel,
}


def _cell(text: str) -> str:
    text = text.strip()
    return text[1:-1] if text.startswith('`') and text.endswith('`') else text


def table_rows():
    """(scope, key, value text, official snippet, sources) of the doc table."""
    text = DOC.read_text()
    body = text.split('<!-- recipe-table:begin -->')[1].split(
        '<!-- recipe-table:end -->')[0]
    rows = []
    for line in body.strip().splitlines()[2:]:          # header, rule
        cells = [c for c in line.strip().strip('|').split(' | ')]
        assert len(cells) == 5, line
        rows.append(tuple(_cell(c) for c in cells))
    return rows


ROWS = table_rows()


def in_scope(scope: str, rel: str) -> bool:
    ok = True
    for token in scope.split(' & '):
        neg = token.startswith('!')
        name = token.lstrip('!')
        assert name in SCOPES, f'unknown scope {name!r}'
        ok &= SCOPES[name](rel) != neg
    return ok


def _load(rel: str) -> Config:
    return Config.fromfile(str(CONFIGS / rel))


def _get(node, path):
    if isinstance(node, Config):
        node = node._cfg_dict
    for part in path:
        if isinstance(node, (list, tuple)):
            if not part.isdigit() or int(part) >= len(node):
                return ABSENT
            node = node[int(part)]
        elif isinstance(node, dict):
            if part not in node:
                return ABSENT
            node = node[part]
        else:
            return ABSENT
    return node


def _train_dataset(cfg):
    ds = cfg.train_dataloader.dataset
    while str(ds.get('type', '')).endswith('CBGSDataset'):
        ds = ds.dataset
    return ds


def resolve(cfg, key: str):
    """The value of a table key in a config (ABSENT if not set)."""
    m = re.fullmatch(r'(train|test):(\w+)(?:\.(.+))?', key)
    if m:
        split, step, arg = m.groups()
        ds = _train_dataset(cfg) if split == 'train' else \
            cfg.test_dataloader.dataset
        steps = [t for t in ds.pipeline
                 if str(t['type']).split('.')[-1] == step]
        if not steps:
            return ABSENT
        assert len(steps) == 1, f'{step} twice in the {split} pipeline'
        return ({k: v for k, v in steps[0].items() if k != 'type'}
                if arg is None else _get(steps[0], arg.split('.')))
    m = re.fullmatch(r'hook:(\w+)(?:\.(.+))?', key)
    if m:
        name, arg = m.groups()
        hooks = [h for h in (cfg.get('custom_hooks') or [])
                 if str(h['type']).split('.')[-1] == name]
        if not hooks:
            return ABSENT
        return ({k: v for k, v in hooks[0].items() if k != 'type'}
                if arg is None else _get(hooks[0], arg.split('.')))
    path = key.split('.')
    if key.startswith('model.depth_net.') and \
            cfg.model.depth_net.type == 'iabev.StructuralPriorsDepthNet':
        path = ['model', 'depth_net', 'depth_net'] + path[2:]
    return _get(cfg, path)


def resolve_code(key: str):
    dotted = key[len('code:'):].split('.')
    for i in range(len(dotted), 0, -1):
        try:
            module = importlib.import_module('.'.join(dotted[:i]))
        except ImportError:
            continue
        node = getattr(module, dotted[i])
        return _get(node, dotted[i + 1:]) if dotted[i + 1:] else node
    raise ImportError(key)


def normalise(value):
    if isinstance(value, dict):
        return {k: normalise(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return tuple(normalise(v) for v in value)
    return value


def same(a, b) -> bool:
    a, b = normalise(a), normalise(b)
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) \
            and not isinstance(a, bool) and math.isclose(a, b, rel_tol=1e-9)
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return a == b


def expected(value_text: str):
    return ABSENT if value_text == 'absent' else ast.literal_eval(value_text)


# ------------------------------------------------------------------ tests --
def test_the_table_is_complete_and_every_scope_matches_configs():
    assert len(ROWS) >= 80
    assert len(NUS_CONFIGS) >= 22
    keys = {r[1] for r in ROWS}
    # the values issue 15 is about
    for key in ('model.img_backbone.init_cfg.checkpoint', 'model.depth_net.use_dcn',
                'model.bbox_head.train_cfg.code_weights',
                'optim_wrapper.optimizer.weight_decay', 'auto_scale_lr.enable',
                'optim_wrapper.type', 'train:ImageAug3D.resize_lim',
                'hook:EMAHook.momentum', 'param_scheduler.0.milestones',
                'model.view_transformer.conventions'):
        assert key in keys, key
    for scope, key, *_ in ROWS:
        if scope != 'code':
            assert any(in_scope(scope, rel) for rel in NUS_CONFIGS), (scope, key)


@pytest.mark.parametrize('rel', NUS_CONFIGS)
def test_config_holds_the_table(rel):
    cfg = _load(rel)
    checked = 0
    for scope, key, value, _, source in ROWS:
        if scope == 'code' or not in_scope(scope, rel):
            continue
        want, got = expected(value), resolve(cfg, key)
        if key.endswith('type') and isinstance(got, str) and \
                isinstance(want, str):     # configs scope types (iabev.X)
            got, want = got.rpartition('.')[2], want.rpartition('.')[2]
        if want is ABSENT:
            assert got is ABSENT, f'{rel}: {key} = {got!r}, expected it unset'
        elif isinstance(want, dict) and key.count(':') and '.' not in \
                key.split(':', 1)[1]:
            # a pipeline step / hook present with at least these arguments
            assert got is not ABSENT, f'{rel}: {key} missing'
            for k, v in want.items():
                assert same(got.get(k), v), f'{rel}: {key}.{k}'
        else:
            assert same(got, want), \
                f'{rel}: {key} = {got!r}, docs/official_recipe.md says ' \
                f'{value} ({source})'
        checked += 1
    assert checked >= 50, checked


def test_code_defaults_hold_the_table():
    for scope, key, value, _, source in ROWS:
        if scope == 'code':
            assert same(resolve_code(key), expected(value)), (key, source)


def test_cpu_demo_configs_take_no_nuscenes_only_value():
    for rel in CPU_CONFIGS:
        cfg = _load(rel)
        assert resolve(cfg, 'model.img_backbone.init_cfg') in (None, ABSENT), rel
        assert resolve(cfg, 'model.depth_net.use_dcn') is ABSENT, rel
        assert resolve(cfg, 'model.bbox_head.train_cfg') is ABSENT, rel
        assert cfg.optim_wrapper.type == 'iabev.AutocastOptimWrapper', rel
        assert not cfg.auto_scale_lr.enable, rel
        assert resolve(cfg, 'hook:EMAHook') is ABSENT, rel
        assert resolve(cfg, 'model.view_transformer.conventions') is ABSENT


# the keys the main-results setup changes against the ablation setup
MAIN_KEYS = ('train_dataloader.dataset', 'param_scheduler', 'train_cfg.max_epochs',
             'train_cfg.val_interval', 'custom_hooks')


@pytest.mark.parametrize('main', [r for r in NUS_CONFIGS if '_20e_cbgs_ema_' in r])
def test_main_setup_differs_from_the_ablation_setup_only_in_schedule(main):
    from test_configs import _differing, _flat_config
    text = (CONFIGS / main).read_text()
    alias = re.search(r"^# ALIAS \(old name.*\n.*\n_base_ = \['\./([^']+)'\]", text,
                      re.M)
    if alias:   # an old name: the header is the renamed file's
        text = (CONFIGS / main).with_name(alias.group(1)).read_text()
    first = text.splitlines()[:4]
    assert re.search(r'Table [12] \(nuScenes (val|test)\), row ', ' '.join(first)), \
        'the header names its paper table and row'
    base = main.replace('_20e_cbgs_ema', '')
    if not (CONFIGS / base).exists():
        assert main.startswith('bevdepth/bevdepth_convnext'), main
        return
    changed = _differing(_flat_config(main), _flat_config(base))
    assert changed
    assert all(k.startswith(MAIN_KEYS) for k in changed), sorted(changed)
    cfg = _load(main)
    assert cfg.train_dataloader.dataset.dataset.to_dict() == \
        _load(base).train_dataloader.dataset.to_dict()   # CBGS over the same


def test_the_hooks_of_the_main_setup_build():
    """EMAHook resolves in our registry as the configs write it."""
    from mmengine.registry import DefaultScope
    from iabev_plugin.registry import HOOKS
    cfg = _load('bevdepth/bevdepth_r50_2key_256x704_20e_cbgs_ema_nus.py')
    with DefaultScope.overwrite_default_scope('iabev'):
        hooks = [HOOKS.build(dict(h)) for h in cfg.custom_hooks]
    assert [type(h).__name__ for h in hooks] == ['IterationSeedHook', 'EMAHook']


@pytest.mark.skipif(not os.environ.get('IABEV_BEVDEPTH_ROOT'),
                    reason='set IABEV_BEVDEPTH_ROOT to a BEVDepth checkout')
def test_citations_quote_the_official_files():
    root = Path(os.environ['IABEV_BEVDEPTH_ROOT']) / 'bevdepth'
    squash = lambda s: re.sub(r'\s+', '', s)  # noqa: E731
    for scope, key, _, official, source in ROWS:
        if source == '—':
            continue
        lines = []
        for cite in source.split('; '):
            path, span = cite.rsplit(':', 1)
            first, _, last = span.partition('-')
            text = (root / path).read_text().splitlines()
            lines += [ln.rstrip().rstrip('\\')
                      for ln in text[int(first) - 1:int(last or first)]]
        assert squash(official) in squash(' '.join(lines)), (key, source)
