"""The QueryContext: everything refiners and scorers know about one (reference, query detection)
pair, on one device, and :func:`build_context`, which validates a query and builds it;
:func:`stack_contexts` stacks the contexts of several detections of one object in one image, so
that the hypotheses of all of them go through the same batched refiner and scorer calls.

Units: mm for points, depth and translations; pixels for images. Poses are object-to-camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch

from .config import PipelineConfig
from .errors import BopInputError
from .geometry import ArrayLike, DeviceLike, as_tensor, backproject, crop_intrinsics, normals_from_xyz
from .masks import gate_mask, support_plane_cut
from .projection import SplatOutput, splat, transform_points
from .shapes import check_shape
from .windows import crop_window, mask_bbox_xywh, sample_crop


@dataclass
class CropView:
    """The query in a square window resampled to size x size (nearest neighbour): K (3, 3),
    depth_mm (s, s), xyz (s, s, 3) mm, mask (s, s) bool, normals (s, s, 3) (0 = unknown),
    rgb (s, s, 3) float [0, 1]."""

    size: int
    K: torch.Tensor
    depth_mm: torch.Tensor
    xyz: torch.Tensor
    mask: torch.Tensor
    normals: torch.Tensor
    rgb: torch.Tensor

    @property
    def hw(self) -> tuple[int, int]:
        return (self.size, self.size)


@dataclass
class QueryContext:
    """Everything about one (reference, query detection) pair, on one device.

    Full query image:
        rgb (H, W, 3) uint8, depth_mm (H, W) float32 (0 = invalid), xyz (H, W, 3) mm (the
        back-projected depth, 0 where invalid), K (3, 3), mask (H, W) bool (the detection),
        bbox (x, y, w, h) px of the detection.
    Reference (fused with its mirror when enabled, subsampled):
        reference (the Reference), points_obj (P, 3) mm object frame, colors (P, 3) float [0, 1],
        is_mirrored (P,) bool, size_mm (D, estimated from the reference points).
    Working crop for the training-free modules (square window around the detection, resampled
    with nearest neighbour to crop_size x crop_size):
        crop_box (x0, y0, side) in full-image px (crop pixel u' samples u = x0 + u' / scale),
        crop_scale (crop px per image px), crop_K (3, 3), crop_depth_mm (h, w), crop_xyz
        (h, w, 3) mm, crop_mask (h, w) bool, crop_rgb (h, w, 3) float [0, 1], crop_normals
        (h, w, 3) unit query normals (0 where unknown).
    config: the PipelineConfig; generator: a seeded torch.Generator (CPU).

    Stacked (``groups`` = G, from :func:`stack_contexts`): G detections of the same object in the
    same image. The full-image fields and the reference points are shared; ``mask`` is (G, H, W),
    ``bbox``, ``crop_box`` and ``crop_scale`` are G-tuples, and every ``crop_*`` tensor has a
    leading G. Hypotheses are laid out detection-major with the same count n per detection
    (hypothesis i belongs to detection i // n); :meth:`per_hypothesis` gives each hypothesis its
    detection's tensor. ``groups`` None: one detection, no leading dimension.
    """

    reference: Any
    rgb: torch.Tensor
    depth_mm: torch.Tensor
    xyz: torch.Tensor
    K: torch.Tensor
    mask: torch.Tensor
    bbox: tuple
    points_obj: torch.Tensor
    colors: torch.Tensor
    is_mirrored: torch.Tensor
    size_mm: float
    crop_box: tuple
    crop_scale: float
    crop_K: torch.Tensor
    crop_depth_mm: torch.Tensor
    crop_xyz: torch.Tensor
    crop_mask: torch.Tensor
    crop_rgb: torch.Tensor
    crop_normals: Optional[torch.Tensor] = None
    config: Any = None
    generator: Optional[torch.Generator] = None
    extras: dict = field(default_factory=dict)
    groups: Optional[int] = None

    def per_hypothesis(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """A per-detection tensor for ``n`` hypotheses: one detection's x (...) -> (1, ...), which
        broadcasts against (n, ...); stacked x (G, ...) -> (n, ...), hypothesis i taking its
        detection's (i // (n / G)). Example:

            >>> ctx = QueryContext(*[None] * 19, groups=2)
            >>> ctx.per_hypothesis(torch.tensor([10, 20]), 4).tolist()
            [10, 10, 20, 20]
        """
        if self.groups is None:
            return x[None]
        if n % self.groups:
            raise ValueError(f"{n} hypotheses do not split evenly over {self.groups} detections")
        return x.repeat_interleave(n // self.groups, 0)

    def view(self, size: int | None = None) -> CropView:
        """The working window resampled to size x size (default: the context's crop), cached.
        Stacked contexts: each detection's window, stacked (leading G)."""
        size = int(size or self.crop_depth_mm.shape[-2])
        key = ("view", size)
        if key not in self.extras:
            if size == self.crop_depth_mm.shape[-2]:
                v = CropView(
                    size,
                    self.crop_K,
                    self.crop_depth_mm,
                    self.crop_xyz,
                    self.crop_mask,
                    self.crop_normals,
                    self.crop_rgb,
                )
            elif self.groups is not None:  # each detection's own view, stacked
                views = [self.extras["members"][g].view(size) for g in range(self.groups)]
                v = CropView(size, *(torch.stack([getattr(u, f) for u in views]) for f in _VIEW_TENSORS))
            else:
                x0, y0, side = self.crop_box
                sc = size / side
                full_n = self.extras["full_normals"]
                v = CropView(
                    size,
                    crop_intrinsics(self.K, x0, y0, sc, sc),
                    sample_crop(self.depth_mm, x0, y0, sc, size),
                    sample_crop(self.xyz, x0, y0, sc, size),
                    sample_crop(self.mask, x0, y0, sc, size),
                    sample_crop(full_n, x0, y0, sc, size),
                    sample_crop(self.rgb, x0, y0, sc, size).float() / 255.0,
                )
            self.extras[key] = v
        return self.extras[key]

    def subset(self, n: int | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A seeded random subset of at most n fused reference points (the same for every call
        with this n): (points_obj (n, 3) mm, colors (n, 3), is_mirrored (n,))."""
        P = self.points_obj.shape[0]
        if n is None or n >= P:
            return self.points_obj, self.colors, self.is_mirrored
        key = ("subset", int(n))
        if key not in self.extras:
            g = torch.Generator().manual_seed(int(getattr(self.config, "seed", 0)) + 7919 * int(n))
            sel = torch.randperm(P, generator=g)[:n].sort().values.to(self.points_obj.device)
            self.extras[key] = (self.points_obj[sel], self.colors[sel], self.is_mirrored[sel])
        return self.extras[key]

    @property
    def device(self) -> torch.device:
        return self.depth_mm.device

    @property
    def crop_hw(self) -> tuple[int, int]:
        return tuple(self.crop_depth_mm.shape)

    def project(
        self,
        R: torch.Tensor,
        t: torch.Tensor,
        K: torch.Tensor | None = None,
        height: int | None = None,
        width: int | None = None,
    ) -> SplatOutput:
        """Pi: splat the fused reference points at N poses (R (N,3,3), t (N,3) mm) with K
        (3,3)|(N,3,3) (default: the working crop's) into height x width (default: the crop)."""
        if K is None:
            K, (height, width) = self.crop_K, self.crop_hw
        return splat(transform_points(self.points_obj, R, t), self.colors, K, height, width)


#: the tensor fields of a CropView, in its constructor's order (after ``size``)
_VIEW_TENSORS = ("K", "depth_mm", "xyz", "mask", "normals", "rgb")


def stack_contexts(ctxs: list[QueryContext]) -> QueryContext:
    """One stacked QueryContext (``groups`` = len(ctxs)) from the contexts of several detections of
    the same reference object in the same query image (same config): the full image and the
    reference points are taken from the first (they must be the same), the per-detection fields
    are stacked. Raises ValueError when the contexts do not share the image or the reference."""
    if not ctxs:
        raise ValueError("stack_contexts: no context")
    c0 = ctxs[0]
    for c in ctxs[1:]:
        if c.depth_mm.shape != c0.depth_mm.shape or not torch.equal(c.points_obj, c0.points_obj):
            raise ValueError("stack_contexts: the contexts must share the query image and the reference points")
        if c.crop_depth_mm.shape != c0.crop_depth_mm.shape:
            raise ValueError("stack_contexts: the working crops differ in size")
    out = QueryContext(
        reference=c0.reference,
        rgb=c0.rgb,
        depth_mm=c0.depth_mm,
        xyz=c0.xyz,
        K=c0.K,
        mask=torch.stack([c.mask for c in ctxs]),
        bbox=tuple(c.bbox for c in ctxs),
        points_obj=c0.points_obj,
        colors=c0.colors,
        is_mirrored=c0.is_mirrored,
        size_mm=c0.size_mm,
        crop_box=tuple(c.crop_box for c in ctxs),
        crop_scale=tuple(c.crop_scale for c in ctxs),
        crop_K=torch.stack([c.crop_K for c in ctxs]),
        crop_depth_mm=torch.stack([c.crop_depth_mm for c in ctxs]),
        crop_xyz=torch.stack([c.crop_xyz for c in ctxs]),
        crop_mask=torch.stack([c.crop_mask for c in ctxs]),
        crop_rgb=torch.stack([c.crop_rgb for c in ctxs]),
        crop_normals=torch.stack([c.crop_normals for c in ctxs]),
        config=c0.config,
        generator=c0.generator,
        groups=len(ctxs),
    )
    out.extras["members"] = list(ctxs)  # their own views at other sizes (the coarse stage), stacked on use
    return out


def _query_tensors(rgb, depth_mm, K, mask, device):
    """The query on ``device``, validated: (depth (H, W) mm, mask (H, W) bool, rgb (H, W, 3) uint8
    (a grey image repeated), K (3, 3)). BopInputError on a wrong shape, an empty mask or a mask
    without valid depth."""
    depth = as_tensor(depth_mm, device=device)
    hw = check_shape(depth, "H W", "depth_mm")
    H, W = depth.shape
    m = as_tensor(mask, dtype=torch.bool, device=depth.device)
    check_shape(m, "H W", "mask (the detection)", hw)
    if not bool(m.any()):
        raise BopInputError("detection mask is empty")
    if not bool((m & (depth > 0)).any()):
        raise BopInputError("no valid depth inside the detection mask")
    if isinstance(rgb, torch.Tensor):
        rgb_t = rgb.to(depth.device)
    else:
        rgb_t = as_tensor(rgb, dtype=torch.uint8, device=depth.device)
    check_shape(rgb_t, ("H W 3", "H W"), "rgb", hw)
    if rgb_t.dim() == 2:
        rgb_t = rgb_t[..., None].expand(H, W, 3)
    K_t = as_tensor(K, device=depth.device)
    check_shape(K_t, ("3 3", "9"), "K")
    return depth, m, rgb_t, K_t.reshape(3, 3)


def build_context(
    reference,
    rgb: ArrayLike,
    depth_mm: ArrayLike,
    K: ArrayLike,
    mask: ArrayLike,
    bbox: Optional[tuple] = None,
    config: Optional[PipelineConfig] = None,
    device: DeviceLike = None,
    xyz: Optional[torch.Tensor] = None,
) -> QueryContext:
    """Validate a query and build its QueryContext (fused, seeded-subsampled reference points,
    back-projected query, working crop). Raises BopInputError on an empty mask, a mask without
    valid depth, or mismatched shapes. ``xyz``: the query's back-projection (H, W, 3) mm when the
    caller has it (``backproject(depth_mm, K)`` of the same image, e.g. another context's ``xyz``;
    the mask refit), else computed here."""
    config = config or PipelineConfig()
    if device is None:
        device = config.device or reference.points_obj.device
    depth, m, rgb_t, K_t = _query_tensors(rgb, depth_mm, K, mask, device)
    H, W = depth.shape
    if bbox is None:
        bbox = mask_bbox_xywh(m)
    bbox = tuple(float(b) for b in bbox)
    ref = reference.to(depth.device) if reference.points_obj.device != depth.device else reference
    pts, col, mir = ref.fused(config.mirror_fusion)
    gen = torch.Generator().manual_seed(int(config.seed))
    P = pts.shape[0]
    if P > config.max_reference_points:
        sel = torch.randperm(P, generator=gen)[: config.max_reference_points].sort().values.to(pts.device)
        pts, col, mir = pts[sel], col[sel], mir[sel]
    if xyz is None:
        xyz = backproject(depth, K_t)
    else:
        check_shape(xyz, "H W 3", "xyz (the query's back-projection)", {"H": H, "W": W})
        xyz = xyz.to(depth.device)
    if config.mask_gate_frac > 0:
        m = gate_mask(m, depth, xyz, float(ref.size_mm), config.mask_gate_frac, min_drop_frac=config.mask_gate_min_drop)
    if config.mask_plane_cut:
        tol = max(config.mask_plane_min_mm, config.mask_plane_tol_frac * float(ref.size_mm))
        window = crop_window(bbox, (H, W), config.mask_plane_window)
        plane_gen = torch.Generator().manual_seed(int(config.seed) + 1)
        m = support_plane_cut(m, depth, xyz, window, tol, plane_gen, min_cut_frac=config.mask_plane_min_cut)
    x0, y0, side = crop_window(bbox, (H, W), config.crop_scale)
    size = int(config.work_size)
    scale = size / side
    crop_K = crop_intrinsics(K_t, x0, y0, scale, scale)
    c_depth = sample_crop(depth, x0, y0, scale, size)
    c_xyz = sample_crop(xyz, x0, y0, scale, size)
    c_mask = sample_crop(m, x0, y0, scale, size)
    c_rgb = sample_crop(rgb_t, x0, y0, scale, size).float() / 255.0
    # normals at full resolution inside the window (then sampled like the rest)
    ix0, iy0 = max(0, int(x0) - 2), max(0, int(y0) - 2)
    ix1, iy1 = min(W, int(x0 + side) + 3), min(H, int(y0 + side) + 3)
    nrm = torch.zeros_like(xyz)
    if ix1 > ix0 and iy1 > iy0:
        nrm[iy0:iy1, ix0:ix1] = normals_from_xyz(xyz[iy0:iy1, ix0:ix1], max_jump_mm=config.normals_max_jump_mm)
    c_nrm = sample_crop(nrm, x0, y0, scale, size)
    ctx = QueryContext(
        reference=ref,
        rgb=rgb_t,
        depth_mm=depth,
        xyz=xyz,
        K=K_t,
        mask=m,
        bbox=bbox,
        points_obj=pts,
        colors=col,
        is_mirrored=mir,
        size_mm=float(ref.size_mm),
        crop_box=(x0, y0, side),
        crop_scale=scale,
        crop_K=crop_K,
        crop_depth_mm=c_depth,
        crop_xyz=c_xyz,
        crop_mask=c_mask,
        crop_rgb=c_rgb,
        crop_normals=c_nrm,
        config=config,
        generator=gen,
    )
    ctx.extras["full_normals"] = nrm
    return ctx
