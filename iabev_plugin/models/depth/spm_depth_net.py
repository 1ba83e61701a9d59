"""IA-BEV's Structural Priors Mining (SPM): category-specific depth decoders.

A drop-in replacement for :class:`DepthNet` that also takes the frame's object
pixel sets (:class:`~iabev_plugin.structures.object_pixels.ObjectPixels`,
docs/architecture.md "Object pixel sets")::

    x, mlp_input -> DepthNet trunk -> depth_feat f (B*N, C_mid, H, W), context
                                   -> shared logits = depth_conv[-1](f)  (B*N, D, H, W)
    object o (group g, box (h, w)):
        gate_o   = sigmoid(se_expand(relu(se_reduce(box_embed(h, w)))))    (C_mid,)
        delta_p  = Conv_g(gate_o * f restricted to o's pixels), at o's pixels p
        logits_p = shared_p + delta_p              (residual=True, the default)
                 = delta_p                         (residual=False, the paper's literal form)
    depth_logits = shared logits with every object pixel's logits replaced
                   ("merging the predicted depth logits of all instances")

The paper's ``SE(F; Linear(b))`` then ``Conv``: ``box_embed`` is the Linear on
the normalised box height and width, the SE gate is BEVDepth's (full width,
ReLU, sigmoid) and is computed once per *object*, then applied to each of the
object's pixels through ``object_id``; the decoders read the shared depth
branch's features before its final logit conv, so they are light heads on the
shared trunk.

Decoder modes (paper Table 4):

* ``'shared'`` (#1): the plain DepthNet output; objects are ignored and no
  decoder is built, so the module equals DepthNet exactly for the same weights.
* ``'parallel'`` (PD, #2): G decoders of the same structure, every one takes
  all objects; their logits (deltas) are averaged.
* ``'category'`` (CD, #3-#5): an object goes only through its group's decoder.

``use_box_embedding=False`` replaces ``box_embed(h, w)`` by a learned per-group
vector (zero-initialised), so the gate is a per-group constant: the same
decoder structure without the object-scale input.

The conv is evaluated only at object pixels (``kernel_size`` k, odd): every
object pixel gathers its k x k neighbourhood from ``f``; neighbours outside the
image or belonging to another object count as zero.  That is exactly a dense
k x k conv (zero padding) over a map holding only that object's gated features,
read at that object's pixels - each object is decoded in isolation (a neighbour
of the same group does not leak in, and its gate would differ anyway), and the
cost grows with the number of object pixels P, not with G * B*N*H*W.
``kernel_size=1`` is a per-pixel Linear on the gathered features.  The default
is 3: the paper's second cue is the objects' inner structure (relative depth),
which a 3x3 neighbourhood sees and a 1x1 decoder does not, at 9x a 1x1's cost
on only P pixels.

Initialisation: with ``residual=True`` the decoders predict a correction on
top of the shared logits and their last conv is zero-initialised (and kept
zero by :meth:`InstanceDepthDecoder.init_weights`), so an untrained SPM equals
the shared DepthNet exactly: loading a BEVDepth checkpoint starts from
BEVDepth's depth and training cannot be destabilised by random decoder
outputs.  The decoder is still the paper's ``Conv(SE(F; Linear(b)))``: the
final logits are ``W_s f + Conv_g(gate * f)``, a 1x1 conv whose weights depend
on the object's group and box.  ``residual=False`` gives the literal form
(decoder logits replace the shared ones, PyTorch's default conv init).

Every decoder runs in every forward, on an empty selection when its group has
no object, so its parameters get zero (not missing) gradients - DDP without
``find_unused_parameters`` works.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F
from mmengine.model import BaseModule, ModuleList

from iabev_plugin.registry import MODELS, build_model
from iabev_plugin.structures.classes import SPM_GROUPS
from iabev_plugin.structures.object_pixels import ObjectPixels

DECODER_MODES = ('category', 'parallel', 'shared')
# where the instance losses' gradient stops (``instance_grad_stop``): nowhere
# (the paper), at the depth net's input (they shape the depth net and its
# decoders, not the image backbone / neck) or at the trunk's features (they
# shape only the decoders and the shared logit conv)
GRAD_STOPS = ('none', 'input', 'trunk')
BOX_DIM = 2  # normalised (box h, box w)


class InstanceDepthDecoder(BaseModule):
    """One lightweight depth decoder: box -> Linear -> SE gate -> conv -> logits.

    Args:
        in_channels: channels C of the shared depth features.
        depth_channels: number of depth bins D.
        kernel_size: k of the conv (odd).
        hidden_channels: ``None``: one k x k conv C -> D (the paper's "a
            convolutional layer"); an int: k x k conv C -> hidden, ReLU,
            1x1 conv hidden -> D.
        use_box_embedding: gate from ``Linear(box_hw)``; ``False``: from a
            learned constant vector (zero-initialised).
        zero_init_last: zero the last conv (residual use, see module doc).
    """

    def __init__(self, in_channels: int, depth_channels: int,
                 kernel_size: int = 3, hidden_channels: Optional[int] = None,
                 use_box_embedding: bool = True, zero_init_last: bool = True,
                 init_cfg: Union[dict, List[dict], None] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        self.in_channels = in_channels
        self.kernel_size = kernel_size
        self.use_box_embedding = use_box_embedding
        self.zero_init_last = zero_init_last
        if use_box_embedding:
            self.box_embed = nn.Linear(BOX_DIM, in_channels)
        else:
            self.group_embed = nn.Parameter(torch.zeros(in_channels))
        self.se_reduce = nn.Linear(in_channels, in_channels)
        self.se_expand = nn.Linear(in_channels, in_channels)
        conv_out = depth_channels if hidden_channels is None else hidden_channels
        self.conv = nn.Conv2d(in_channels, conv_out, kernel_size,
                              padding=kernel_size // 2)
        self.conv_out = (None if hidden_channels is None else
                         nn.Conv2d(hidden_channels, depth_channels, 1))
        self._zero_last()

    @property
    def last_conv(self) -> nn.Conv2d:
        return self.conv if self.conv_out is None else self.conv_out

    def _zero_last(self) -> None:
        if self.zero_init_last:
            nn.init.zeros_(self.last_conv.weight)
            nn.init.zeros_(self.last_conv.bias)

    def init_weights(self) -> None:
        super().init_weights()
        self._zero_last()  # survive a parent's blanket conv init

    def gate(self, box_hw: torch.Tensor) -> torch.Tensor:
        """Per-object SE channel weights, box_hw (O, 2) -> (O, C) in (0, 1)."""
        if self.use_box_embedding:
            embed = self.box_embed(box_hw)
        else:
            embed = self.group_embed.expand(box_hw.shape[0], -1)
        return torch.sigmoid(self.se_expand(F.relu(self.se_reduce(embed))))

    def forward(self, patches: torch.Tensor,
                gate: torch.Tensor) -> torch.Tensor:
        """Decode gathered pixels.

        Args:
            patches: (M, k*k, C) the k x k neighbourhood of each pixel, taps in
                row-major (dy, dx) order, zeros where not the pixel's object.
            gate: (M, C) the SE gate of each pixel's object.

        Returns:
            (M, D) logits (or corrections, when residual) at the M pixels.
        """
        gated = (patches * gate[:, None, :]).flatten(1)          # (M, k*k*C)
        # conv weight (O, C, k, k) -> (O, k, k, C) to match the tap-major layout
        weight = self.conv.weight.permute(0, 2, 3, 1).flatten(1)
        out = F.linear(gated, weight, self.conv.bias)
        if self.conv_out is not None:
            out = F.linear(F.relu(out), self.conv_out.weight.flatten(1),
                           self.conv_out.bias)
        return out


@MODELS.register_module()
class StructuralPriorsDepthNet(BaseModule):
    """DepthNet with IA-BEV's category-specific depth decoders (module doc).

    Args:
        depth_net: config of the shared :class:`DepthNet` (any module with
            ``forward_features`` and ``depth_logit_conv``).
        num_groups: number of SPM groups G (objects' ``group`` in [0, G)).
        decoder_mode: ``'category'``, ``'parallel'`` or ``'shared'``.
        use_box_embedding: gate from the object's box (h, w); ``False``: from
            a learned per-group constant.
        decoder_channels: hidden width of each decoder (``None``: one conv).
        kernel_size: odd k of the decoder conv (3; 1 = per-pixel Linear).
        residual: decoders correct the shared logits, last conv zero-init.
        instance_grad_stop: ``'none'`` (default, the paper: the instance
            losses read the object logits of the forward pass), ``'input'``
            or ``'trunk'`` (:data:`GRAD_STOPS`): the output also holds
            ``instance_logits``, the same logits recomputed from the detached
            depth-net input (``'input'``) or detached trunk features
            (``'trunk'``), for the instance losses to read.  Values are
            identical; only the gradient's reach differs.  Why: issue 20
            measured L_abs's gradient on the shared parameters at ~25
            against ~7 for all detection losses; a stop keeps the instance
            losses from turning the backbone's update away from detection,
            while the decoders (their purpose) still learn from them.  Costs
            one more decoder pass (and with ``'input'`` one more depth-net
            trunk pass) in training.

    ``forward(x (B*N, C_in, H, W), mlp_input (B, N, 27), objects=None)`` ->
    ``dict(depth_logits (B*N, D, H, W), context (B*N, C_ctx, H, W),
    object_logits (P, D))``; ``object_logits[i]`` are the final logits of
    pixel ``objects.pixel_index[i]`` (equal to ``depth_logits`` there; the
    input of instance-level losses), (0, D) without objects.
    """

    def __init__(self,
                 depth_net: dict,
                 num_groups: int = len(SPM_GROUPS),
                 decoder_mode: str = 'category',
                 use_box_embedding: bool = True,
                 decoder_channels: Optional[int] = None,
                 kernel_size: int = 3,
                 residual: bool = True,
                 instance_grad_stop: str = 'none',
                 init_cfg: Union[dict, List[dict], None] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        if instance_grad_stop not in GRAD_STOPS:
            raise ValueError(f'StructuralPriorsDepthNet.instance_grad_stop: '
                             f'expected one of {GRAD_STOPS}, got '
                             f'{instance_grad_stop!r}')
        self.instance_grad_stop = instance_grad_stop
        if decoder_mode not in DECODER_MODES:
            raise ValueError(f'StructuralPriorsDepthNet.decoder_mode: expected '
                             f'one of {DECODER_MODES}, got {decoder_mode!r}')
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f'StructuralPriorsDepthNet.kernel_size: expected '
                             f'an odd positive int, got {kernel_size}')
        if num_groups < 1:
            raise ValueError(f'StructuralPriorsDepthNet.num_groups: expected '
                             f'>= 1, got {num_groups}')
        self.depth_net = build_model(depth_net)
        self.num_groups = num_groups
        self.decoder_mode = decoder_mode
        self.use_box_embedding = use_box_embedding
        self.kernel_size = kernel_size
        self.residual = residual
        if decoder_mode == 'shared':
            self.decoders = None
        else:
            # mmengine's ModuleList passes init_weights on to the decoders
            self.decoders = ModuleList(
                InstanceDepthDecoder(self.depth_net.mid_channels,
                                     self.depth_net.depth_channels,
                                     kernel_size, decoder_channels,
                                     use_box_embedding,
                                     zero_init_last=residual)
                for _ in range(num_groups))
        self._register_load_state_dict_pre_hook(self._plain_depth_net_keys)

    def _plain_depth_net_keys(self, state_dict: dict, prefix: str, *args
                              ) -> None:
        """Load a plain :class:`DepthNet`'s weights into the shared one.

        A BEVDepth checkpoint stores the depth net as ``depth_net.<key>``;
        here it is ``depth_net.depth_net.<key>``.  Keys of the wrapped net
        found one level up (and not already present at their own place) are
        moved down, so ``load_from`` a BEVDepth checkpoint gives IA-BEV
        BEVDepth's depth net exactly; with the zero-initialised residual
        decoders SPM then predicts what BEVDepth predicts.
        """
        inner = prefix + 'depth_net.'
        own = {n.split('.', 1)[0] for n, _ in self.named_children()} | \
            {n for n, _ in self.named_parameters(recurse=False)} | \
            {n for n, _ in self.named_buffers(recurse=False)}
        wanted = set(self.depth_net.state_dict())
        for key in [k for k in state_dict if k.startswith(prefix)]:
            rest = key[len(prefix):]
            if rest.split('.', 1)[0] in own or rest not in wanted or \
                    inner + rest in state_dict:
                continue
            state_dict[inner + rest] = state_dict.pop(key)

    # DepthNet's attributes, so that callers can treat both alike
    @property
    def in_channels(self) -> int:
        return self.depth_net.in_channels

    @property
    def mid_channels(self) -> int:
        return self.depth_net.mid_channels

    @property
    def context_channels(self) -> int:
        return self.depth_net.context_channels

    @property
    def depth_channels(self) -> int:
        return self.depth_net.depth_channels

    def forward(self, x: torch.Tensor, mlp_input: torch.Tensor,
                objects: Optional[ObjectPixels] = None
                ) -> Dict[str, torch.Tensor]:
        """See the class docstring."""
        trunk = self.depth_net.forward_features(x, mlp_input)
        feat = trunk['depth_feat']
        shared = self.depth_net.depth_logit_conv(feat)
        num_images, depth_bins, h, w = shared.shape
        if objects is None:  # no objects: decoders still run, on empty sets
            objects = ObjectPixels.empty(num_images, (h, w), stride=1,
                                         device=x.device)
        self._check_objects(objects, num_images, (h, w))
        out = self._decode(feat, shared, objects)
        out['context'] = trunk['context']
        if self.instance_grad_stop != 'none' and torch.is_grad_enabled() \
                and self.decoders is not None:
            if self.instance_grad_stop == 'input':
                feat_s = self.depth_net.forward_features(
                    x.detach(), mlp_input.detach())['depth_feat']
            else:
                feat_s = feat.detach()
            stopped = self._decode(feat_s,
                                   self.depth_net.depth_logit_conv(feat_s),
                                   objects)
            out['instance_logits'] = stopped['depth_logits']
        return out

    def _decode(self, feat: torch.Tensor, shared: torch.Tensor,
                objects: ObjectPixels) -> Dict[str, torch.Tensor]:
        """Depth features (B*N, C, H, W) and shared logits (B*N, D, H, W) ->
        ``depth_logits`` (the shared logits with the object pixels' decoded
        logits written in) and ``object_logits`` (P, D)."""
        num_images, depth_bins, h, w = shared.shape
        pixel_index, object_id = objects.pixel_index, objects.object_id
        group, box_hw = objects.group, objects.box_hw.to(feat.dtype)
        img, pos = pixel_index // (h * w), pixel_index % (h * w)
        # (P, D) shared logits at the object pixels (advanced indices around a
        # slice put the index dimension first)
        shared_obj = shared.flatten(2)[img, :, pos]
        if self.decoders is None:
            return dict(depth_logits=shared, object_logits=shared_obj)

        nbr_img, nbr_pos, nbr_valid = self._neighbours(
            img, pos, object_id, objects.dense_object_map().view(-1), (h, w))

        # (B*N*H*W, C) channels-last rows: a patch is an index_select of
        # whole (C,) rows (much cheaper than a 3-index gather, same values)
        rows = feat.permute(0, 2, 3, 1).reshape(-1, feat.shape[1])
        nbr_flat = nbr_img * (h * w) + nbr_pos                   # (P, k*k)

        def patches(sel: Optional[torch.Tensor]) -> torch.Tensor:
            """(M, k*k, C) neighbourhoods of the selected pixels."""
            f, v = ((nbr_flat, nbr_valid) if sel is None else
                    (nbr_flat[sel], nbr_valid[sel]))
            taps = rows.index_select(0, f.reshape(-1)).view(
                *f.shape, rows.shape[1])
            return taps * v[..., None].to(feat.dtype)

        if self.decoder_mode == 'parallel':
            all_patches = patches(None)
            delta = torch.stack([
                dec(all_patches, dec.gate(box_hw)[object_id])
                for dec in self.decoders]).mean(0)
        else:  # category: each pixel through its object's group decoder only
            pixel_group = group[object_id]
            order = torch.argsort(pixel_group, stable=True)
            counts = torch.bincount(pixel_group, minlength=self.num_groups)
            sels = torch.split(order, counts.tolist())  # one host sync
            deltas = [dec(patches(sel), dec.gate(box_hw)[object_id[sel]])
                      for sel, dec in zip(sels, self.decoders)]
            delta = shared_obj.new_zeros(shared_obj.shape).index_copy(
                0, order, torch.cat(deltas))
        object_logits = shared_obj + delta if self.residual else delta
        merged = shared.clone()
        merged.view(num_images, depth_bins, h * w)[img, :, pos] = object_logits
        return dict(depth_logits=merged, object_logits=object_logits)

    def _neighbours(self, img: torch.Tensor, pos: torch.Tensor,
                    object_id: torch.Tensor, owner: torch.Tensor,
                    hw: Tuple[int, int]
                    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """k x k neighbourhood of every object pixel: image, flat position and
        validity (inside the image and the same object), each (P, k*k);
        ``owner`` (B*N*H*W,) is the object of every cell, -1 background."""
        h, w = hw
        r = self.kernel_size // 2
        offs = torch.arange(-r, r + 1, device=img.device)
        dy = offs.repeat_interleave(self.kernel_size)   # row-major taps
        dx = offs.repeat(self.kernel_size)
        ny = (pos // w)[:, None] + dy
        nx = (pos % w)[:, None] + dx
        inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        nbr_pos = ny.clamp(0, h - 1) * w + nx.clamp(0, w - 1)
        nbr_img = img[:, None].expand_as(nbr_pos)
        same = owner[nbr_img * (h * w) + nbr_pos] == object_id[:, None]
        return nbr_img, nbr_pos, inside & same

    def _check_objects(self, objects: ObjectPixels, num_images: int,
                       hw: Tuple[int, int]) -> None:
        """``objects`` against the feature map, and its index ranges."""
        name = 'StructuralPriorsDepthNet: objects'
        if objects.num_images != num_images:
            raise ValueError(f'{name}.num_images={objects.num_images}, but x '
                             f'has B*N={num_images} images')
        if tuple(objects.feat_hw) != tuple(hw):
            raise ValueError(f'{name}.feat_hw={tuple(objects.feat_hw)}, but '
                             f'the feature map is {tuple(hw)}')
        # shapes and dtypes are checked by ObjectPixels itself
        num_objects = objects.num_objects
        if objects.num_pixels == 0:
            return
        if num_objects == 0:
            raise ValueError(f'{name}: {objects.num_pixels} pixels but no '
                             f'objects')
        hw_size = hw[0] * hw[1]
        obj_img = objects.image_index[objects.object_id.clamp(0, num_objects - 1)]
        # one host sync for all range checks
        lo_g, hi_g, lo_o, hi_o, lo_p, hi_p, wrong_img = torch.stack([
            objects.group.min(), objects.group.max(),
            objects.object_id.min(), objects.object_id.max(),
            objects.pixel_index.min(), objects.pixel_index.max(),
            (objects.pixel_index // hw_size != obj_img).sum()]).tolist()
        if lo_g < 0 or hi_g >= self.num_groups:
            raise ValueError(f'{name}.group: expected values in [0, '
                             f'{self.num_groups}), got [{lo_g}, {hi_g}]')
        if lo_o < 0 or hi_o >= num_objects:
            raise ValueError(f'{name}.object_id: expected values in [0, '
                             f'{num_objects}), got [{lo_o}, {hi_o}]')
        if lo_p < 0 or hi_p >= num_images * hw_size:
            raise ValueError(f'{name}.pixel_index: expected values in [0, '
                             f'{num_images * hw_size}), got [{lo_p}, {hi_p}]')
        if wrong_img:
            raise ValueError(f'{name}: {wrong_img} pixels lie in another image '
                             f'than their object (image_index)')
