"""Infos remember every table they were made from (info_version 1.3): a
world whose annotations changed after ``create-data`` (re-rendered with
another moving share: same tokens, same calibration) is refused."""
import json
import shutil
import warnings

import pytest

from iabev_plugin.datasets.converters import load_infos
from iabev_plugin.datasets.converters.infos import (INFO_VERSION,
                                                    check_database_source,
                                                    tables_fingerprint)

TABLES = 'v1.0-trainval'


@pytest.fixture
def tables_copy(synthetic_root, tmp_path):
    root = tmp_path / 'world'
    shutil.copytree(synthetic_root / TABLES, root / TABLES)
    return root


def test_same_tables_pass_and_changed_annotations_are_refused(
        synthetic_infos, tables_copy):
    meta = load_infos(synthetic_infos['val'])['metainfo']
    assert meta['info_version'] == INFO_VERSION
    assert meta['source']['tables_fingerprint'] == tables_fingerprint(
        tables_copy / TABLES)
    check_database_source(meta, tables_copy)            # unchanged: fine
    table = tables_copy / TABLES / 'sample_annotation.json'
    records = json.loads(table.read_text())
    records[0]['attribute_tokens'] = []                 # now "not moving"
    table.write_text(json.dumps(records))
    with pytest.raises(ValueError, match=r'other tables \(annotations.*'
                                         r'create-data'):
        check_database_source(meta, tables_copy, name='infos.pkl')


def test_infos_without_the_tables_fingerprint_warn(synthetic_infos,
                                                   tables_copy):
    meta = load_infos(synthetic_infos['val'])['metainfo']
    old = dict(meta, info_version='1.2', source={
        k: v for k, v in meta['source'].items() if k != 'tables_fingerprint'})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        check_database_source(old, tables_copy)
    assert any('cannot be detected' in str(w.message) for w in caught)


def test_fingerprint_covers_every_table(tables_copy):
    before = tables_fingerprint(tables_copy / TABLES)
    (tables_copy / TABLES / 'visibility.json').write_text('[]')
    assert tables_fingerprint(tables_copy / TABLES) != before
