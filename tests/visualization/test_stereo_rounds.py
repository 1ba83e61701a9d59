"""The SBL round picture: colours of background, filtered and remaining
cells."""
import numpy as np
import pytest
import torch

from iabev_plugin.structures.object_pixels import ObjectPixels
from iabev_plugin.visualization.common import PANEL_BG
from iabev_plugin.visualization.stereo_rounds import (BACKGROUND_COLOR,
                                                      CAPTION_HEIGHT,
                                                      FILTERED_COLOR,
                                                      REMAINING_COLOR,
                                                      draw_stereo_rounds)

H, W, S = 3, 4, 8                     # 3x4 grid at stride 8: 24x32 image


def _objects():
    # image 0: cells 1, 2, 5, 6; image 1: its cell 0 (flat index 12)
    pix = torch.tensor([1, 2, 5, 6, 12])
    return ObjectPixels(
        2, (H, W), S, pixel_index=pix, object_id=torch.tensor([0, 0, 0, 0, 1]),
        image_index=torch.tensor([0, 1]), label=torch.zeros(2).long(),
        group=torch.zeros(2).long(), box_hw=torch.ones(2, 2),
        box=torch.zeros(2, 4), score=torch.ones(2),
        gt_index=torch.full((2,), -1))


def _record():
    # round 0: all five; cells 2 and 12 kept.  round 1: those two, 12 kept.
    r0 = dict(pixel_index=torch.tensor([1, 2, 5, 6, 12]),
              kept=torch.tensor([False, True, False, False, True]))
    r1 = dict(pixel_index=torch.tensor([2, 12]),
              kept=torch.tensor([False, True]))
    return [r0, r1]


def _cell(panel, cell):
    r, c = divmod(cell, W)
    return panel[r * S + S // 2, c * S + S // 2]


def _blend(base, color, alpha):
    return np.round(np.asarray(base) * (1 - alpha)
                    + np.asarray(color) * alpha).astype(np.uint8)


def test_colours_per_round():
    alpha = 0.5
    img = draw_stereo_rounds(None, _record(), _objects(), image_index=0,
                             alpha=alpha)
    assert img.dtype == np.uint8 and img.ndim == 3
    top = CAPTION_HEIGHT
    panel0 = img[top:top + H * S, :W * S]
    gap = 6
    panel1 = img[top:top + H * S, W * S + gap:2 * W * S + gap]
    # round 1 (index 0): cell 2 remaining, 1/5/6 filtered, 11 background
    for cell, color in ((2, REMAINING_COLOR), (1, FILTERED_COLOR),
                        (6, FILTERED_COLOR), (11, BACKGROUND_COLOR)):
        np.testing.assert_array_equal(_cell(panel0, cell),
                                      _blend(PANEL_BG, color, alpha))
    # round 2: cell 2 is now filtered as well
    np.testing.assert_array_equal(_cell(panel1, 2),
                                  _blend(PANEL_BG, FILTERED_COLOR, alpha))


def test_image_under_patches_and_bad_args():
    image = np.zeros((3, H * S, W * S), np.uint8)
    image[2] = 200                          # blue in RGB
    out = draw_stereo_rounds(image, _record(), _objects(), image_index=1,
                             rounds=[1], alpha=0.25)
    # image 1: its cell 0 (flat pixel 12) remains after round 2, cell 5 is
    # background
    panel = out[CAPTION_HEIGHT:CAPTION_HEIGHT + H * S, :W * S]
    np.testing.assert_array_equal(
        _cell(panel, 0), _blend((0, 0, 200), REMAINING_COLOR, 0.25))
    np.testing.assert_array_equal(
        _cell(panel, 5), _blend((0, 0, 200), BACKGROUND_COLOR, 0.25))
    with pytest.raises(ValueError, match='image_index'):
        draw_stereo_rounds(None, _record(), _objects(), image_index=2)
    with pytest.raises(ValueError, match='round 2'):
        draw_stereo_rounds(None, _record(), _objects(), rounds=[2])
