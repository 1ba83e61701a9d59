"""Self-Boosting Learning (SBL): sparse, iterative temporal stereo for the
object pixels of frame T against frame T-1 (IA-BEV, "Self-Boosting
Learning").

For the P object pixels of an :class:`ObjectPixels` set (at the stride of the
output depth grid, e.g. 16) and stereo features of both frames (any finer
stride, e.g. 4)::

    round r = 0 .. rounds-1, active pixels P_r (P_0 = all object pixels):
      hypotheses H_r (P_r, L_r): round 0 uniform over the depth range
          [first, last bin centre]; round r > 0 uniform over
          [mu - 3 sigma, mu + 3 sigma] of the previous round, clipped;
      sparse cost volume V (P_r, L_r, C_v): every (pixel, hypothesis) is
          warped into T-1 (ops.homography), T-1 features are sampled there
          (bilinear) and combined with the T feature of the pixel (group-wise
          correlation, plain correlation or concat + MLP); the pixel is its
          cell centre (``cost_sampling='centre'``) or, with ``'cell_mean'``,
          the cost is the mean over the (s / s_f)^2 stereo-feature cells
          inside the output cell, each warped at the same hypothesis depth;
      matching logits: submanifold sparse 3D convolutions over
          (hypothesis index, v, u) among the active sites (ops.sparse_conv),
          then S = softmax over the hypotheses of each pixel;
      mu = sum_j H[j] S[j],  sigma^2 = sum_j (H[j] - mu)^2 S[j]  (no grad);
      pixels with sigma < sigma_thr are done (their estimate is this round's
      S); the others go on to round r + 1.  In the last round every pixel
      still active is done.

Every pixel's final S (at its own hypotheses) is linearly interpolated in
depth onto the D predefined bin centres (zero outside the round's hypothesis
range) and renormalised: ``stereo_prob`` (P, D).  The paper sums the mono and
stereo depth estimates; here the sum is taken in log space,
``stereo_logits = log(stereo_prob + log_eps)``, to be *added to the mono
depth logits* at the object pixels (:func:`add_stereo_logits`), so the final
depth is ``softmax(mono + stereo_logits) ~ softmax(mono) * (stereo_prob +
log_eps)``: the stereo estimate sharpens the mono one where it is confident
and, thanks to ``log_eps``, never zeroes it (a product of experts; the mono
gradient survives outside the stereo range).

Gradients flow into both frames' stereo features (T-1 unless
``detach_prev``), the cost MLP and the sparse convs; mu, sigma, the pixel
selection and the next round's hypotheses are constants (no grad).
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from mmengine.model import BaseModule
from torch import Tensor

from iabev_plugin.models.backbones.norm import build_norm_layer
from iabev_plugin.ops.homography import (MIN_PREV_DEPTH, bilinear_sample,
                                         pixels_to_cells,
                                         warp_depth_hypotheses)
from iabev_plugin.ops.sparse_conv import SparseSites, SubMConv3d
from iabev_plugin.registry import MODELS
from iabev_plugin.structures.depth_bins import DEFAULT_DEPTH_BINS, DepthBins
from iabev_plugin.structures.object_pixels import ObjectPixels

__all__ = ['SelfBoostingStereo', 'SparseMatcher', 'add_stereo_logits',
           'fuse_stereo', 'round0_hypotheses', 'stereo_baseline',
           'scatter_object_pixels', 'hypotheses_to_bins',
           'hypotheses_to_bins_at']

COSTS = ('group_correlation', 'correlation', 'concat')
SCORES = ('conv', 'correlation')
BACKENDS = ('torch', 'spconv', 'dense')
MAX_ROUNDS = 3
# units of ``sigma_thr`` (docs/readings.md, "sigma_t against hypothesis spacing")
SIGMA_UNITS = ('metre', 'step')
# readings of "summing up the predicted monocular and stereo depths"
# (docs/readings.md, "Fusion")
FUSIONS = ('product', 'prob_sum', 'logit_sum')
# where the cost of an output cell is taken (docs/readings.md, "Cost volume"):
# one sample at the cell centre, or the mean over the stereo cells it covers
COST_SAMPLINGS = ('centre', 'cell_mean')
# spacing of round 0's hypotheses over [first, last bin centre]: uniform in
# depth (the paper's reading) or uniform in inverse depth (equal steps of the
# image displacement of a match, as plane-sweep MVS spaces its planes)
HYPOTHESIS_SPACINGS = ('uniform', 'inverse')
# Cell coordinate that samples zeros (far outside any map): hypotheses that
# land behind the T-1 camera.
_OUTSIDE_CELL = -1e6
# Bin centres this close (in hypothesis steps) outside a range still count as
# inside it: the range ends of round 0 are bin centres, up to rounding.
_RANGE_TOL = 1e-4
# eps of the L2 normalisation of ``normalize=True`` (zero vectors stay zero).
_NORM_EPS = 1e-6
# Floor of the interpolated mass sum before renormalising (the range always
# contains a bin centre, so this only guards rounding).
_MIN_MASS = 1e-12


def scatter_object_pixels(values: Tensor, objects: ObjectPixels,
                          fill: float = 0.0) -> Tensor:
    """(P, D) per-object-pixel values -> (num_images, D, H, W), ``fill``
    elsewhere (differentiable in ``values``)."""
    if values.dim() != 2 or values.shape[0] != objects.num_pixels:
        raise ValueError(f'scatter_object_pixels: values expected '
                         f'({objects.num_pixels}, D), got '
                         f'{tuple(values.shape)}')
    h, w = objects.feat_hw
    d = values.shape[1]
    flat = values.new_full((objects.num_cells, d), fill)
    flat = flat.index_copy(0, objects.pixel_index, values)
    return flat.view(objects.num_images, h, w, d).permute(0, 3, 1, 2)


def add_stereo_logits(mono_logits: Tensor, stereo_logits: Tensor,
                      objects: ObjectPixels) -> Tensor:
    """Mono depth logits (num_images, D, H, W) plus the stereo logits (P, D)
    at the object pixels (the paper's sum of the two estimates, in log
    space); background pixels are unchanged."""
    expected = (objects.num_images, stereo_logits.shape[1]) + objects.feat_hw
    if tuple(mono_logits.shape) != expected:
        raise ValueError(f'add_stereo_logits: mono_logits expected '
                         f'{expected}, got {tuple(mono_logits.shape)}')
    return mono_logits + scatter_object_pixels(stereo_logits, objects)


def fuse_stereo(mono_logits: Tensor, stereo: Dict[str, Tensor],
                objects: ObjectPixels, fusion: str = 'product') -> Tensor:
    """Final depth logits (num_images, D, H, W) from the mono logits and
    SBL's output at the object pixels; background pixels keep the mono
    logits.  Readings of the paper's "summing up the predicted monocular and
    stereo depths" (``docs/readings.md``):

    * ``'product'``: ``mono + log(stereo_prob + log_eps)``, a product of
      experts (softmax of the sum = softmax(mono) * stereo, renormalised);
      bins outside the stereo range lose ~log(1/log_eps) nats.
    * ``'prob_sum'``: the sum of the two distributions, renormalised,
      ``log((softmax(mono) + stereo_prob) / 2)``: a mixture; a GT bin outside
      the stereo range keeps at least half of the mono mass.
    * ``'logit_sum'``: ``mono + stereo_prob``, the stereo scores added to the
      logits as BEVStereo adds its stereo term (a bounded, <= 1 nat, boost).
    """
    if fusion not in FUSIONS:
        raise ValueError(f'stereo fusion: expected one of {FUSIONS}, got '
                         f'{fusion!r}')
    if fusion == 'product':
        return add_stereo_logits(mono_logits, stereo['stereo_logits'], objects)
    if fusion == 'logit_sum':
        return add_stereo_logits(mono_logits, stereo['stereo_prob'], objects)
    expected = (objects.num_images, stereo['stereo_prob'].shape[1]) + \
        objects.feat_hw
    if tuple(mono_logits.shape) != expected:
        raise ValueError(f'fuse_stereo: mono_logits expected {expected}, got '
                         f'{tuple(mono_logits.shape)}')
    cell = objects.pixel_index % (objects.feat_hw[0] * objects.feat_hw[1])
    flat = mono_logits.flatten(2)                          # (M, D, H*W)
    mono_at = flat[objects.pixel_image(), :, cell]         # (P, D)
    mixed = 0.5 * (mono_at.float().softmax(1) + stereo['stereo_prob'].float())
    fused = torch.log(mixed.clamp_min(torch.finfo(mixed.dtype).tiny))
    delta = (fused.to(mono_logits.dtype) - mono_at)
    valid = stereo.get('stereo_valid')
    if valid is not None:
        # pixels without stereo (zero baseline, masked) keep the mono logits
        delta = delta * valid[:, None].to(delta.dtype)
    return mono_logits + scatter_object_pixels(delta, objects)


def hypotheses_to_bins(prob: Tensor, lo: Tensor, hi: Tensor,
                       centers: Tensor) -> Tensor:
    """Linear interpolation in depth of per-pixel hypothesis probabilities
    onto fixed bin centres, renormalised.

    Args:
        prob: (P, L) probabilities at ``L`` hypotheses uniform in
            ``[lo, hi]`` (``h_j = lo + (hi - lo) j / (L - 1)``).
        lo, hi: (P,) hypothesis range, ``hi > lo``.
        centers: (D,) bin centres.

    Returns:
        (P, D): ``prob`` interpolated at every centre inside ``[lo, hi]``,
        zero outside, divided by its sum over the D bins.
    """
    num_l = prob.shape[1]
    t = (centers - lo[:, None]) / (hi - lo)[:, None] * (num_l - 1)
    inside = (t >= -_RANGE_TOL) & (t <= num_l - 1 + _RANGE_TOL)
    t = t.clamp(0, num_l - 1)
    j0 = t.floor().long().clamp_(max=num_l - 2)
    frac = (t - j0).to(prob.dtype)
    val = prob.gather(1, j0) * (1 - frac) + prob.gather(1, j0 + 1) * frac
    val = val * inside
    return val / val.sum(1, keepdim=True).clamp_min(_MIN_MASS)



def hypotheses_to_bins_at(prob: Tensor, hyps: Tensor,
                          centers: Tensor) -> Tensor:
    """:func:`hypotheses_to_bins` for any increasing hypotheses.

    Args:
        prob: (P, L) probabilities at the hypotheses ``hyps``.
        hyps: (P, L) strictly increasing depths of every pixel.
        centers: (D,) bin centres.

    Returns:
        (P, D): ``prob`` linearly interpolated in depth between the two
        hypotheses around every centre inside ``[hyps[:, 0], hyps[:, -1]]``,
        zero outside, divided by its sum over the D bins.
    """
    num_p, num_l = prob.shape
    c = centers[None].expand(num_p, -1).contiguous()
    span = (hyps[:, -1] - hyps[:, 0])[:, None]
    tol = _RANGE_TOL * span / (num_l - 1)
    inside = (c >= hyps[:, :1] - tol) & (c <= hyps[:, -1:] + tol)
    j1 = torch.searchsorted(hyps.contiguous(), c).clamp(1, num_l - 1)
    j0 = j1 - 1
    h0, h1 = hyps.gather(1, j0), hyps.gather(1, j1)
    frac = ((c - h0) / (h1 - h0)).clamp(0, 1).to(prob.dtype)
    val = prob.gather(1, j0) * (1 - frac) + prob.gather(1, j1) * frac
    val = val * inside
    return val / val.sum(1, keepdim=True).clamp_min(_MIN_MASS)


def round0_hypotheses(num: int, depth_min: float, depth_max: float,
                      spacing: str = 'uniform', device=None,
                      dtype: torch.dtype = torch.float32) -> Tensor:
    """(num,) increasing round-0 depth hypotheses on ``[depth_min,
    depth_max]`` (both ends included).

    ``'uniform'``: equal depth steps.  ``'inverse'``: equal steps in 1 /
    depth, so that consecutive hypotheses move a match by about the same
    number of pixels (the parallax of a baseline b at depth z is ~ f b / z):
    near depths, where a 5 m step jumps many stereo cells, get dense
    hypotheses, far ones sparse.
    """
    if spacing not in HYPOTHESIS_SPACINGS:
        raise ValueError(f'round0_hypotheses: spacing expected one of '
                         f'{HYPOTHESIS_SPACINGS}, got {spacing!r}')
    steps = torch.linspace(0, 1, num, device=device, dtype=torch.float64)
    if spacing == 'uniform':
        hyps = depth_min + (depth_max - depth_min) * steps
    else:
        inv = 1.0 / depth_min + (1.0 / depth_max - 1.0 / depth_min) * steps
        hyps = 1.0 / inv
        hyps[0], hyps[-1] = depth_min, depth_max     # exact range ends
    return hyps.to(dtype)


def stereo_baseline(cur2prev_cam: Tensor) -> Tensor:
    """(B, N, 4, 4) camera T -> camera T-1 -> (B*N,) baseline (m): the norm
    of the translation between the two camera centres.  Zero where T-1 is T
    (a scene's first frame repeats its key frame as T-1): there is no
    parallax and no depth to match, whatever the rotation."""
    return cur2prev_cam.reshape(-1, 4, 4)[:, :3, 3].norm(dim=1)

class SparseMatcher(nn.Module):
    """Matching network over the sparse cost volume: ``len(channels)`` blocks
    of submanifold conv (k^3) + norm + ReLU, then a submanifold conv to one
    matching logit per (pixel, hypothesis) site.

    ``forward(features (N, C_v), sites) -> (N,)``;
    ``forward_dense(volume (I, C_v, L, H, W)) -> (I, L, H, W)`` is the same
    network as dense conv3d layers (the conventional dense cost volume;
    identical to ``forward`` when every pixel of the grid is active).
    """

    def __init__(self, in_channels: int, channels: Sequence[int] = (16, 16),
                 kernel_size: int = 3, norm_cfg: Optional[dict] = None,
                 backend: str = 'torch'):
        super().__init__()
        conv_backend = 'spconv' if backend == 'spconv' else 'torch'
        self.kernel_size = int(kernel_size)
        self.convs = nn.ModuleList()
        self.norms = nn.ModuleList()
        c_in = in_channels
        for c in channels:
            self.convs.append(SubMConv3d(c_in, c, kernel_size,
                                         bias=norm_cfg is None,
                                         backend=conv_backend))
            self.norms.append(build_norm_layer(norm_cfg, c)
                              if norm_cfg is not None else nn.Identity())
            c_in = c
        # no bias: a constant logit per site cancels in the softmax over the
        # hypotheses (its gradient would be zero)
        self.out_conv = SubMConv3d(c_in, 1, kernel_size, bias=False,
                                   backend=conv_backend)

    def forward(self, features: Tensor, sites: SparseSites) -> Tensor:
        x = features
        for conv, norm in zip(self.convs, self.norms):
            x = F.relu(norm(conv(x, sites)), inplace=True)
        return self.out_conv(x, sites).squeeze(1)

    def forward_dense(self, volume: Tensor) -> Tensor:
        pad = self.kernel_size // 2
        x = volume
        for conv, norm in zip(self.convs, self.norms):
            x = F.conv3d(x, conv.weight, conv.bias, padding=pad)
            if not isinstance(norm, nn.Identity):
                # BatchNorm1d over (I, C, L*H*W) = BatchNorm3d statistics
                x = norm(x.flatten(2)).view_as(x)
            x = F.relu(x, inplace=True)
        x = F.conv3d(x, self.out_conv.weight, self.out_conv.bias,
                     padding=pad)
        return x.squeeze(1)


@MODELS.register_module()
class SelfBoostingStereo(BaseModule):
    """IA-BEV's Self-Boosting Learning stereo (see the module docstring).

    Args:
        in_channels: C_f of the stereo features of both frames.
        depth_bins: ``[start, stop, step]`` of the D predefined depth bins.
        rounds: iterations (Table 5: 0 = off, 1, 2 (paper), 3).
        num_hypotheses: L_r per round (paper: L0 = 12, L1 = 20); at least
            ``rounds`` counts (the default holds ``MAX_ROUNDS`` of them).
        sigma_thr: a pixel whose matching std (m) is below this is done.
        range_sigmas: half-width of the next round's range in sigmas (3).
        min_half_range: lower bound of that half-width (m); default the bin
            step, so a range always holds bin centres to interpolate onto
            (it only matters for pixels with 3 sigma below the step, i.e.
            with ``sigma_thr`` < step / 3).
        cost: ``'group_correlation'`` (mean of f_T * f_T-1 per channel group),
            ``'correlation'`` (one group) or ``'concat'`` ([f_T, f_T-1] ->
            MLP).
        num_groups: groups of the group-wise correlation.
        concat_channels: hidden and output width of the concat MLP.
        score: ``'conv'`` (sparse 3D conv matcher) or ``'correlation'``
            (parameter-free: the mean correlation / ``temperature`` are the
            logits; needs a correlation cost).
        conv_channels: widths of the matcher's hidden conv blocks.
        kernel_size: sparse conv kernel (odd).
        norm_cfg: matcher norm (``dict(type='BN1d')``; None = no norm, convs
            get a bias).
        temperature: divides the correlation logits of ``score='correlation'``.
        normalize: L2-normalise both feature vectors before the correlation
            (normalised cross-correlation: the mean over groups is the cosine
            similarity; removes the bias of bilinear sampling towards cell
            centres, where interpolated features have the most contrast).
        detach_prev: stop gradients into the T-1 features.
        backend: ``'torch'`` (pure PyTorch sparse conv), ``'spconv'`` (spconv
            2.x, optional) or ``'dense'`` (dense cost volume and conv3d over
            the whole (L, H, W) grid of every image: the conventional
            baseline, equal to the sparse result when the object pixels cover
            every pixel).
        log_eps: ``stereo_logits = log(stereo_prob + log_eps)``.
        sigma_unit: ``'metre'`` (the paper's sigma_t = 1 m as printed) or
            ``'step'``: a pixel is settled when sigma < ``sigma_thr`` times
            its round's hypothesis spacing (round 0's spacing is ~5 m for 12
            hypotheses over 2-58 m, where a 1 m threshold needs ~96 % of the
            mass on one hypothesis).
        cost_sampling: ``'centre'``: one stereo-feature sample per output
            cell, at its centre pixel (bilinear; at stride 16 over stride-4
            features it interpolates the 2 x 2 central cells); ``'cell_mean'``:
            the matching cost of an output cell is the mean of the costs of
            all (s / s_f) x (s / s_f) stereo-feature cells it covers (4 x 4
            at strides 16 / 4), each taken at its own centre in T and warped
            into T-1 at the same depth hypotheses (a fronto-parallel patch);
            costs ``(s / s_f)^2`` times the samples of ``'centre'``.  Needs
            the output stride to be a multiple of the stereo stride.
        hypothesis_spacing: ``'uniform'`` (default, the paper's reading:
            round 0 uniform in depth) or ``'inverse'`` (uniform in inverse
            depth, :func:`round0_hypotheses`).  Why: with a 1.6-5 m ego
            baseline, 12 hypotheses 5 m apart land a median of 2 stereo cells
            from the true match (issue 20), so round 0 cannot resolve near
            objects; equal inverse-depth steps give equal image steps.  Later
            rounds stay uniform in ``mu +- range_sigmas sigma``.
        min_baseline: images whose camera moved less than this (m) between
            T-1 and T (:func:`stereo_baseline`, read from the poses, so it
            holds at inference too) get no stereo: their object pixels keep
            the mono logits (``stereo_valid`` False, zero stereo logits).
            Why: a scene's first frame uses T as T-1; a zero baseline has no
            parallax, every hypothesis warps onto the same pixel and the
            matcher can only learn noise there.  0 (default) = off.
        init_cfg: mmengine init config.
    """

    def __init__(self,
                 in_channels: int = 64,
                 depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                 rounds: int = 2,
                 num_hypotheses: Sequence[int] = (12, 20, 20),
                 sigma_thr: float = 1.0,
                 range_sigmas: float = 3.0,
                 min_half_range: Optional[float] = None,
                 cost: str = 'group_correlation',
                 num_groups: int = 8,
                 concat_channels: int = 16,
                 score: str = 'conv',
                 conv_channels: Sequence[int] = (16, 16),
                 kernel_size: int = 3,
                 norm_cfg: Optional[dict] = dict(type='BN1d'),
                 temperature: float = 1.0,
                 normalize: bool = False,
                 detach_prev: bool = False,
                 backend: str = 'torch',
                 log_eps: float = 1e-4,
                 sigma_unit: str = 'metre',
                 cost_sampling: str = 'centre',
                 hypothesis_spacing: str = 'uniform',
                 min_baseline: float = 0.0,
                 init_cfg: Optional[dict] = None):
        super().__init__(init_cfg=init_cfg)
        bins = DepthBins.of(depth_bins)
        if not 0 <= rounds <= MAX_ROUNDS:
            raise ValueError(f'SelfBoostingStereo.rounds: expected 0..'
                             f'{MAX_ROUNDS}, got {rounds}')
        if len(num_hypotheses) < rounds or any(
                int(n) < 2 for n in num_hypotheses):
            raise ValueError(f'SelfBoostingStereo.num_hypotheses: expected '
                             f'>= {rounds} counts >= 2, got {num_hypotheses}')
        if cost not in COSTS:
            raise ValueError(f'SelfBoostingStereo.cost: expected one of '
                             f'{COSTS}, got {cost!r}')
        if score not in SCORES:
            raise ValueError(f'SelfBoostingStereo.score: expected one of '
                             f'{SCORES}, got {score!r}')
        if score == 'correlation' and cost == 'concat':
            raise ValueError("SelfBoostingStereo: score='correlation' needs "
                             "cost='correlation' or 'group_correlation'")
        if backend not in BACKENDS:
            raise ValueError(f'SelfBoostingStereo.backend: expected one of '
                             f'{BACKENDS}, got {backend!r}')
        if cost == 'group_correlation' and in_channels % num_groups:
            raise ValueError(f'SelfBoostingStereo: in_channels {in_channels} '
                             f'is not divisible by num_groups {num_groups}')
        if sigma_thr < 0 or range_sigmas <= 0 or temperature <= 0 or \
                log_eps <= 0:
            raise ValueError('SelfBoostingStereo: expected sigma_thr >= 0, '
                             'range_sigmas > 0, temperature > 0, log_eps > 0')
        self.in_channels = int(in_channels)
        self.depth_bins = bins.as_tuple()
        self.rounds = int(rounds)
        self.num_hypotheses = tuple(int(n) for n in num_hypotheses)
        self.sigma_thr = float(sigma_thr)
        self.range_sigmas = float(range_sigmas)
        self.min_half_range = float(bins.step if min_half_range is None
                                    else min_half_range)
        self.cost = cost
        self.num_groups = 1 if cost == 'correlation' else int(num_groups)
        self.score = score
        self.temperature = float(temperature)
        self.normalize = bool(normalize)
        if self.normalize and cost == 'concat':
            raise ValueError("SelfBoostingStereo: normalize=True needs a "
                             "correlation cost")
        self.detach_prev = bool(detach_prev)
        self.backend = backend
        self.log_eps = float(log_eps)
        if sigma_unit not in SIGMA_UNITS:
            raise ValueError(f'SelfBoostingStereo.sigma_unit: expected one of '
                             f'{SIGMA_UNITS}, got {sigma_unit!r}')
        self.sigma_unit = sigma_unit
        if cost_sampling not in COST_SAMPLINGS:
            raise ValueError(f'SelfBoostingStereo.cost_sampling: expected one '
                             f'of {COST_SAMPLINGS}, got {cost_sampling!r}')
        self.cost_sampling = cost_sampling
        if hypothesis_spacing not in HYPOTHESIS_SPACINGS:
            raise ValueError(f'SelfBoostingStereo.hypothesis_spacing: expected '
                             f'one of {HYPOTHESIS_SPACINGS}, got '
                             f'{hypothesis_spacing!r}')
        self.hypothesis_spacing = hypothesis_spacing
        if not min_baseline >= 0:
            raise ValueError(f'SelfBoostingStereo.min_baseline: expected >= 0 '
                             f'(m), got {min_baseline}')
        self.min_baseline = float(min_baseline)
        centers = bins.centers(dtype=torch.float64)
        self.num_bins = len(centers)
        self.depth_min = float(centers[0])
        self.depth_max = float(centers[-1])
        self.register_buffer('bin_centers', centers.float(), persistent=False)

        self.cost_mlp: Optional[nn.Module] = None
        if cost == 'concat':
            self.cost_mlp = nn.Sequential(
                nn.Linear(2 * in_channels, concat_channels),
                nn.ReLU(inplace=True),
                nn.Linear(concat_channels, concat_channels))
            cost_channels = concat_channels
        else:
            cost_channels = self.num_groups
        self.matcher: Optional[SparseMatcher] = None
        if score == 'conv' and self.rounds > 0:
            self.matcher = SparseMatcher(cost_channels, conv_channels,
                                         kernel_size, norm_cfg, backend)

    # ------------------------------------------------------------- pieces --
    def _cost_volume(self, f_cur: Tensor, f_prev: Tensor) -> Tensor:
        """f_cur (P, C), f_prev (P, L, C) -> V (P, L, C_v)."""
        p, num_l, c = f_prev.shape
        if self.cost_mlp is not None:
            pair = torch.cat([f_cur[:, None].expand(p, num_l, c), f_prev], -1)
            return self.cost_mlp(pair)
        g = self.num_groups
        if self.normalize:
            # unit feature vectors scaled by C: the mean over the groups of
            # the group-wise correlation is then the cosine similarity
            f_cur = F.normalize(f_cur, dim=-1, eps=_NORM_EPS) * c
            f_prev = F.normalize(f_prev, dim=-1, eps=_NORM_EPS)
        prod = f_cur[:, None] * f_prev                       # (P, L, C)
        return prod.view(p, num_l, g, c // g).mean(-1)

    def _sample_offsets(self, stride: float, stride_s: float,
                        dtype: torch.dtype, device) -> Tensor:
        """(Q, 2) pixel offsets ``(du, dv)`` from an output cell's centre
        pixel to the centres of the stereo cells whose cost it takes: one
        zero offset for ``'centre'``; for ``'cell_mean'`` the Q = k^2 cells
        of the k = stride / stride_s grid it covers
        (``(i + 0.5) stride_s - stride / 2``, i = 0 .. k-1)."""
        if self.cost_sampling == 'centre':
            return torch.zeros((1, 2), dtype=dtype, device=device)
        k = stride / stride_s
        if k < 1 or not math.isclose(k, round(k)):
            raise ValueError(
                f"SelfBoostingStereo(cost_sampling='cell_mean'): the output "
                f'stride {stride} must be a multiple of the stereo feature '
                f'stride {stride_s}')
        k = int(round(k))
        steps = (torch.arange(k, dtype=dtype, device=device) + 0.5) * \
            stride_s - stride / 2
        dv, du = torch.meshgrid(steps, steps, indexing='ij')
        return torch.stack([du.reshape(-1), dv.reshape(-1)], -1)

    def _cell_cost(self, feat_prev: Tensor, f_cur: Tensor, uv: Tensor,
                   hyps: Tensor, img: Tensor, mats: Sequence[Tensor],
                   stride_s: float) -> Tensor:
        """Matching cost of P output cells at their hypotheses.

        Args:
            feat_prev: (I, C_f, H_s, W_s) features of the frame matched
                against.
            f_cur: (P, Q, C_f) reference features at the Q sample positions.
            uv: (P, Q, 2) augmented pixels of those positions.
            hyps: (P, L) depth hypotheses of each cell (reference camera).
            img: (P,) image index.
            mats: ``cam2img_cur, img_aug_cur, cur2prev_cam, cam2img_prev,
                img_aug_prev`` (I, 4, 4).

        Returns:
            (P, L, C_v) cost, the mean over the Q positions.
        """
        p, q, c = f_cur.shape
        num_l = hyps.shape[1]
        uv_prev, z_prev = warp_depth_hypotheses(
            uv.reshape(p * q, 2), hyps.repeat_interleave(q, 0),
            img.repeat_interleave(q), *mats)
        cells = pixels_to_cells(uv_prev, stride_s)
        cells = torch.where((z_prev > MIN_PREV_DEPTH)[..., None], cells,
                            torch.full_like(cells, _OUTSIDE_CELL))
        f_prev = bilinear_sample(feat_prev, img.repeat_interleave(q), cells)
        cost = self._cost_volume(f_cur.reshape(p * q, c), f_prev)
        if q == 1:
            return cost
        return cost.view(p, q, num_l, -1).mean(1)

    def _match_logits(self, cost: Tensor, columns: Tensor,
                      objects: ObjectPixels, flat_pixel: Tensor) -> Tensor:
        """Cost (P_r, L, C_v) -> matching logits (P_r, L)."""
        p, num_l, c = cost.shape
        if self.score == 'correlation':
            return cost.mean(-1) / self.temperature
        if self.backend == 'dense':
            h, w = objects.feat_hw
            vol = cost.new_zeros((objects.num_cells, num_l, c))
            vol = vol.index_copy(0, flat_pixel, cost)
            vol = vol.view(objects.num_images, h, w, num_l, c).permute(
                0, 4, 3, 1, 2).contiguous()              # (I, C_v, L, H, W)
            logits = self.matcher.forward_dense(vol)         # (I, L, H, W)
            logits = logits.permute(0, 2, 3, 1).reshape(-1, num_l)
            return logits.index_select(0, flat_pixel)
        sites = SparseSites.from_columns(columns, num_l, objects.feat_hw,
                                         objects.num_images, validate=False)
        return self.matcher(cost.reshape(p * num_l, c), sites).view(p, num_l)

    def _zero_anchor(self, *tensors: Tensor) -> Tensor:
        """0-valued scalar connected to the inputs and every parameter, so an
        empty output still back-propagates (finite, zero) gradients and DDP
        sees every parameter used."""
        total = sum(t.sum() for t in tensors if t.requires_grad) * 0.0
        for param in self.parameters():
            if param.requires_grad:
                total = total + param.sum() * 0.0
        return total

    @staticmethod
    def _moments(prob: Tensor, hyps: Tensor) -> Tuple[Tensor, Tensor]:
        mu = (hyps * prob).sum(1)
        var = ((hyps - mu[:, None]) ** 2 * prob).sum(1)
        return mu, var.clamp_min(0).sqrt()

    # ------------------------------------------------------------ forward --
    def forward(self, feat_cur: Tensor, feat_prev: Tensor,
                cam2img_cur: Tensor, cam2img_prev: Tensor,
                img_aug_cur: Tensor, img_aug_prev: Tensor,
                cur2prev_cam: Tensor, objects: ObjectPixels,
                exclude: Optional[Tensor] = None) -> dict:
        """Stereo depth of the object pixels.

        Args:
            feat_cur, feat_prev: (B*N, C_f, H_s, W_s) stereo features of
                frames T and T-1 at stride ``img_h / H_s`` (e.g. 4).
            cam2img_cur, cam2img_prev: (B, N, 4, 4) camera -> original image.
            img_aug_cur, img_aug_prev: (B, N, 4, 4) original -> augmented
                image.
            cur2prev_cam: (B, N, 4, 4) camera n at T -> camera n at T-1.
            objects: object pixels of frame T on the output depth grid
                (``objects.feat_hw``, ``objects.stride``).
            exclude: optional (P,) bool, object pixels to give no stereo
                (e.g. pixels of moving objects in training, where the static
                world warp is wrong); they keep the mono logits like the
                pixels of a zero-baseline image (``min_baseline``).

        "cur" is the reference frame and "prev" the frame it is matched
        against: T and T-1 by default; ``IABEV(stereo_frames='both')`` also
        passes T-1 as "cur" and T as "prev", with T-1's objects and
        ``BatchCameraGeometry.stereo_pair(reference=1)``.

        Returns:
            dict with
            ``stereo_logits`` (P, D) log(stereo_prob + log_eps), to add to the
            mono logits at ``objects.pixel_index`` (:func:`add_stereo_logits`);
            ``stereo_prob`` (P, D) the interpolated stereo distribution;
            ``mu``, ``sigma`` (P,) of each pixel's final round (detached);
            ``final_round`` (P,) int64 round that gave the estimate (-1:
            no stereo); ``stereo_valid`` (P,) bool, pixels that got stereo
            (the others have zero ``stereo_prob`` and ``stereo_logits``, so
            every fusion keeps their mono logits);
            ``record``: one dict per round that ran, with ``pixel_index``
            (P_r,) flat into (B*N, H, W), ``object_pixel`` (P_r,) index into
            the P object pixels, ``hypotheses`` (P_r, L_r), ``mu``, ``sigma``
            (P_r,), ``filtered`` (P_r,) bool (sigma < sigma_thr: done) and
            ``kept`` (= ~filtered: boosted in the next round), all detached,
            and ``log_prob`` (P_r, L_r) the round's log matching
            distribution *with* its graph (what a loss on the matcher itself,
            :class:`~iabev_plugin.models.losses.StereoMatchingLoss`, reads).
            With ``rounds=0`` the logits are zero and the record empty.

        Runs in float32 (or float64 inputs' dtype) even inside
        ``torch.autocast``: the module is sparse and small, and its score
        statistics (softmax over hypotheses, mu, sigma) decide which pixels
        are done.
        """
        dtype = torch.promote_types(feat_cur.dtype, torch.float32)
        with torch.autocast(feat_cur.device.type, enabled=False):
            return self._forward(feat_cur.to(dtype), feat_prev.to(dtype),
                                 cam2img_cur, cam2img_prev, img_aug_cur,
                                 img_aug_prev, cur2prev_cam, objects, exclude)

    def stereo_valid(self, cur2prev_cam: Tensor, objects: ObjectPixels,
                     exclude: Optional[Tensor] = None) -> Tensor:
        """(P,) bool: object pixels that get stereo (a baseline of at least
        ``min_baseline`` in their image and not ``exclude``d)."""
        valid = torch.ones(objects.num_pixels, dtype=torch.bool,
                           device=objects.pixel_index.device)
        if self.min_baseline > 0:
            base = stereo_baseline(cur2prev_cam.float())
            valid &= base[objects.pixel_image()] >= self.min_baseline
        if exclude is not None:
            if exclude.dtype != torch.bool or \
                    tuple(exclude.shape) != (objects.num_pixels,):
                raise ValueError(f'SelfBoostingStereo: exclude expected a '
                                 f'({objects.num_pixels},) bool mask, got '
                                 f'{tuple(exclude.shape)} {exclude.dtype}')
            valid &= ~exclude.to(valid.device)
        return valid

    def _forward(self, feat_cur: Tensor, feat_prev: Tensor,
                 cam2img_cur: Tensor, cam2img_prev: Tensor,
                 img_aug_cur: Tensor, img_aug_prev: Tensor,
                 cur2prev_cam: Tensor, objects: ObjectPixels,
                 exclude: Optional[Tensor] = None) -> dict:
        stride_s = self._check_inputs(feat_cur, feat_prev, cam2img_cur,
                                      cam2img_prev, img_aug_cur, img_aug_prev,
                                      cur2prev_cam, objects)
        num_p, num_d = objects.num_pixels, self.num_bins
        device, dtype = feat_cur.device, feat_cur.dtype
        if self.detach_prev:
            feat_prev = feat_prev.detach()
        valid = self.stereo_valid(cur2prev_cam, objects, exclude)
        if self.rounds == 0 or num_p == 0:
            anchor = self._zero_anchor(feat_cur, feat_prev)
            logits = feat_cur.new_zeros((num_p, num_d)) + anchor
            return dict(
                stereo_logits=logits,
                stereo_prob=feat_cur.new_full((num_p, num_d), 1.0 / num_d),
                mu=feat_cur.new_zeros(num_p), sigma=feat_cur.new_zeros(num_p),
                final_round=torch.full((num_p,), -1, dtype=torch.long,
                                       device=device),
                record=[])
        active = valid.nonzero().squeeze(1)
        if active.numel() == 0:      # no pixel can match: all keep mono
            anchor = self._zero_anchor(feat_cur, feat_prev)
            return dict(
                stereo_logits=feat_cur.new_zeros((num_p, num_d)) + anchor,
                stereo_prob=feat_cur.new_zeros((num_p, num_d)),
                mu=feat_cur.new_zeros(num_p), sigma=feat_cur.new_zeros(num_p),
                final_round=torch.full((num_p,), -1, dtype=torch.long,
                                       device=device),
                stereo_valid=valid, record=[])

        mats = [m.reshape(-1, 4, 4).to(dtype) for m in (
            cam2img_cur, img_aug_cur, cur2prev_cam, cam2img_prev,
            img_aug_prev)]
        img = objects.pixel_image()
        row, col = objects.pixel_yx()
        s = objects.stride
        uv = torch.stack([(col + 0.5) * s - 0.5, (row + 0.5) * s - 0.5],
                         -1).to(dtype)                                # (P, 2)
        # sample positions of each cell's cost: (P, Q, 2), Q = 1 ('centre')
        uv = uv[:, None] + self._sample_offsets(s, stride_s, dtype, device)
        f_cur = bilinear_sample(feat_cur, img, pixels_to_cells(uv, stride_s))
        columns = torch.stack([img, row, col], -1)
        centers = self.bin_centers.to(device=device, dtype=dtype)

        prob_out = feat_cur.new_zeros((num_p, num_d))
        mu_out = feat_cur.new_zeros(num_p)
        sigma_out = feat_cur.new_zeros(num_p)
        round_out = torch.full((num_p,), -1, dtype=torch.long, device=device)
        record: List[dict] = []
        num_a = active.numel()
        lo = torch.full((num_a,), self.depth_min, device=device, dtype=dtype)
        hi = torch.full((num_a,), self.depth_max, device=device, dtype=dtype)
        for r in range(self.rounds):
            num_l = self.num_hypotheses[r]
            uniform = r > 0 or self.hypothesis_spacing == 'uniform'
            if uniform:
                steps = torch.linspace(0, 1, num_l, device=device, dtype=dtype)
                hyps = lo[:, None] + (hi - lo)[:, None] * steps   # (P_r, L)
            else:
                hyps = round0_hypotheses(
                    num_l, self.depth_min, self.depth_max,
                    self.hypothesis_spacing, device, dtype)[None].expand(
                        active.numel(), num_l)
            cost = self._cell_cost(feat_prev, f_cur[active], uv[active], hyps,
                                   img[active], mats, stride_s)
            logits = self._match_logits(cost, columns[active], objects,
                                        objects.pixel_index[active])
            prob = logits.softmax(1)
            with torch.no_grad():
                mu, sigma = self._moments(prob.detach(), hyps)
                thr = self.sigma_thr
                if self.sigma_unit == 'step':
                    thr = self.sigma_thr * (hi - lo) / (num_l - 1)
                filtered = sigma < thr
                last = r == self.rounds - 1
                done = torch.ones_like(filtered) if last else filtered
                done_idx = done.nonzero().squeeze(1)
            record.append(dict(
                pixel_index=objects.pixel_index[active],
                object_pixel=active, hypotheses=hyps.detach(),
                mu=mu, sigma=sigma, filtered=filtered, kept=~filtered,
                num_hypotheses=num_l, log_prob=logits.log_softmax(1)))
            target = active[done_idx]
            if uniform:
                binned = hypotheses_to_bins(prob[done_idx], lo[done_idx],
                                            hi[done_idx], centers)
            else:
                binned = hypotheses_to_bins_at(prob[done_idx],
                                               hyps[done_idx], centers)
            prob_out = prob_out.index_copy(0, target, binned)
            mu_out[target] = mu[done_idx]
            sigma_out[target] = sigma[done_idx]
            round_out[target] = r
            if last:
                break
            with torch.no_grad():
                keep = (~filtered).nonzero().squeeze(1)
                if keep.numel() == 0:
                    break
                active = active[keep]
                half = (self.range_sigmas * sigma[keep]).clamp_min(
                    self.min_half_range)
                lo = (mu[keep] - half).clamp(self.depth_min, self.depth_max)
                hi = (mu[keep] + half).clamp(self.depth_min, self.depth_max)
        # no object pixel is left without an estimate: the loop ends either
        # at the last round (all done) or when none is kept
        logits_out = torch.log(prob_out + self.log_eps)
        if num_a < num_p:
            # no stereo: zero logits, so the fused depth is the mono one
            logits_out = logits_out * valid[:, None].to(dtype)
        return dict(stereo_logits=logits_out, stereo_prob=prob_out,
                    mu=mu_out, sigma=sigma_out, final_round=round_out,
                    stereo_valid=valid, record=record)

    def _check_inputs(self, feat_cur, feat_prev, cam2img_cur, cam2img_prev,
                      img_aug_cur, img_aug_prev, cur2prev_cam,
                      objects) -> float:
        """Shape checks; returns the stride of the stereo features."""
        if not isinstance(objects, ObjectPixels):
            raise ValueError(f'SelfBoostingStereo: objects must be an '
                             f'ObjectPixels, got {type(objects).__name__}')
        num_img = objects.num_images
        if feat_cur.dim() != 4 or feat_cur.shape[:2] != (
                num_img, self.in_channels):
            raise ValueError(f'SelfBoostingStereo: feat_cur expected '
                             f'({num_img}, {self.in_channels}, H, W), got '
                             f'{tuple(feat_cur.shape)}')
        if feat_prev.shape != feat_cur.shape:
            raise ValueError(f'SelfBoostingStereo: feat_prev expected '
                             f'{tuple(feat_cur.shape)}, got '
                             f'{tuple(feat_prev.shape)}')
        for name, m in (('cam2img_cur', cam2img_cur),
                        ('cam2img_prev', cam2img_prev),
                        ('img_aug_cur', img_aug_cur),
                        ('img_aug_prev', img_aug_prev),
                        ('cur2prev_cam', cur2prev_cam)):
            if m.dim() != 4 or m.shape[-2:] != (4, 4) or \
                    m.shape[0] * m.shape[1] != num_img:
                raise ValueError(f'SelfBoostingStereo: {name} expected (B, N, '
                                 f'4, 4) with B*N = {num_img}, got '
                                 f'{tuple(m.shape)}')
        img_h, img_w = objects.img_hw
        sh, sw = img_h / feat_cur.shape[2], img_w / feat_cur.shape[3]
        if not math.isclose(sh, sw):
            raise ValueError(
                f'SelfBoostingStereo: stereo features {tuple(feat_cur.shape)} '
                f'do not tile the {img_h}x{img_w} image of the object grid '
                f'(strides {sh} vs {sw})')
        return sh
