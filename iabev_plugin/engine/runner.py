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

from typing import Callable, Union

from mmengine.model import is_model_wrapper
from mmengine.runner import Runner

from iabev_plugin.registry import RUNNERS
from iabev_plugin.utils.validation import (check_optimizer_state,
                                           checkpoint_state_dict,
                                           load_state_dict_checked,
                                           read_checkpoint)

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

    @classmethod
    def from_cfg(cls, cfg) -> 'CheckedRunner':
        runner = super().from_cfg(cfg)
        runner.strict_load = bool(cfg.get('load_strict', True))
        return runner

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
