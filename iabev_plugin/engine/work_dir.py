"""Which run a work dir holds, so that ``iabev train`` never overwrites the
checkpoints of another run.

``iabev train`` records the digest of its config (``iabev_run.json``) in the
work dir.  A work dir that holds checkpoints (``last_checkpoint`` or
``*.pth``) of another config, or of a run that recorded none, is refused
unless ``--resume`` (continue that run) or ``--force`` (train over it) says
otherwise; a run of the same config may start again (its checkpoints would
be the same run's).
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Optional

RUN_RECORD = 'iabev_run.json'

# Config keys that say where / how a run is launched, not what it trains:
# the same config in another work dir, resumed, or on another launcher is
# the same run.
_LOCATION_KEYS = ('work_dir', 'resume', 'load_from', 'launcher',
                  'load_strict')


def config_digest(cfg: Any) -> str:
    """SHA-256 of the config's content, without its location keys."""
    content = {k: v for k, v in cfg.to_dict().items()
               if k not in _LOCATION_KEYS}
    text = json.dumps(content, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode('utf-8')).hexdigest()


def _checkpoints(work_dir: Path) -> list:
    found = sorted(p.name for p in work_dir.glob('*.pth'))
    if (work_dir / 'last_checkpoint').is_file():
        found.insert(0, 'last_checkpoint')
    return found


def read_run_record(work_dir: Path) -> Optional[dict]:
    """The work dir's ``iabev_run.json``, None if absent or unreadable."""
    try:
        record = json.loads((Path(work_dir) / RUN_RECORD).read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def claim_work_dir(cfg: Any, config_path: str, resume: bool = False,
                   force: bool = False) -> None:
    """Check that ``cfg.work_dir`` may take this run, then record it.

    Raises:
        ValueError: the work dir holds checkpoints of another config (or of
            an unrecorded run) and neither ``resume`` nor ``force`` is set;
            nothing in it has been changed.
    """
    from iabev_plugin.utils.io import atomic_write
    work_dir = Path(cfg.work_dir)
    digest = config_digest(cfg)
    found = _checkpoints(work_dir) if work_dir.is_dir() else []
    record = read_run_record(work_dir)
    if found and not (resume or force):
        shown = ', '.join(found[:3]) + (f' (and {len(found) - 3} more)'
                                        if len(found) > 3 else '')
        if record is None:
            raise ValueError(
                f'work dir {work_dir} holds the checkpoints of another run '
                f'({shown}) that recorded no config ({RUN_RECORD}); they are '
                'left as they are. Pick another --work-dir, pass --resume to '
                'continue that run, or --force to train over it')
        if record.get('digest') != digest:
            raise ValueError(
                f'work dir {work_dir} holds the checkpoints ({shown}) of a '
                f'run of another config ({record.get("config", "?")}, '
                f'digest {str(record.get("digest"))[:12]}, this one '
                f'{digest[:12]}); they are left as they are. Pick another '
                '--work-dir, pass --resume to continue that run, or --force '
                'to train over it')
    work_dir.mkdir(parents=True, exist_ok=True)
    with atomic_write(work_dir / RUN_RECORD) as f:
        json.dump({'config': str(config_path), 'digest': digest}, f, indent=1)
        f.write('\n')
