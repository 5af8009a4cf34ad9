"""bop_oneviewall.windows: box convention, the working window, nearest resampling, dilation."""

import pytest
import torch

from bop_oneviewall.errors import BopInputError
from bop_oneviewall.windows import crop_window, dilate, mask_bbox_xywh, sample_crop


def test_mask_bbox_is_inclusive_xywh():
    m = torch.zeros(10, 12, dtype=torch.bool)
    m[3, 4] = m[7, 9] = True
    assert mask_bbox_xywh(m) == (4, 3, 6, 5)  # x 4..9 -> w 6, y 3..7 -> h 5
    with pytest.raises(BopInputError, match="empty"):
        mask_bbox_xywh(torch.zeros(3, 3, dtype=torch.bool))


def test_crop_window_is_centred_and_scaled():
    x0, y0, side = crop_window((10.0, 20.0, 31.0, 11.0), (100, 100), crop_scale=2.0)
    assert side == 62.0
    # centre of the box (pixel centres): (10 + 15, 20 + 5) = (25, 25); of the window: x0 + (side - 1) / 2
    assert (x0 + (side - 1) / 2, y0 + (side - 1) / 2) == (25.0, 25.0)
    assert crop_window((0, 0, 2, 2), (10, 10))[2] == 8.0  # at least 8 px


def test_sample_crop_takes_the_nearest_pixel_and_zero_outside():
    img = torch.arange(25, dtype=torch.float32).reshape(5, 5)
    out = sample_crop(img, -1.0, 1.0, 1.0, 3)  # columns -1, 0, 1; rows 1, 2, 3
    assert out.tolist() == [[0.0, 5.0, 6.0], [0.0, 10.0, 11.0], [0.0, 15.0, 16.0]]
    up = sample_crop(img, 0.0, 0.0, 2.0, 4)  # scale 2: crop pixel u' samples round(u' / 2)
    assert up[0].tolist() == [0.0, 0.0, 1.0, 2.0]  # round half to even: 0.5 -> 0, 1.5 -> 2


def test_dilate_square():
    m = torch.zeros(7, 7, dtype=torch.bool)
    m[0, 0] = m[4, 4] = True
    d = dilate(m, 2)
    assert int(d.sum()) == 9 + 25 - 1 and bool(d[2, 2]) and not bool(d[0, 3])  # the two squares share (2, 2)
    assert torch.equal(dilate(m, 0), m)
