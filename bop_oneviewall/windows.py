"""Image windows of the query: the detection box of a mask, the square working window around a
box, nearest-neighbour resampling of that window, and binary mask dilation.

Box convention everywhere in the core: ``(x, y, w, h)`` in pixels with inclusive extent, i.e.
``w = x_max - x_min + 1`` (BOP's ``bbox_obj`` / ``bbox_visib``); the suffix ``_xywh`` says so.
Pixel centres at integer coordinates (OpenCV).
"""

from __future__ import annotations

import torch

from .errors import BopInputError


def mask_bbox_xywh(mask: torch.Tensor) -> tuple[int, int, int, int]:
    """Tight box (x, y, w, h) of a (H, W) bool mask (w = x_max - x_min + 1, inclusive).

    Raises BopInputError when the mask is empty.

    Example:
        >>> m = torch.zeros(5, 8, dtype=torch.bool); m[1:3, 2:6] = True
        >>> mask_bbox_xywh(m)
        (2, 1, 4, 2)
    """
    ys, xs = torch.nonzero(mask, as_tuple=True)
    if ys.numel() == 0:
        raise BopInputError("detection mask is empty")
    x0, x1 = int(xs.min()), int(xs.max())
    y0, y1 = int(ys.min()), int(ys.max())
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


def crop_window(bbox_xywh: tuple, image_hw: tuple[int, int], crop_scale: float = 1.3) -> tuple[float, float, float]:
    """Square window (x0, y0, side) px centred on the box ``bbox_xywh`` (x, y, w, h), side = crop_scale *
    max(w, h) (at least 8 px). The window may extend past the image (those pixels are empty)."""
    x, y, w, h = bbox_xywh
    side = max(8.0, crop_scale * max(w, h))
    cx, cy = x + (w - 1) / 2.0, y + (h - 1) / 2.0
    return cx - (side - 1) / 2.0, cy - (side - 1) / 2.0, side


def sample_crop(img: torch.Tensor, x0: float, y0: float, scale: float, size: int) -> torch.Tensor:
    """Nearest-neighbour crop of img (H, W, ...) : crop pixel (u', v') takes image pixel
    (round(x0 + u'/scale), round(y0 + v'/scale)); outside the image -> 0. -> (size, size, ...)."""
    H, W = img.shape[:2]
    r = torch.arange(size, device=img.device, dtype=torch.float32) / scale
    us = torch.round(x0 + r).long()
    vs = torch.round(y0 + r).long()
    okx = (us >= 0) & (us < W)
    oky = (vs >= 0) & (vs < H)
    out = img[vs.clamp(0, H - 1)][:, us.clamp(0, W - 1)]
    ok = oky[:, None] & okx[None, :]
    ok = ok.reshape(size, size, *([1] * (img.dim() - 2)))
    return torch.where(ok, out, torch.zeros((), dtype=img.dtype, device=img.device))


def dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Binary dilation of (..., H, W) bool with a (2r+1)^2 square (radius r px; r <= 0: unchanged);
    leading dimensions (stacked detections) are dilated independently.

    Example:
        >>> m = torch.zeros(5, 5, dtype=torch.bool); m[2, 2] = True
        >>> int(dilate(m, 1).sum())
        9
    """
    if radius <= 0:
        return mask
    m = mask.reshape(-1, 1, *mask.shape[-2:]).float()
    return (torch.nn.functional.max_pool2d(m, 2 * radius + 1, stride=1, padding=radius) > 0).reshape(mask.shape)
