"""The BEVFusion examples against mmdetection3d's own BEVFusion project files.

``projects/BEVFusion`` is in no mmdet3d wheel or sdist (1.4.0), so these
tests need an mmdetection3d v1.4.0 checkout at ``MMDET3D_ROOT`` (``make
mmdet3d-checkout`` clones one from GitHub); without it they skip, naming
the variable and the missing folder.  CI reaches package registries only,
not GitHub: there they skip.

Each run is what the examples' headers say: mmdet3d's ``tools/train.py``
from the checkout, through :mod:`iabev_plugin.compat.mmcv_lite`, with the
checkout on ``PYTHONPATH``, in a fresh interpreter, on a synthetic world in
nuScenes format under ``data/nuscenes/`` of the working directory.  A small
user config on top of each example sets what a 2-iteration CPU run needs
(iterations, batch 1, no workers; our converter's root-relative paths; the
images' size; no Swin weights from BEVFusion's URL).

* the camera + LiDAR example builds and runs up to BEVFusion's first
  compiled op (its voxelisation), which raises by name - unless the
  checkout's extension modules are built;
* the camera-only example trains 2 iterations and runs a val pass with our
  nuScenes metric; the checkpoint is BEVFusion's camera branch with our
  view transform (SPM decoders), finite.
"""
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip('mmdet3d', reason='make install-mmdet3d')

from iabev_plugin.engine import safe_torch_load  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / 'examples' / 'mmdet3d'
LIDAR_CAM = EXAMPLES / 'bevfusion_iabev_view_transform.py'
CAMERA = EXAMPLES / 'bevfusion-cam_iabev_view_transform.py'
ROOT = os.environ.get('MMDET3D_ROOT', '')
BEVFUSION = Path(ROOT) / 'projects' / 'BEVFusion' if ROOT else None
if not ROOT:
    pytest.skip('MMDET3D_ROOT is not set: these tests need an mmdetection3d '
                'v1.4.0 checkout holding projects/BEVFusion (make '
                'mmdet3d-checkout; no wheel ships it)',
                allow_module_level=True)
if not BEVFUSION.is_dir():
    pytest.skip(f'MMDET3D_ROOT={ROOT} holds no projects/BEVFusion folder '
                f'({BEVFUSION} is missing): point it at an mmdetection3d '
                'v1.4.0 checkout (make mmdet3d-checkout)',
                allow_module_level=True)

ITERS = 2
TIMEOUT_S = 3000     # Swin-T on 6 cameras, twice, and a val pass on 2 cores
# the world: 450x800 images (half nuScenes'), so BEVFusion's resize ranges,
# made for 900x1600, are doubled
IMAGE_SIZE = (450, 800)
WORLD = dict(num_scenes=2, num_val_scenes=1, samples_per_scene=2, num_cams=6,
             image_size=IMAGE_SIZE, seed=0, version='v1.0-trainval',
             lidar_azimuth_bins=360)
USER_CONFIG = '''\
_base_ = ['{base}']
train_cfg = dict(_delete_=True, type='IterBasedTrainLoop', max_iters={iters},
                 val_interval={iters})
param_scheduler = []
default_hooks = dict(logger=dict(interval=1),
                     checkpoint=dict(interval={iters}, by_epoch=False))
log_processor = dict(by_epoch=False)
model = dict(img_backbone=dict(init_cfg=None))   # no download
# our converter's info files hold root-relative paths (mmdet3d's hold bare
# file names under these prefixes)
_prefix = dict(pts='', sweeps='', CAM_FRONT='', CAM_FRONT_LEFT='',
               CAM_FRONT_RIGHT='', CAM_BACK='', CAM_BACK_LEFT='',
               CAM_BACK_RIGHT='')
_aug = dict(train=dict(resize_lim=[0.76, 1.10]),
            test=dict(resize_lim=[0.96, 0.96]))


def _resized(pipeline, which):
    return [dict(s, **_aug[which]) if s['type'] == 'ImageAug3D' else s
            for s in pipeline]


train_dataloader = dict(
    batch_size=1, num_workers=0, persistent_workers=False,
    dataset=dict(dataset=dict(
        data_prefix=_prefix,
        pipeline=_resized(_base_.train_pipeline, 'train'))))
val_dataloader = dict(
    batch_size=1, num_workers=0, persistent_workers=False,
    dataset=dict(data_prefix=_prefix,
                 pipeline=_resized(_base_.test_pipeline, 'test')))
test_dataloader = val_dataloader
'''


@pytest.fixture(scope='module')
def nuscenes_cwd(tmp_path_factory) -> Path:
    """A working directory whose ``data/nuscenes`` is a synthetic world with
    its info files (``nuscenes_infos_{train,val}.pkl``), as BEVFusion's
    configs expect."""
    from iabev_plugin.datasets.converters import create_nuscenes_infos
    from iabev_plugin.datasets.synthetic import make_synthetic_world
    cwd = tmp_path_factory.mktemp('bevfusion')
    root = make_synthetic_world(cwd / 'data' / 'nuscenes', progress=False,
                                **WORLD)
    create_nuscenes_infos(root, WORLD['version'], root, prefix='nuscenes',
                          progress=False)
    return cwd


def _train(example: Path, cwd: Path, name: str) -> subprocess.CompletedProcess:
    config = cwd / f'{name}.py'
    config.write_text(USER_CONFIG.format(base=example, iters=ITERS))
    cmd = [sys.executable, '-m', 'iabev_plugin.compat.mmcv_lite',
           str(Path(ROOT) / 'tools' / 'train.py'), str(config),
           '--work-dir', str(cwd / name)]
    env = dict(os.environ, MMDET3D_ROOT=ROOT,
               PYTHONPATH=os.pathsep.join([str(REPO), ROOT]),
               OMP_NUM_THREADS='1', IABEV_CPU_THREADS='1',
               CUDA_VISIBLE_DEVICES='')
    return subprocess.run(cmd, cwd=str(cwd), env=env, capture_output=True,
                          text=True, timeout=TIMEOUT_S)


def _extension_built() -> bool:
    ops = BEVFUSION / 'bevfusion' / 'ops'
    return any(ops.glob('voxel/voxel_layer*.so'))


def test_lidar_cam_example_runs_up_to_the_first_compiled_op(nuscenes_cwd):
    if _extension_built():
        pytest.skip(f'{BEVFUSION}: the extension modules are built; this '
                    'test is of the stand-in')
    proc = _train(LIDAR_CAM, nuscenes_cwd, 'lidar_cam')
    output = proc.stdout + proc.stderr
    assert proc.returncode != 0, output[-3000:]
    # the config, BEVFusion's modules and the data all built; the camera
    # branch with our view transform ran; the LiDAR branch's voxelisation
    # is the first compiled op and says so
    assert 'BEVFusionOpUnavailable' in output, output[-3000:]
    assert 'voxel_layer.hard_voxelize is a compiled op' in output
    assert 'setup.py develop' in output
    assert 'MmcvLiteOpUnavailable' not in output


def test_camera_only_example_trains_and_validates(nuscenes_cwd):
    proc = _train(CAMERA, nuscenes_cwd, 'camera')
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output[-4000:]
    assert 'OpUnavailable' not in output
    logs = list((nuscenes_cwd / 'camera').glob('*/*.log'))
    assert len(logs) == 1
    text = logs[0].read_text()
    iters = re.findall(r'Iter\(train\) \[(\d+)/(\d+)\]', text)
    assert iters == [(str(i), str(ITERS)) for i in range(1, ITERS + 1)]
    losses = [float(v) for v in re.findall(
        r'Iter\(train\).*? loss: ([\d.]+)', text)]
    assert len(losses) == ITERS and all(math.isfinite(v) for v in losses)
    val = re.search(r'Iter\(val\) \[\d+/\d+\].*NuScenes/NDS: ([\d.]+)', text)
    assert val, text[-3000:]
    assert 0.0 <= float(val.group(1)) <= 1.0
    state = safe_torch_load(str(nuscenes_cwd / 'camera' /
                                f'iter_{ITERS}.pth'))['state_dict']
    # BEVFusion's camera branch, our view transform with SPM, no LiDAR
    assert any(k.startswith('img_backbone.') for k in state)
    assert any(k.startswith('view_transform.depth_net.decoders.')
               for k in state)
    assert any(k.startswith('bbox_head.') for k in state)
    assert not any(k.startswith(('pts_voxel_encoder.', 'pts_middle_encoder.',
                                 'fusion_layer.')) for k in state)
    assert all(torch.isfinite(v).all() for v in state.values()
               if v.is_floating_point())
