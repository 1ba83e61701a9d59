"""Batching for multi-camera, two-frame samples."""
from __future__ import annotations

from typing import Sequence

import torch
from mmengine.model import BaseDataPreprocessor

from iabev_plugin.registry import MODELS
from iabev_plugin.structures.camera_geometry import BatchCameraGeometry


@MODELS.register_module()
class BEVDataPreprocessor(BaseDataPreprocessor):
    """Normalise and stack images, stack the camera geometry bundle.

    Input (per sample, from ``PackTemporalInputs``): ``inputs['imgs']``
    (F, N, 3, H, W) uint8 BGR and ``data_sample.geometry`` (dict of tensors).

    Output ``inputs``:
        ``imgs``: (B, F, N, 3, H, W) float, RGB, normalised by mean/std;
        ``geometry``: a :class:`~iabev_plugin.structures.BatchCameraGeometry`
        (every bundle entry stacked over the batch, e.g. ``cam2img``
        (B, F, N, 4, 4), ``bda`` (B, 4, 4), and the image size).

    Args:
        mean, std: per-channel RGB statistics on the 0-255 scale.
        bgr_to_rgb: images are loaded by OpenCV (BGR); backbones expect RGB.
    """

    def __init__(self,
                 mean: Sequence[float] = (123.675, 116.28, 103.53),
                 std: Sequence[float] = (58.395, 57.12, 57.375),
                 bgr_to_rgb: bool = True,
                 non_blocking: bool = False) -> None:
        super().__init__(non_blocking=non_blocking)
        self.register_buffer('mean', torch.tensor(mean).view(3, 1, 1), False)
        self.register_buffer('std', torch.tensor(std).view(3, 1, 1), False)
        self.bgr_to_rgb = bgr_to_rgb

    def forward(self, data: dict, training: bool = False) -> dict:
        data = self.cast_data(data)
        imgs = data['inputs']['imgs']
        if isinstance(imgs, (list, tuple)):
            shapes = {tuple(x.shape) for x in imgs}
            if len(shapes) != 1:
                raise ValueError(f"inputs['imgs']: samples differ in shape "
                                 f'{sorted(shapes)}; expected one (F, N, 3, H, W)')
            imgs = torch.stack(list(imgs))
        if imgs.dim() != 6 or imgs.shape[3] != 3:
            raise ValueError(f"inputs['imgs']: expected (B, F, N, 3, H, W), got "
                             f'{tuple(imgs.shape)}')
        imgs = imgs.float()
        if self.bgr_to_rgb:
            imgs = imgs.flip(3)
        imgs = (imgs - self.mean) / self.std
        samples = data.get('data_samples') or []
        geometry = BatchCameraGeometry.from_samples(
            samples, imgs.shape[-2:]) if samples else {}
        return dict(inputs=dict(imgs=imgs, geometry=geometry),
                    data_samples=samples)

