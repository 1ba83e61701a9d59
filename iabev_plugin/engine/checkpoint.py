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


# ------------------------------------------------------------------ saving
def atomic_checkpoint_path(out_dir: str, filename: str):
    """:func:`iabev_plugin.utils.io.atomic_path` of ``out_dir/filename``: the
    checkpoint is written to a temporary name in the same folder, fsynced and
    renamed, so a kill or a full disk during the write never leaves a short
    ``.pth`` under the final name (mmengine writes it in place)."""
    from iabev_plugin.utils.io import atomic_path
    return atomic_path(osp.join(out_dir, filename))


def write_last_checkpoint(work_dir: str, checkpoint_path: str) -> None:
    """``work_dir/last_checkpoint`` (the path ``--resume`` continues from),
    written atomically."""
    from iabev_plugin.utils.io import atomic_write
    with atomic_write(osp.join(work_dir, 'last_checkpoint')) as f:
        f.write(checkpoint_path)


def _register_atomic_hook():
    from mmengine.dist import is_main_process
    from mmengine.hooks import CheckpointHook

    from iabev_plugin.registry import HOOKS

    @HOOKS.register_module(force=True)
    class AtomicCheckpointHook(CheckpointHook):
        """mmengine's ``CheckpointHook`` whose ``last_checkpoint`` file is
        written atomically (the checkpoint itself is, through
        :meth:`iabev_plugin.engine.CheckedRunner.save_checkpoint`).

        :class:`~iabev_plugin.engine.CheckedRunner` puts it in place of a
        config's ``CheckpointHook`` (same arguments)."""

        def _save_checkpoint_with_step(self, runner, step, meta):
            # mmengine 0.10.7's method, but for the last lines: it wrote
            # last_checkpoint with a plain open(..., 'w').
            if self.max_keep_ckpts > 0:
                if len(self.keep_ckpt_ids) > 0 and \
                        self.keep_ckpt_ids[-1] == step:
                    pass
                else:
                    if len(self.keep_ckpt_ids) == self.max_keep_ckpts:
                        _step = self.keep_ckpt_ids.popleft()
                        if is_main_process():
                            ckpt_path = self.file_backend.join_path(
                                self.out_dir, self.filename_tmpl.format(_step))
                            if self.file_backend.isfile(ckpt_path):
                                self.file_backend.remove(ckpt_path)
                            elif self.file_backend.isdir(ckpt_path):
                                self.file_backend.rmtree(ckpt_path)
                    self.keep_ckpt_ids.append(step)
                    runner.message_hub.update_info('keep_ckpt_ids',
                                                   list(self.keep_ckpt_ids))
            ckpt_filename = self.filename_tmpl.format(step)
            self.last_ckpt = self.file_backend.join_path(self.out_dir,
                                                         ckpt_filename)
            runner.message_hub.update_info('last_ckpt', self.last_ckpt)
            runner.save_checkpoint(
                self.out_dir, ckpt_filename, self.file_client_args,
                save_optimizer=self.save_optimizer,
                save_param_scheduler=self.save_param_scheduler,
                meta=meta, by_epoch=self.by_epoch,
                backend_args=self.backend_args, **self.args)
            if not is_main_process():
                return
            write_last_checkpoint(runner.work_dir, self.last_ckpt)

        def _publish_model(self, runner, ckpt_path: str) -> None:
            # mmengine 0.10.7's method (``published_keys``), but the
            # published file is written to a temporary name and renamed
            # (mmengine's save_checkpoint wrote it in place)
            if not is_main_process():
                return
            import hashlib
            import pickle

            from mmengine.logging import print_log
            from mmengine.runner import save_checkpoint
            from mmengine.runner.checkpoint import _load_checkpoint
            checkpoint = _load_checkpoint(ckpt_path)
            removed = [k for k in list(checkpoint)
                       if k not in self.published_keys]
            for key in removed:
                checkpoint.pop(key)
            if removed:
                print_log(f'Key {removed} will be removed because they are '
                          'not found in published_keys.', logger='current')
            sha = hashlib.sha256(pickle.dumps(checkpoint)).hexdigest()
            final_path = osp.splitext(ckpt_path)[0] + f'-{sha[:8]}.pth'
            with atomic_checkpoint_path(osp.dirname(final_path),
                                        osp.basename(final_path)) as tmp:
                save_checkpoint(checkpoint, str(tmp))
            print_log(f'The checkpoint ({ckpt_path}) is published to '
                      f'{final_path}.', logger='current')

    return AtomicCheckpointHook


AtomicCheckpointHook = _register_atomic_hook()
