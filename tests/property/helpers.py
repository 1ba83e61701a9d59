"""What every property of the bad-input suite asserts about one CLI call.

:func:`run_cli` calls ``iabev ARGV`` in-process (``iabev_plugin.cli.main``,
much faster than a subprocess) and captures the exit code, stdout / stderr
and any exception that escaped.  :func:`check_outcome` then asserts the
contract of issue 23 for a generated input:

* ``expect_ok``: exit 0 (the caller checks the result is correct);
* otherwise exit != 0 with exactly ONE ``iabev COMMAND: error:`` line (or an
  argparse usage error) that names the file / key (``names``);
* never a traceback, never a changed or missing file among ``protected``
  (checksums before and after), never a new file outside ``allowed``.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence

import numpy as np


@dataclass
class CliResult:
    rc: int
    out: str
    err: str
    escaped: Optional[str]      # a traceback that left main()

    @property
    def error_lines(self) -> List[str]:
        return [ln for ln in self.err.splitlines()
                if ln.startswith('iabev ') and 'error:' in ln]


def run_cli(argv: Sequence) -> CliResult:
    """``iabev ARGV`` in this process (argparse's SystemExit included)."""
    from iabev_plugin.cli import main
    out, err = io.StringIO(), io.StringIO()
    escaped = None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exc:          # argparse usage errors
            rc = exc.code if isinstance(exc.code, int) else 2
        except BaseException as exc:       # noqa: BLE001 a user traceback
            rc, escaped = 1, ''.join(traceback.format_exception(exc))
    return CliResult(int(rc or 0), out.getvalue(), err.getvalue(), escaped)


def checksums(roots: Iterable[Path]) -> Dict[str, str]:
    """sha1 of every file (and '<dir>' for every folder) under ``roots``."""
    sums = {}
    for root in roots:
        root = Path(root)
        if root.is_file():
            sums[str(root)] = hashlib.sha1(root.read_bytes()).hexdigest()
            continue
        for path in sorted(root.rglob('*')):
            sums[str(path)] = ('<dir>' if path.is_dir() else
                               hashlib.sha1(path.read_bytes()).hexdigest())
    return sums


def check_outcome(result: CliResult, *, expect_ok: bool,
                  names: Sequence[str] = (), before: Dict[str, str],
                  after: Dict[str, str], allowed_new: Sequence[str] = (),
                  case: str = '') -> None:
    """Assert the contract (module doc) for one generated case."""
    where = f'{case}\nstderr: {result.err[-1500:]}'
    assert result.escaped is None, f'traceback for {case}:\n{result.escaped}'
    assert 'Traceback (most recent' not in result.err, where
    changed = sorted(p for p, h in before.items() if after.get(p) != h)
    assert not changed, f'user files changed or lost: {changed[:5]} ({case})'
    new = sorted(set(after) - set(before))
    leftover = [p for p in new if not any(
        p == a or p.startswith(a.rstrip('/') + '/') for a in allowed_new)]
    if not expect_ok:
        # a refused input leaves nothing behind, not even an output folder
        leftover = new
    assert not leftover, f'left behind: {leftover[:5]} ({case})'
    if expect_ok:
        assert result.rc == 0, f'exit {result.rc} for a valid input: {where}'
        return
    assert result.rc != 0, f'exit 0 for a bad input (silent): {case}'
    lines = result.error_lines
    usage = [ln for ln in result.err.splitlines() if ': error: ' in ln]
    assert len(lines) == 1 or (not lines and len(usage) == 1), \
        f'expected one error line: {where}'
    message = (lines or usage)[0]
    for name in names:
        assert name in message, f'{name!r} not named in {message!r} ({case})'


class Base(dict):
    """A fixture's content, with a short repr in Hypothesis' reports (it
    prints every argument of a failing example)."""

    def __repr__(self) -> str:
        return f'<{", ".join(self)}>'


def examples(ci: int):
    """``@settings`` of a slow property: ``ci`` examples in the ci profile,
    the profile's own number otherwise (``deep``)."""
    import os

    from hypothesis import settings
    if os.environ.get('IABEV_HYPOTHESIS_PROFILE', 'ci') == 'ci':
        return settings(max_examples=ci)
    return settings()


# Values a mutation puts where a number / vector / string was.
def bad_scalars() -> list:
    return [float('nan'), float('inf'), float('-inf'), None, 'abc', '', [],
            {}, True]


def finite(value) -> bool:
    try:
        return bool(np.isfinite(np.asarray(value, np.float64)).all())
    except (TypeError, ValueError):
        return False
