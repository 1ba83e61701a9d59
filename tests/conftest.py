"""Shared pytest fixtures of the whole test suite.

Threads: ``IABEV_CPU_THREADS=N`` pins torch's intra-op thread count of the
whole run (the session fixture below), of every module that would otherwise
drop to one thread (they take ``suite_threads``) and of the training runs'
``CPUThreadsHook`` (it reads the same variable), so that ``make test`` can
run the numerics-sensitive tests at 1 and at 2 threads.  Unset, modules of
tiny tensors run at one thread (faster on shared cores) and the rest at
torch's default.  The run's header and its last line name the count and
the CPU capability torch dispatches to (``ATEN_CPU_CAPABILITY`` caps it).
"""
from pathlib import Path

import pytest
import torch

from iabev_plugin.engine.threads import PIN_VARIABLE, pinned_threads

# The tiny synthetic world every dataset / converter / pipeline test uses:
# one devkit train-split scene and one val-split scene, six cameras.
# ``data/synth_tiny`` in the repository is rendered with the same parameters.
SYNTH_TINY = dict(num_scenes=2, num_val_scenes=1, samples_per_scene=4, num_cams=6,
                  image_size=(96, 176), seed=0, version='v1.0-trainval',
                  lidar_azimuth_bins=360)


@pytest.fixture(scope='session')
def synthetic_root(tmp_path_factory) -> Path:
    """Dataroot of a tiny synthetic nuScenes world (rendered once per session;
    treat it as read-only)."""
    from iabev_plugin.datasets.synthetic import make_synthetic_world
    return make_synthetic_world(tmp_path_factory.mktemp('synth') / 'synth_tiny',
                                progress=False, **SYNTH_TINY)


@pytest.fixture(scope='session')
def synthetic_infos(synthetic_root, tmp_path_factory) -> dict:
    """Info files of ``synthetic_root`` written by the nuScenes converter:
    ``{'root': Path, 'train': Path, 'val': Path}`` (read-only)."""
    from iabev_plugin.datasets.converters import create_nuscenes_infos
    paths = create_nuscenes_infos(synthetic_root, SYNTH_TINY['version'],
                                  tmp_path_factory.mktemp('synth_infos'),
                                  progress=False)
    return {'root': Path(synthetic_root), **paths}


def _cpu_line() -> str:
    pinned = pinned_threads()
    return (f'torch {torch.__version__}: CPU capability '
            f'{torch.backends.cpu.get_cpu_capability()}, intra-op threads '
            + (f'{pinned} ({PIN_VARIABLE})' if pinned is not None else
               f'{torch.get_num_threads()} (1 in the tiny-tensor modules; '
               f'{PIN_VARIABLE}=N pins all)'))


def pytest_report_header(config):
    return _cpu_line()


def pytest_terminal_summary(terminalreporter):
    # the suite runs with -q (no header): say which CPU path was tested
    terminalreporter.write_line(_cpu_line())


@pytest.fixture(scope='session', autouse=True)
def _pinned_threads():
    """``IABEV_CPU_THREADS=N`` sets torch's count for the whole run."""
    pinned = pinned_threads()
    if pinned is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(pinned)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope='session')
def suite_threads() -> int:
    """Intra-op threads of the modules of tiny tensors: one (more only spin
    on shared cores), or the count pinned by ``IABEV_CPU_THREADS``."""
    pinned = pinned_threads()
    return 1 if pinned is None else pinned


# The numerics-sensitive part of the suite, which `make test` runs again
# under AVX2 kernels at 1 and at 2 threads (Makefile, README "make test"):
# every test of these folders except those marked `main_pass_only`.
NUMERICS_DIRS = ('ops', 'models', 'deploy', 'evaluation')


def pytest_configure(config):
    config.addinivalue_line(
        'markers', 'numerics: compares numbers that depend on the CPU path '
        '(kernels, ISA, thread count); set on every test of tests/'
        + ', tests/'.join(NUMERICS_DIRS) + ' unless main_pass_only')
    config.addinivalue_line(
        'markers', 'main_pass_only(reason): a test of those folders that the '
        "AVX2 / thread-count passes of `make test` skip (reason: why the "
        'main pass suffices, e.g. a trend whose margin dwarfs rounding)')


def pytest_collection_modifyitems(config, items):
    root = Path(__file__).resolve().parent
    numerics = [root / d for d in NUMERICS_DIRS]
    for item in items:
        path = Path(str(item.fspath)).resolve()
        if any(folder in path.parents for folder in numerics) and \
                item.get_closest_marker('main_pass_only') is None:
            item.add_marker(pytest.mark.numerics)
