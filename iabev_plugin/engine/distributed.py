"""Distributed runs on any device: the backend follows the device.

``torchrun ... -m iabev_plugin train CONFIG --launcher pytorch`` works as
printed on a GPU machine and on a CPU-only one:

* the process-group backend is the config's ``env_cfg.dist_cfg.backend`` when
  it sets one, else ``'nccl'`` with CUDA and ``'gloo'`` without (our
  ``default_runtime.py`` sets none);
* on CUDA that choice is written into ``env_cfg.dist_cfg`` and mmengine does
  the rest, unchanged;
* on CPU mmengine 0.10.7 cannot start: its ``init_dist`` calls
  ``torch.cuda.set_device(LOCAL_RANK)`` and its model wrapper passes
  ``device_ids=[LOCAL_RANK]`` to ``DistributedDataParallel``.  The Runner skips
  its own ``init_dist`` when a process group already exists, and a
  ``model_wrapper_cfg`` with ``device_ids=None`` is what DDP wants for CPU
  modules, so this module starts the gloo group and sets that wrapper before
  the Runner is built.
"""
from __future__ import annotations

import datetime
from typing import Optional

import torch
import torch.distributed as dist
from mmengine.config import Config

CPU_BACKEND = 'gloo'
CUDA_BACKEND = 'nccl'
# backends that need a GPU per process
GPU_ONLY_BACKENDS = ('nccl',)


def choose_backend(cfg: Config, cuda: Optional[bool] = None) -> str:
    """The process-group backend of a ``launcher='pytorch'`` run: the
    config's ``env_cfg.dist_cfg.backend`` if set, else by device.

    Raises:
        ValueError: the config sets a GPU-only backend (nccl) and this
            machine has no CUDA device.
    """
    cuda = torch.cuda.is_available() if cuda is None else cuda
    backend = ((cfg.get('env_cfg') or {}).get('dist_cfg') or {}).get('backend')
    if backend is None:
        return CUDA_BACKEND if cuda else CPU_BACKEND
    if not cuda and backend in GPU_ONLY_BACKENDS:
        raise ValueError(
            f'env_cfg.dist_cfg.backend={backend!r} (set by the config) needs '
            f'a GPU per process; this machine has none: remove it (the '
            f'backend then follows the device) or use --cfg-options '
            f'env_cfg.dist_cfg.backend={CPU_BACKEND}')
    return backend


def prepare_distributed(cfg: Config, cuda: Optional[bool] = None) -> None:
    """Set up a ``launcher='pytorch'`` run in place; no-op for other
    launchers.

    With CUDA: ``env_cfg.dist_cfg.backend`` = :func:`choose_backend` (mmengine
    initialises).  Without: the gloo (or configured CPU) process group is
    started from torchrun's ``env://`` variables and
    ``model_wrapper_cfg.device_ids`` is set to None.

    Raises:
        ValueError: see :func:`choose_backend`.
    """
    if cfg.get('launcher', 'none') != 'pytorch':
        return
    cuda = torch.cuda.is_available() if cuda is None else cuda
    backend = choose_backend(cfg, cuda)
    env_cfg = dict(cfg.get('env_cfg') or {})
    dist_cfg = dict(env_cfg.get('dist_cfg') or {}, backend=backend)
    env_cfg['dist_cfg'] = dist_cfg
    cfg.env_cfg = env_cfg
    if cuda:
        return
    kwargs = {k: v for k, v in dist_cfg.items() if k != 'backend'}
    if kwargs.get('timeout') is not None:    # seconds, as in mmengine
        kwargs['timeout'] = datetime.timedelta(seconds=kwargs['timeout'])
    if not dist.is_initialized():
        # env:// rendezvous from torchrun's RANK / WORLD_SIZE / MASTER_*.
        dist.init_process_group(backend=backend, **kwargs)
    wrapper = dict(cfg.get('model_wrapper_cfg') or dict(
        type='MMDistributedDataParallel', broadcast_buffers=False,
        find_unused_parameters=cfg.get('find_unused_parameters', False)))
    wrapper.setdefault('device_ids', None)   # DDP of a CPU module
    cfg.model_wrapper_cfg = wrapper


def prepare_cpu_distributed(cfg: Config) -> None:
    """:func:`prepare_distributed` (the name of earlier releases)."""
    prepare_distributed(cfg)
