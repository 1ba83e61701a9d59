"""What the self-boosting stereo gets right and wrong, on object pixels.

For every object pixel (a depth-grid cell of a parsed object) of frame T with
an in-box LiDAR depth ``d`` (the instance losses' ``D_gt``: the nearest point
of the object's GT box in the cell), :class:`StereoDiagnostics` accumulates:

* ``mu_AbsRel``: mean ``|mu - d| / d`` of SBL's final estimate ``mu``;
* ``range_miss``: the share of cells whose ``d`` lies outside the final
  round's hypothesis range ``[lo - step / 2, hi + step / 2]`` (``step`` the
  depth-bin size): there the stereo distribution has no mass at the GT bin
  and, with product fusion, pushes the final depth away from it;
* ``settled_round_r``: the share of cells settled (``sigma < sigma_t``) in
  round r; the rest reached the last round unsettled (``unsettled``);
* ``mono_AbsRel`` / ``final_AbsRel``: the expected depth of the mono logits
  and of the final (fused) logits against ``d``;
* the median ``sigma`` of the final estimates;
* ``stereo_share``: the share of cells that got stereo at all (SBL's
  ``stereo_valid``: not on a zero-baseline image, not masked); ``mu_AbsRel``,
  ``range_miss``, the settled shares and ``median_sigma`` are taken over
  those cells only (``stereo_cells``), the mono / final AbsRel over all;

overall and split into ``static`` / ``moving`` objects by the speed of the
matched GT box (``> moving_speed`` m/s; objects without a GT match are only
in the overall numbers).  The static-scene homography of temporal stereo is
wrong for moving objects, so the split tells a matching failure from motion.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Dict, List, Optional, Sequence

import torch

from iabev_plugin.models.losses.instance_depth_loss import object_cell_depth
from iabev_plugin.structures.depth_bins import DepthBins
from iabev_plugin.structures.object_pixels import ObjectPixels

# nuScenes' attribute rule: a vehicle slower than this is parked / stopped
DEFAULT_MOVING_SPEED = 0.3
SPLITS = ('all', 'static', 'moving')


def _final_range(record: Sequence[dict], final_round: torch.Tensor,
                 num_pixels: int) -> tuple:
    """(P,) lower and upper hypothesis of every pixel's final round."""
    lo = torch.full((num_pixels,), float('nan'))
    hi = torch.full((num_pixels,), float('nan'))
    for r, rec in enumerate(record):
        idx = rec['object_pixel'].cpu()
        mine = final_round.cpu()[idx] == r
        hyps = rec['hypotheses'].detach().float().cpu()
        lo[idx[mine]] = hyps[mine, 0]
        hi[idx[mine]] = hyps[mine, -1]
    return lo, hi


class StereoDiagnostics:
    """Accumulate stereo quality over batches (module docstring).

    Args:
        depth_bins: ``[start, stop, step]`` of the depth logits.
        moving_speed: GT box speed (m/s) above which an object is moving.
    """

    def __init__(self, depth_bins: Sequence[float],
                 moving_speed: float = DEFAULT_MOVING_SPEED) -> None:
        self.bins = DepthBins.of(depth_bins)
        self.moving_speed = float(moving_speed)
        self._sums: Dict[str, Dict[str, float]] = defaultdict(
            lambda: defaultdict(float))
        self._sigmas: Dict[str, List[torch.Tensor]] = defaultdict(list)

    def _expected(self, logits: torch.Tensor, objects: ObjectPixels
                  ) -> torch.Tensor:
        h, w = objects.feat_hw
        cell = objects.pixel_index % (h * w)
        at = logits.flatten(2)[objects.pixel_image(), :, cell].float()
        return at.softmax(1) @ self.bins.centers(at.device)

    @torch.no_grad()
    def update(self, depth_out: Dict, gt_depth: torch.Tensor,
               gt_depth_box: torch.Tensor,
               gt_velocity: Optional[Sequence[torch.Tensor]] = None,
               num_cams: Optional[int] = None) -> None:
        """Add one batch.

        Args:
            depth_out: IA-BEV's depth output of frame T (``objects``,
                ``stereo`` with ``mu``, ``sigma``, ``final_round``,
                ``record``; ``mono_logits``, ``depth_logits``).
            gt_depth, gt_depth_box: (B*N, H, W) LiDAR depth and box index.
            gt_velocity: per sample, (M, 2) GT box velocities (None: no
                static / moving split).
            num_cams: cameras per sample (needed with ``gt_velocity``).
        """
        objects: ObjectPixels = depth_out['objects']
        stereo = depth_out.get('stereo')
        if stereo is None or objects.num_pixels == 0:
            return
        d = object_cell_depth(objects, gt_depth, gt_depth_box).float().cpu()
        _, in_range = self.bins.index(d)
        valid = in_range
        mu = stereo['mu'].float().cpu()
        sigma = stereo['sigma'].float().cpu()
        final_round = stereo['final_round'].cpu()
        lo, hi = _final_range(stereo['record'], final_round,
                              objects.num_pixels)
        half = self.bins.step / 2
        miss = (d < lo - half) | (d > hi + half)
        mono = self._expected(depth_out['mono_logits'], objects).cpu()
        final = self._expected(depth_out['depth_logits'], objects).cpu()
        settled = torch.zeros(objects.num_pixels, dtype=torch.long) - 1
        for r, rec in enumerate(stereo['record']):
            idx = rec['object_pixel'].cpu()
            settled[idx[rec['filtered'].cpu()]] = r

        obj = objects.object_id.cpu()
        motion = torch.full((objects.num_pixels,), -1)   # -1 unknown
        if gt_velocity is not None and num_cams:
            gt_index = objects.gt_index.cpu()[obj]
            sample = objects.image_index.cpu()[obj] // int(num_cams)
            for b, vel in enumerate(gt_velocity):
                mine = (sample == b) & (gt_index >= 0)
                if mine.any():
                    speed = vel.float().cpu().norm(dim=1)
                    motion[mine] = (speed[gt_index[mine]]
                                    > self.moving_speed).long()
        has = stereo.get('stereo_valid')
        has = torch.ones_like(valid) if has is None else has.cpu().bool()
        for split, sel in (('all', valid), ('static', valid & (motion == 0)),
                           ('moving', valid & (motion == 1))):
            n = int(sel.sum())
            if not n:
                continue
            s = self._sums[split]
            gt = d[sel]
            s['cells'] += n
            s['mono_AbsRel'] += float(((mono[sel] - gt).abs() / gt).sum())
            s['final_AbsRel'] += float(((final[sel] - gt).abs() / gt).sum())
            st = sel & has                      # cells that got stereo
            s['stereo_cells'] += float(st.sum())
            gt = d[st]
            s['mu_AbsRel'] += float(((mu[st] - gt).abs() / gt).sum())
            s['range_miss'] += float(miss[st].sum())
            s['unsettled'] += float((settled[st] < 0).sum())
            for r in range(len(stereo['record'])):
                s[f'settled_round_{r}'] += float((settled[st] == r).sum())
            self._sigmas[split].append(sigma[st])

    def compute(self) -> Dict[str, Dict[str, float]]:
        """Per split: the means above, ``cells`` and ``median_sigma``."""
        out = {}
        for split in SPLITS:
            s = self._sums.get(split)
            if not s:
                continue
            n, ns = s['cells'], s['stereo_cells']
            row = {}
            for k, v in s.items():
                if k in ('cells', 'stereo_cells'):
                    continue
                per_all = k in ('mono_AbsRel', 'final_AbsRel')
                row[k] = v / n if per_all else (v / ns if ns else float('nan'))
            row['cells'] = int(n)
            row['stereo_cells'] = int(ns)
            row['stereo_share'] = ns / n
            sig = torch.cat(self._sigmas[split])
            row['median_sigma'] = float(sig.median()) if sig.numel() \
                else float('nan')
            out[split] = row
        return out
