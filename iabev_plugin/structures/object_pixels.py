"""The paper's parsed object set O = {(F_i, b_i)} as flat tensors.

An :class:`ObjectPixels` describes, for the ``num_images = B*N`` images of
one frame, which cells of a feature grid of stride ``s`` belong to which
foreground object (``docs/architecture.md``, "Object pixel sets").  Ragged
per-object pixel lists are stored flat: ``pixel_index`` (P,) indexes the
flattened ``(B*N, H, W)`` grid and ``object_id`` (P,) the per-object arrays
(O,).  A pixel belongs to at most one object; ``InstanceParser`` also gives
every object at least one pixel and ``pixel_index`` in ascending order (both
are conveniences consumers may use, not requirements of the container).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Tuple, Union

import torch

# Per-object fields: (name, trailing shape, dtype).
_OBJECT_FIELDS = (('image_index', (), torch.int64), ('label', (), torch.int64),
                  ('group', (), torch.int64), ('box_hw', (2,), torch.float32),
                  ('box', (4,), torch.float32), ('score', (), torch.float32),
                  ('gt_index', (), torch.int64))
_PIXEL_FIELDS = (('pixel_index', torch.int64), ('object_id', torch.int64))
_TENSOR_FIELDS = tuple(n for n, _ in _PIXEL_FIELDS) + tuple(
    n for n, _, _ in _OBJECT_FIELDS)


@dataclass
class ObjectPixels:
    """Object pixel sets of the ``num_images`` images of one frame.

    Attributes:
        num_images: B*N; image ``i = b * N + n``.
        feat_hw: ``(H, W)`` of the feature grid (image size / ``stride``).
        stride: feature stride ``s`` in augmented-image pixels.
        pixel_index: (P,) int64 flat index into ``(num_images, H, W)``, unique.
        object_id: (P,) int64 object of each pixel, index into the (O,) arrays.
        image_index: (O,) int64 image of the object.
        label: (O,) int64 class index (``NUSCENES_CLASSES`` by default).
        group: (O,) int64 SPM group index.
        box_hw: (O, 2) float32 ``(box h / image H, box w / image W)``.
        box: (O, 4) float32 ``(x1, y1, x2, y2)`` in augmented-image pixels.
        score: (O,) float32 instance score (1 for GT projections).
        gt_index: (O,) int64 index into the sample's ``gt_instances_3d``,
            -1 unknown.

    Construction checks shapes and dtypes (cheap, no device sync);
    :meth:`validate` also checks index ranges and uniqueness.
    """

    num_images: int
    feat_hw: Tuple[int, int]
    stride: int
    pixel_index: torch.Tensor
    object_id: torch.Tensor
    image_index: torch.Tensor
    label: torch.Tensor
    group: torch.Tensor
    box_hw: torch.Tensor
    box: torch.Tensor
    score: torch.Tensor
    gt_index: torch.Tensor

    def __post_init__(self) -> None:
        self.num_images = int(self.num_images)
        self.stride = int(self.stride)
        if len(self.feat_hw) != 2:
            raise ValueError(f'ObjectPixels.feat_hw: expected (H, W), got '
                             f'{self.feat_hw}')
        self.feat_hw = (int(self.feat_hw[0]), int(self.feat_hw[1]))
        if self.num_images < 0 or self.stride <= 0 or min(self.feat_hw) <= 0:
            raise ValueError(
                f'ObjectPixels: expected num_images >= 0, stride > 0 and '
                f'feat_hw > 0, got {self.num_images}, {self.stride}, '
                f'{self.feat_hw}')
        num_pixels = None
        for name, dtype in _PIXEL_FIELDS:
            t = getattr(self, name)
            if t.dim() != 1 or t.dtype != dtype:
                raise ValueError(f'ObjectPixels.{name}: expected (P,) {dtype}, '
                                 f'got {tuple(t.shape)} {t.dtype}')
            if num_pixels is not None and len(t) != num_pixels:
                raise ValueError(f'ObjectPixels.{name}: {len(t)} entries, '
                                 f'pixel_index has {num_pixels}')
            num_pixels = len(t)
        num_objects = len(self.image_index)
        for name, tail, dtype in _OBJECT_FIELDS:
            t = getattr(self, name)
            if tuple(t.shape) != (num_objects,) + tail or t.dtype != dtype:
                raise ValueError(
                    f'ObjectPixels.{name}: expected {(num_objects,) + tail} '
                    f'{dtype}, got {tuple(t.shape)} {t.dtype}')

    # ---------------------------------------------------------------- sizes
    @property
    def num_objects(self) -> int:
        """O."""
        return len(self.image_index)

    @property
    def num_pixels(self) -> int:
        """P."""
        return len(self.pixel_index)

    @property
    def num_cells(self) -> int:
        """``num_images * H * W``, the size of the flat grid."""
        return self.num_images * self.feat_hw[0] * self.feat_hw[1]

    @property
    def img_hw(self) -> Tuple[int, int]:
        """Augmented image size ``(H * s, W * s)``."""
        return (self.feat_hw[0] * self.stride, self.feat_hw[1] * self.stride)

    @property
    def device(self) -> torch.device:
        return self.pixel_index.device

    # ---------------------------------------------------------- construction
    @classmethod
    def empty(cls, num_images: int, feat_hw: Tuple[int, int], stride: int,
              device: Optional[Union[str, torch.device]] = None
              ) -> 'ObjectPixels':
        """A set with O = P = 0."""
        def z(*tail, dtype=torch.int64):
            return torch.zeros((0,) + tail, dtype=dtype, device=device)
        return cls(num_images, feat_hw, stride, pixel_index=z(),
                   object_id=z(), image_index=z(), label=z(), group=z(),
                   box_hw=z(2, dtype=torch.float32),
                   box=z(4, dtype=torch.float32),
                   score=z(dtype=torch.float32), gt_index=z())

    def to(self, device: Union[str, torch.device]) -> 'ObjectPixels':
        """A copy with every tensor on ``device``."""
        return dataclasses.replace(self, **{
            n: getattr(self, n).to(device) for n in _TENSOR_FIELDS})

    # ------------------------------------------------------------ per pixel
    def pixel_image(self) -> torch.Tensor:
        """(P,) int64 image of every pixel."""
        return self.pixel_index // (self.feat_hw[0] * self.feat_hw[1])

    def pixel_yx(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """(P,) row and (P,) column of every pixel in its image's grid."""
        h, w = self.feat_hw
        cell = self.pixel_index % (h * w)
        return cell // w, cell % w

    def pixel_group(self) -> torch.Tensor:
        """(P,) int64 SPM group of every pixel (its object's)."""
        return self.group[self.object_id]

    def pixel_counts(self) -> torch.Tensor:
        """(O,) int64 number of pixels of every object."""
        return torch.bincount(self.object_id, minlength=self.num_objects)

    # ---------------------------------------------------------------- dense
    def dense_mask(self) -> torch.Tensor:
        """(num_images, H, W) bool, True at object pixels."""
        mask = torch.zeros(self.num_cells, dtype=torch.bool, device=self.device)
        mask[self.pixel_index] = True
        return mask.view(self.num_images, *self.feat_hw)

    def dense_object_map(self) -> torch.Tensor:
        """(num_images, H, W) int64 object id of every cell, -1 background."""
        out = torch.full((self.num_cells,), -1, dtype=torch.int64,
                         device=self.device)
        out[self.pixel_index] = self.object_id
        return out.view(self.num_images, *self.feat_hw)

    # ---------------------------------------------------------------- checks
    def validate(self) -> 'ObjectPixels':
        """Check index ranges and pixel uniqueness (syncs with the device);
        raises ValueError, returns ``self``."""
        if self.num_pixels:
            if int(self.pixel_index.min()) < 0 or \
                    int(self.pixel_index.max()) >= self.num_cells:
                raise ValueError(f'ObjectPixels.pixel_index: expected values in '
                                 f'[0, {self.num_cells})')
            if len(torch.unique(self.pixel_index)) != self.num_pixels:
                raise ValueError('ObjectPixels.pixel_index: a pixel belongs to '
                                 'more than one object')
            if int(self.object_id.min()) < 0 or \
                    int(self.object_id.max()) >= self.num_objects:
                raise ValueError(f'ObjectPixels.object_id: expected values in '
                                 f'[0, {self.num_objects})')
            if not bool((self.image_index[self.object_id]
                         == self.pixel_image()).all()):
                raise ValueError('ObjectPixels: a pixel lies in another image '
                                 'than its object')
        if self.num_objects and (int(self.image_index.min()) < 0 or int(
                self.image_index.max()) >= self.num_images):
            raise ValueError(f'ObjectPixels.image_index: expected values in '
                             f'[0, {self.num_images})')
        return self

    # ---------------------------------------------------------------- stride
    def at_stride(self, stride: int) -> 'ObjectPixels':
        """The same objects on the grid of another stride (same image size).

        * Finer (``self.stride = k * stride``): every cell becomes its
          ``k x k`` sub-cells, exactly.
        * Coarser (``stride = k * self.stride``): a coarse cell goes to the
          object holding most of its ``k x k`` sub-cells (ties: the lower
          object id); cells with no object sub-cell stay background.  This is
          a re-expression without the masks: re-parsing the masks at the
          coarse stride (``InstanceParser``) applies its coverage rule instead.
          An object that wins no coarse cell keeps no pixel.

        Per-object fields are unchanged (boxes are in image pixels).
        """
        stride = int(stride)
        if stride == self.stride:
            return self
        img_h, img_w = self.img_hw
        if stride <= 0 or img_h % stride or img_w % stride or (
                self.stride % stride and stride % self.stride):
            raise ValueError(
                f'ObjectPixels.at_stride: stride {stride} must divide or be a '
                f'multiple of {self.stride} and divide the image size '
                f'{img_h}x{img_w}')
        h, w = self.feat_hw
        new_hw = (img_h // stride, img_w // stride)
        img = self.pixel_image()
        y, x = self.pixel_yx()
        if stride < self.stride:
            k = self.stride // stride
            off = torch.arange(k, device=self.device)
            ny = (y[:, None, None] * k + off[None, :, None]).expand(-1, k, k)
            nx = (x[:, None, None] * k + off[None, None, :]).expand(-1, k, k)
            index = (img[:, None, None] * new_hw[0] + ny) * new_hw[1] + nx
            pixel_index = index.reshape(-1)
            object_id = self.object_id.repeat_interleave(k * k)
            order = torch.argsort(pixel_index)
            return dataclasses.replace(
                self, feat_hw=new_hw, stride=stride,
                pixel_index=pixel_index[order], object_id=object_id[order])
        k = stride // self.stride
        coarse = (img * new_hw[0] + y // k) * new_hw[1] + x // k
        # votes per (coarse cell, object), then the winner of every cell
        pair = coarse * max(self.num_objects, 1) + self.object_id
        pairs, votes = torch.unique(pair, return_counts=True)
        cell = pairs // max(self.num_objects, 1)
        obj = pairs % max(self.num_objects, 1)
        num_cells = self.num_images * new_hw[0] * new_hw[1]
        best = torch.zeros(num_cells, dtype=votes.dtype, device=self.device)
        best.scatter_reduce_(0, cell, votes, reduce='amax')
        top = votes == best[cell]
        first = torch.full((num_cells,), self.num_objects, dtype=torch.int64,
                           device=self.device)
        first.scatter_reduce_(0, cell[top], obj[top], reduce='amin')
        keep = top & (obj == first[cell])
        return dataclasses.replace(self, feat_hw=new_hw, stride=stride,
                                   pixel_index=cell[keep],
                                   object_id=obj[keep])
