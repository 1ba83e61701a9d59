"""Output files are written to a temporary name in the target folder and
renamed into place, so that an interrupted or failed job never leaves a
partial file under the final name.

Temporary names carry the writer's process id (``.NAME.PID.XXXX.tmp``): a
process killed outright (SIGKILL) cannot clean up, so the next write of the
same target removes the temporaries of writers that no longer run
(:func:`remove_stale_temporaries`).

Every file and folder made here gets the mode an ordinary ``open`` /
``mkdir`` would give it under the user's umask (``mkstemp`` / ``mkdtemp``
make them 0600 / 0700), and a file is flushed to disk (``fsync``) before it
is renamed, so that a crash or a full disk never leaves a short file under
the final name.

:func:`check_outputs_apart` is the rule every command applies before it
writes: no output may be, contain or lie inside one of its inputs.
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, List, Mapping, Optional, Sequence, Union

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


def current_umask() -> int:
    """The process's umask (reading it means setting it: set it back at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def apply_umask(path: PathLike, directory: Optional[bool] = None) -> None:
    """Give ``path`` the mode ``open`` (0666) or ``mkdir`` (0777) gives under
    the umask, instead of the 0600 / 0700 of ``mkstemp`` / ``mkdtemp``."""
    path = Path(path)
    if directory is None:
        directory = path.is_dir()
    os.chmod(path, (0o777 if directory else 0o666) & ~current_umask())


def fsync_file(path: PathLike) -> None:
    """Flush ``path``'s content to the disk (a full disk fails here, before
    the rename, not later under the final name)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(folder: PathLike) -> None:
    """Make a rename in ``folder`` durable (where the platform allows it)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _temporary(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, temp_file_pattern(path.name))
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.{os.getpid()}.',
                               suffix='.tmp', dir=path.parent)
    os.close(fd)
    apply_umask(tmp, directory=False)
    return Path(tmp)


def _commit(tmp: Path, path: Path) -> None:
    """fsync ``tmp`` and rename it to ``path``."""
    if tmp.is_file():
        fsync_file(tmp)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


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
        _commit(tmp, path)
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
        for tmp in tmps:
            if tmp.is_file():
                fsync_file(tmp)
        from iabev_plugin.utils.signals import deferred_signals
        with deferred_signals():     # all renamed, or none
            for tmp, path in zip(tmps, paths):
                os.replace(tmp, path)
        for folder in {p.parent for p in paths}:
            _fsync_dir(folder)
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


def make_temporary_dir(parent: PathLike, prefix: str) -> Path:
    """``tempfile.mkdtemp`` in ``parent`` with the umask's mode (0777 & ~umask)
    instead of 0700: the folder is renamed into place as an output."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    apply_umask(tmp, directory=True)
    return tmp


# ------------------------------------------------------- inputs vs outputs
def resolved(path: PathLike) -> Path:
    """``path`` with ``~``, ``..`` and every symbolic link resolved (also for
    a path that does not exist yet: its existing part is resolved)."""
    return Path(os.path.realpath(os.path.expanduser(os.fspath(path))))


def _same_file(a: Path, b: Path) -> bool:
    """Equal resolved paths, or one file under two names (a hard link, a
    case-insensitive file system)."""
    if a == b:
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:             # one of them does not exist
        return False


def _inside(child: Path, parent: Path) -> bool:
    return child != parent and parent in child.parents


def check_outputs_apart(outputs: Mapping[str, Optional[PathLike]],
                        inputs: Mapping[str, Optional[PathLike]]) -> None:
    """Refuse an output that is, contains or lies inside an input.

    Paths are compared after resolving ``~``, ``..`` and symbolic links (and
    hard links, for existing files), so that no spelling of a path lets a
    command replace what it reads.

    Args:
        outputs: ``{what: path}`` of what the command writes or replaces
            (files, or folders it replaces or fills); None entries are skipped.
        inputs: ``{what: path}`` of what it reads (files or folders); None
            entries are skipped.  "Lies inside" is checked for every input
            (an output in an input folder would change what is read).

    Raises:
        ValueError: naming the output, the input and the relation; nothing
            has been written.
    """
    ins = [(what, resolved(p)) for what, p in inputs.items() if p is not None]
    for out_what, out_path in outputs.items():
        if out_path is None:
            continue
        out = resolved(out_path)
        for in_what, inp in ins:
            if _same_file(out, inp):
                relation = 'is'
            elif _inside(inp, out):
                relation = 'contains'
            elif _inside(out, inp):
                relation = 'lies inside'
            else:
                continue
            raise ValueError(
                f'{out_what} {out_path} {relation} the {in_what} {inp}: the '
                'command would replace what it reads, so it writes nothing; '
                f'pick another {out_what}')


def check_file_name_part(text: str, what: str) -> str:
    """A piece of a file name (a prefix): no folder separator, no ``..``,
    not empty and not hidden, so that the files it names stay in their
    output folder.

    Raises:
        ValueError: naming ``what`` and the value.
    """
    if not isinstance(text, str) or not text or text.startswith('.') or \
            any(sep in text for sep in ('/', '\\', os.sep, '\0')):
        raise ValueError(f'{what} {text!r}: expected a plain file-name part '
                         '(no "/", "\\", leading "." or ".."), so that the '
                         'output stays in its folder')
    return text
