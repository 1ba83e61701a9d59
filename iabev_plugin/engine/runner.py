"""``CheckedRunner``: mmengine's Runner with checked checkpoint loading.

mmengine 0.10.7 loads ``load_from`` (and ``--resume``) with ``strict=False``:
a checkpoint of another model "loads" with a few log lines about missing
keys and the run goes on with random weights, and a file that is a folder,
truncated or full of NaN ends in a traceback or in meaningless metrics.
``CheckedRunner.load_checkpoint`` reads the file through
:func:`iabev_plugin.utils.validation.read_checkpoint` (the file is named in
every error), refuses non-finite weights, and compares keys the way
``model.load_state_dict(strict=False)`` reports them, i.e. after the model's
own load hooks (a model that remaps old key names counts as a match).
Missing or unexpected keys are an error unless the config says
``load_strict = False`` (``iabev train/test --no-strict``).
"""
from __future__ import annotations

import os.path as osp
from typing import Callable, Dict, Optional, Union

from mmengine.dist import master_only
from mmengine.model import is_model_wrapper
from mmengine.runner import Runner

from iabev_plugin.registry import RUNNERS
from iabev_plugin.utils.validation import (check_optimizer_state,
                                           checkpoint_state_dict,
                                           load_state_dict_checked,
                                           read_checkpoint)

# mmengine's checkpoint hook, replaced by the one that writes
# ``last_checkpoint`` atomically (same arguments).
_PLAIN_CHECKPOINT_HOOKS = ('CheckpointHook', 'mmengine.CheckpointHook')

# What a checkpoint needs to resume training from it.
RESUME_META_KEYS = ('epoch', 'iter')


@RUNNERS.register_module()
class CheckedRunner(Runner):
    """:class:`mmengine.runner.Runner` whose checkpoint loading is checked.

    ``strict_load`` (config key ``load_strict``, default True): missing or
    unexpected keys of ``load_from`` / resume checkpoints are an error;
    False loads the matching part and logs the rest as a warning.
    """

    strict_load: bool = True
    _resuming: bool = False

    def build_logger(self, *args, **kwargs):
        """mmengine's logger; in quiet mode its console shows only warnings
        and errors (:mod:`iabev_plugin.engine.console`), the log file in the
        work dir everything (environment and config dumps included)."""
        from iabev_plugin.engine.console import filter_console
        return filter_console(super().build_logger(*args, **kwargs))

    @classmethod
    def from_cfg(cls, cfg) -> 'CheckedRunner':
        runner = super().from_cfg(cfg)
        runner.strict_load = bool(cfg.get('load_strict', True))
        return runner

    def register_default_hooks(self, hooks: Optional[Dict] = None) -> None:
        """mmengine's default hooks, with :class:`~iabev_plugin.engine.
        checkpoint.AtomicCheckpointHook` for a plain ``CheckpointHook``."""
        hooks = dict(hooks or {})
        ckpt = hooks.get('checkpoint', dict(type='CheckpointHook', interval=1))
        if isinstance(ckpt, dict) and ckpt.get('type') in \
                _PLAIN_CHECKPOINT_HOOKS:
            hooks['checkpoint'] = dict(ckpt, type='iabev.AtomicCheckpointHook')
        super().register_default_hooks(hooks)

    def save_checkpoint(self, out_dir: str, filename: str, *args,
                        **kwargs) -> None:
        """mmengine's ``save_checkpoint``, written to a temporary name in
        ``out_dir`` (fsynced, then renamed): an interruption, a kill or a
        full disk never leaves a short checkpoint under ``filename``."""
        from iabev_plugin.engine.checkpoint import atomic_checkpoint_path
        from iabev_plugin.utils.validation import is_url
        if is_url(out_dir):         # a remote backend: its own semantics
            return super().save_checkpoint(out_dir, filename, *args, **kwargs)
        with atomic_checkpoint_path(out_dir, filename) as tmp:
            super().save_checkpoint(out_dir, tmp.name, *args, **kwargs)

    @master_only
    def dump_config(self) -> None:
        """mmengine's config dump into the work dir, written atomically, and
        never over the config file itself (``iabev train work_dirs/x/x.py
        --work-dir work_dirs/x`` would replace the user's file by the merged
        dump)."""
        from iabev_plugin.utils.io import resolved
        name = self.cfg.filename
        if name is not None and resolved(osp.join(
                self.work_dir, osp.basename(name))) == resolved(name):
            self.logger.info(f'config {name} is in the work dir already; '
                             'not dumped over it')
            return
        target = osp.join(self.work_dir, osp.basename(name) if name
                          else f'{self.timestamp}.py')
        if not target.endswith('.py'):      # a JSON / YAML config: mmengine's
            return super().dump_config()
        from iabev_plugin.utils.io import atomic_write
        with atomic_write(target, encoding='utf-8') as f:  # never half a dump
            f.write(self.cfg.pretty_text)

    def load_checkpoint(self,
                        filename: str,
                        map_location: Union[str, Callable] = 'cpu',
                        strict: bool = None,
                        revise_keys: list = [(r'^module\.', '')]):
        """Load ``filename`` into the model (see the module doc).

        Args:
            strict: None = ``self.strict_load``.

        Raises:
            FileNotFoundError / ValueError: naming the file (and the keys).
        """
        strict = self.strict_load if strict is None else strict
        checkpoint = read_checkpoint(filename, map_location=map_location)
        if getattr(self, '_resuming', False):
            self._check_resumable(checkpoint, filename)
            # NaN moments would poison the first step after resuming
            check_optimizer_state(checkpoint, f'--resume {filename}')
        self.call_hook('after_load_checkpoint', checkpoint=checkpoint)
        model = self.model.module if is_model_wrapper(self.model) \
            else self.model
        state = checkpoint_state_dict(checkpoint, filename, revise_keys)
        load_state_dict_checked(model, state, filename, strict=strict,
                                logger=self.logger)
        self._has_loaded = True
        self.logger.info(f'Load checkpoint from {filename}')
        return checkpoint

    def resume(self, filename: str, resume_optimizer: bool = True,
               resume_param_scheduler: bool = True,
               map_location: Union[str, Callable] = 'default') -> None:
        """mmengine's resume, refusing a file that is not a training
        checkpoint (no ``meta`` with epoch / iteration) by name."""
        self._resuming = True
        try:
            super().resume(filename, resume_optimizer, resume_param_scheduler,
                           map_location)
        finally:
            self._resuming = False

    def _check_resumable(self, checkpoint: dict, filename: str) -> None:
        meta = checkpoint.get('meta')
        missing = [k for k in RESUME_META_KEYS
                   if not isinstance(meta, dict) or k not in meta]
        if missing:
            raise ValueError(
                f'--resume {filename}: not a training checkpoint (its meta '
                f'lacks {missing}); to start a new run from its weights, set '
                'load_from instead')
