"""Output files are written to a temporary name in the target folder and
renamed into place, so that an interrupted or failed job never leaves a
partial file under the final name.

Temporary names carry the writer's process id (``.NAME.PID.XXXX.tmp``): a
process killed outright (SIGKILL) cannot clean up, so the next write of the
same target removes the temporaries of writers that no longer run
(:func:`remove_stale_temporaries`).
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, List, Sequence, Union

PathLike = Union[str, os.PathLike]


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this machine (ours counts)."""
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:       # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(folder: PathLike, pattern: str) -> List[Path]:
    """Remove the leftovers of killed writers in ``folder``.

    Args:
        folder: where the temporaries lie (next to their target).
        pattern: a regex (``re.fullmatch`` on the entry name) whose group
            ``pid`` is the writer's process id; entries without a ``pid``
            group match are left by older versions of this package and are
            removed too.

    Returns:
        The removed paths (files or folders).
    """
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    regex = re.compile(pattern)
    for entry in folder.iterdir():
        match = regex.fullmatch(entry.name)
        if match is None:
            continue
        pid = match.groupdict().get('pid')
        if pid is not None and pid_alive(int(pid)):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()
        removed.append(entry)
    return removed


def temp_file_pattern(name: str) -> str:
    """Regex of the temporary names :func:`atomic_path` uses for ``name``
    (also the pid-less names of older versions)."""
    return rf'\.{re.escape(name)}\.(?:(?P<pid>\d+)\.)?[A-Za-z0-9_]+\.tmp'


def _temporary(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, temp_file_pattern(path.name))
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.{os.getpid()}.',
                               suffix='.tmp', dir=path.parent)
    os.close(fd)
    return Path(tmp)


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` on success.

    On an exception (KeyboardInterrupt and the CLI's SIGTERM included) the
    temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    tmp = _temporary(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_paths(paths: Sequence[PathLike]) -> Iterator[List[Path]]:
    """:func:`atomic_path` for a set of files that belong together: all are
    written to temporaries and renamed only once every one is complete, so
    an interruption leaves either the old set or the new one."""
    paths = [Path(p) for p in paths]
    tmps: List[Path] = []
    try:
        for path in paths:
            tmps.append(_temporary(path))
        yield list(tmps)
        for tmp, path in zip(tmps, paths):
            os.replace(tmp, path)
    finally:
        for tmp in tmps:
            if tmp.exists():
                tmp.unlink()


@contextlib.contextmanager
def atomic_write(path: PathLike, mode: str = 'w', **kwargs):
    """``open`` that writes atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as f:
            yield f
