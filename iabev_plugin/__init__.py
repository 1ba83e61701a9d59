"""IA-BEV as an mmengine plugin: pure-PyTorch BEVDepth + instance-aware depth.

Importing the package registers every module into the ``iabev`` scope
(see :mod:`iabev_plugin.registry`).
"""
__version__ = '0.1.0'

from . import registry  # noqa: F401,E402
from . import engine  # noqa: F401,E402  (safe checkpoint loading)
from . import datasets  # noqa: F401,E402
from . import models  # noqa: F401,E402
from . import evaluation  # noqa: F401,E402
from .utils.packaged_configs import enable_iabev_config_scope  # noqa: E402

# `iabev::` config bases (the packaged configs, .mim convention)
enable_iabev_config_scope()

__all__ = ['registry', '__version__']
