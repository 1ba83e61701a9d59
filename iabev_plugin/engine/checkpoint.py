"""Safe checkpoint loading for mmengine 0.10.7 on torch >= 2.6.

torch 2.6 made ``torch.load(weights_only=True)`` the default.  mmengine 0.10.7
calls ``torch.load`` without arguments, and its checkpoints contain a few
non-tensor objects (the message hub's ``HistoryBuffer`` and numpy arrays /
scalars), so resume and ``load_from`` fail.  Instead of turning the safety off
(``weights_only=False`` runs arbitrary pickled code), we keep the
weights-only unpickler and allow exactly the globals that mmengine's own
checkpoints are made of, inside a context (nothing is added globally).

``register_safe_checkpoint_loader`` replaces mmengine's loader for local files
(prefix ``''``) through its public ``CheckpointLoader.register_scheme``; it is
called when ``iabev_plugin`` is imported.
"""
from __future__ import annotations

import builtins
import os.path as osp
from typing import Any, List, Optional

import numpy as np
import torch
from mmengine.logging.history_buffer import HistoryBuffer
from mmengine.runner.checkpoint import CheckpointLoader


def _numpy_globals() -> List[Any]:
    multiarray = np.core.multiarray
    dtype_classes = [type(np.dtype(code)) for code in
                     ('b1', 'i1', 'i2', 'i4', 'i8', 'u1', 'u2', 'u4', 'u8',
                      'f2', 'f4', 'f8')]
    return [multiarray._reconstruct, multiarray.scalar, np.ndarray, np.dtype,
            *dtype_classes]


def checkpoint_safe_globals() -> List[Any]:
    """The globals an mmengine checkpoint may reference.

    ``builtins.getattr`` appears because ``HistoryBuffer`` pickles its
    statistics methods as ``getattr(HistoryBuffer, 'mean')``; the weights-only
    unpickler still refuses to *call* anything that is not on this list, so
    the looked-up attribute cannot be executed.
    """
    return [HistoryBuffer, builtins.getattr, *_numpy_globals()]


def safe_torch_load(file: Any, map_location: Optional[Any] = None) -> Any:
    """``torch.load`` with ``weights_only=True`` and mmengine's globals allowed."""
    with torch.serialization.safe_globals(checkpoint_safe_globals()):
        return torch.load(file, map_location=map_location, weights_only=True)


def load_from_local_safe(filename: str, map_location: Optional[Any] = None):
    """mmengine local-file checkpoint loader, weights-only."""
    from iabev_plugin.utils.validation import read_checkpoint
    return read_checkpoint(osp.expanduser(filename), map_location=map_location)


def register_safe_checkpoint_loader() -> None:
    """Make mmengine load local checkpoints with :func:`load_from_local_safe`."""
    CheckpointLoader.register_scheme(prefixes='', loader=load_from_local_safe,
                                     force=True)
