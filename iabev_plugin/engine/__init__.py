"""Training-engine glue: mmengine hooks, loops and checkpoint handling."""
from .console import ConsoleProgressHook
from .checkpoint import (checkpoint_safe_globals, register_safe_checkpoint_loader,
                         safe_torch_load)
from .diagnostics import GradientDiagnosticsHook
from .distributed import prepare_cpu_distributed
from .hooks import (IterationSeedHook, NonFiniteGuardHook, NonFiniteLossError,
                    iteration_seed)
from .optim_wrapper import AutocastOptimWrapper
from .runner import CheckedRunner
from .threads import CPUThreadsHook

register_safe_checkpoint_loader()

__all__ = ['checkpoint_safe_globals', 'register_safe_checkpoint_loader',
           'safe_torch_load', 'IterationSeedHook', 'iteration_seed',
           'NonFiniteGuardHook', 'NonFiniteLossError', 'CheckedRunner',
           'prepare_cpu_distributed', 'AutocastOptimWrapper',
           'GradientDiagnosticsHook', 'CPUThreadsHook', 'ConsoleProgressHook']
