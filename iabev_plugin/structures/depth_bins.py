"""Depth bins: the one definition every depth component shares.

``[start, stop, step]`` (BEVDepth's ``dbound``; default ``[2.0, 58.0, 0.5]``,
112 bins).  Bin ``k`` covers ``[start + k step, start + (k + 1) step)`` and is
represented by its centre ``start + (k + 0.5) step``: the LSS lift places
points there, the depth losses and the expected depth use the same centres,
and SBL interpolates its stereo scores onto them.  (BEVDepth itself lifts at
the lower edges ``start + k step``; ``docs/architecture.md``.)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Tuple, Union

import torch

DEFAULT_DEPTH_BINS = (2.0, 58.0, 0.5)
# (stop - start) / step may miss an integer by float rounding only
_BIN_COUNT_TOL = 1e-4


@dataclass(frozen=True)
class DepthBins:
    """Validated ``[start, stop, step]`` depth bins.

    Build with ``DepthBins.of(cfg_value)`` from a config triple (or another
    ``DepthBins``); a bad triple raises a ``ValueError`` naming it.
    """

    start: float
    stop: float
    step: float

    def __post_init__(self) -> None:
        if not (self.step > 0 and self.stop > self.start):
            raise ValueError(f'depth_bins: expected start < stop and step > 0, '
                             f'got {list(self.as_tuple())}')
        count = (self.stop - self.start) / self.step
        if abs(count - round(count)) > _BIN_COUNT_TOL:
            raise ValueError(f'depth_bins: (stop - start) / step = {count} is '
                             f'not an integer for {list(self.as_tuple())}')

    @classmethod
    def of(cls, value: Union['DepthBins', Sequence[float]]) -> 'DepthBins':
        if isinstance(value, DepthBins):
            return value
        if len(value) != 3:
            raise ValueError(f'depth_bins: expected [start, stop, step], got '
                             f'{list(value)}')
        return cls(*(float(v) for v in value))

    def as_tuple(self) -> Tuple[float, float, float]:
        return (self.start, self.stop, self.step)

    @property
    def count(self) -> int:
        """Number of bins D (112 for the default)."""
        return int(round((self.stop - self.start) / self.step))

    def centers(self, device=None,
                dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(D,) bin centres ``start + (k + 0.5) step`` in metres."""
        k = torch.arange(self.count, device=device, dtype=dtype)
        return self.start + self.step * (k + 0.5)

    def index(self, depth: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Bin of every depth: ``(index int64 (...), valid bool (...))``.

        ``valid`` is ``depth > 0`` and ``start <= depth < stop``; invalid
        entries get index 0.
        """
        index = torch.floor((depth.float() - self.start) / self.step)
        valid = (depth > 0) & (index >= 0) & (index < self.count)
        index = torch.where(valid, index, torch.zeros_like(index)).long()
        return index, valid


def num_depth_bins(depth_bins: Sequence[float]) -> int:
    """Number of bins D of ``[start, stop, step]``."""
    return DepthBins.of(depth_bins).count


def depth_bins_to_centers(depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                          device=None,
                          dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(D,) bin centres of ``[start, stop, step]``."""
    return DepthBins.of(depth_bins).centers(device, dtype)


def depth_to_bin_index(depth: torch.Tensor,
                       depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS
                       ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Bin of every depth (see :meth:`DepthBins.index`)."""
    return DepthBins.of(depth_bins).index(depth)
