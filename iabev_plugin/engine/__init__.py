"""Training-engine glue: mmengine hooks, loops and checkpoint handling."""
from .checkpoint import (AtomicCheckpointHook, checkpoint_safe_globals,
                         register_safe_checkpoint_loader, safe_torch_load)
from .console import ConsoleProgressHook
from .diagnostics import GradientDiagnosticsHook
from .distributed import (choose_backend, prepare_cpu_distributed,
                          prepare_distributed)
from .hooks import (IterationSeedHook, NonFiniteGuardHook, NonFiniteLossError,
                    iteration_seed)
from .optim_wrapper import AutocastOptimWrapper
from .runner import CheckedRunner
from .threads import CPUThreadsHook
from .visualization_hook import BEVVisualizationHook

register_safe_checkpoint_loader()

__all__ = ['AtomicCheckpointHook', 'checkpoint_safe_globals', 'register_safe_checkpoint_loader',
           'safe_torch_load', 'IterationSeedHook', 'iteration_seed',
           'NonFiniteGuardHook', 'NonFiniteLossError', 'CheckedRunner',
           'prepare_cpu_distributed', 'prepare_distributed', 'choose_backend',
           'AutocastOptimWrapper',
           'GradientDiagnosticsHook', 'CPUThreadsHook', 'BEVVisualizationHook',
           'ConsoleProgressHook']
