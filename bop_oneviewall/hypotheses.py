"""Pose hypotheses: Fibonacci view lattice x in-plane rotations, upright pruning, and the
translation guess from the detection mask and depth.

Units: mm for translations and depth; K in pixels (OpenCV convention).
"""

from __future__ import annotations

import math

import torch

from .config import MODES, UPRIGHT_TAU, ModeSpec
from .errors import BopInputError
from .geometry import as_tensor, fibonacci_sphere, look_at, rot_z
from .windows import mask_bbox_xywh


def rotation_hypotheses(
    n_sphere: int,
    dphi_deg: float,
    prune: bool = False,
    tau: float = UPRIGHT_TAU,
    dtype=torch.float32,
    device=None,
) -> torch.Tensor:
    """Object-to-camera rotations (N, 3, 3) of the paper's lattice.

    View i: camera at the Fibonacci point d_i (unit sphere, object frame) looking at the
    origin (up = object z), camera-in-object rotation C_i; in-plane rotations alpha_k = k*dphi
    about the viewing axis; hypothesis = (C_i Rz(alpha_k))^T. With ``prune`` only views whose
    camera height d_i.z >= tau are kept (upright scenes). Order: view-major, then alpha.
    """
    n_ip = int(round(360.0 / dphi_deg))
    if n_ip < 1 or abs(n_ip * dphi_deg - 360.0) > 1e-6:
        raise BopInputError(f"dphi_deg: 360 must be a multiple of it, got {dphi_deg}")
    d = fibonacci_sphere(n_sphere, dtype=torch.float64, device=device)
    if prune:
        d = d[d[:, 2] >= tau]
    C = look_at(d)  # (V,3,3) camera-to-object
    alpha = torch.arange(n_ip, dtype=torch.float64, device=device) * math.radians(dphi_deg)
    C = C[:, None] @ rot_z(alpha)[None]  # (V, n_ip, 3, 3)
    return C.transpose(-1, -2).reshape(-1, 3, 3).to(dtype)


def mode_hypotheses(
    mode: str | ModeSpec, prune: bool | None = None, device=None, tau: float = UPRIGHT_TAU
) -> torch.Tensor:
    """Rotations (N, 3, 3) of a named mode (lightweight: 40, pruned 14; standard/full: 240,
    pruned 80 with this lattice). ``prune`` None = the mode's default; ``tau``: the upright
    threshold on the camera's object-frame height (unit sphere).

    Example:
        >>> mode_hypotheses("lightweight").shape, mode_hypotheses("standard", prune=True).shape[0]
        (torch.Size([14, 3, 3]), 80)
    """
    spec = MODES[mode] if isinstance(mode, str) else mode
    if prune is None:
        prune = spec.upright_pruning
    return rotation_hypotheses(spec.n_sphere, spec.dphi_deg, prune, tau=tau, device=device)


def guess_translation(
    depth_mm: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    radius_mm: float = 0.0,
) -> torch.Tensor:
    """The object centre's camera-frame position (3,) mm from a detection.

    Pixel = centre of the mask's bounding box, z = median valid depth inside the mask (the
    visible surface), back-projected with K. ``radius_mm`` > 0 moves the point that far further
    along the viewing ray, from the visible surface toward the object's centre (the median
    depth lies on the front surface, about one radius in front of the centre).
    Raises BopInputError when the mask is empty or has no valid depth.

    Example:
        >>> depth = torch.full((40, 40), 800.0); mask = torch.zeros(40, 40, dtype=torch.bool)
        >>> mask[10:21, 20:31] = True  # box centre (25, 15)
        >>> K = torch.tensor([[400.0, 0, 20], [0, 400.0, 20], [0, 0, 1]])
        >>> guess_translation(depth, mask, K).tolist()
        [10.0, -10.0, 800.0]
    """
    depth_mm = as_tensor(depth_mm)
    mask = as_tensor(mask, dtype=torch.bool, device=depth_mm.device)
    K = as_tensor(K, device=depth_mm.device)
    if mask.shape != depth_mm.shape:
        raise BopInputError(f"mask shape {tuple(mask.shape)} != depth shape {tuple(depth_mm.shape)}")
    x, y, w, h = mask_bbox_xywh(mask)
    valid = mask & (depth_mm > 0)
    if not bool(valid.any()):
        raise BopInputError("no valid depth inside the detection mask")
    z = depth_mm[valid].median()
    uc = x + (w - 1) / 2.0
    vc = y + (h - 1) / 2.0
    ray = torch.stack([(uc - K[0, 2]) / K[0, 0], (vc - K[1, 2]) / K[1, 1], torch.ones_like(K[0, 0])])
    p = ray * z
    if radius_mm:
        p = p + radius_mm * ray / ray.norm()
    return p
