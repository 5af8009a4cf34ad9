"""The single RGB-D reference view: cleaned object points and colours, the pose that defines the
object frame, the object size estimated from the points, and the self-checked mirror plane.

Units: mm (points, depth, translations, size); colours float in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import imageio.v3 as iio
import numpy as np
import torch

from .config import PipelineConfig
from .errors import BopInputError
from .geometry import ArrayLike, DeviceLike, as_tensor, backproject
from .projection import mirror_fuse, self_check_distortions
from .shapes import check_shape


def estimate_size_mm(points: torch.Tensor, n_sigma: float = 3.0) -> float:
    """Object size D (mm) from points (P, 3): drop points farther than n_sigma standard
    deviations from the mean (per axis), then the norm of the per-axis 5th-95th percentile spans."""
    if points.shape[0] < 3:
        raise BopInputError(f"too few reference points ({points.shape[0]}) to estimate the size")
    mu, sd = points.mean(0), points.std(0).clamp_min(1e-6)
    keep = ((points - mu).abs() <= n_sigma * sd).all(-1)
    p = points[keep] if int(keep.sum()) >= 3 else points
    q = torch.quantile(p, torch.tensor([0.05, 0.95], dtype=p.dtype, device=p.device), dim=0)
    return float((q[1] - q[0]).norm())


def clean_reference_mask(
    depth_mm: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    jump_mm: float = 15.0,
    n_mad: float = 4.0,
    min_points: int = 30,
) -> torch.Tensor:
    """Valid object pixels of a reference (H, W) bool.

    Kept: inside the mask, with depth, not a mixed pixel at a silhouette edge (more than
    ``jump_mm`` behind its nearest valid 4-neighbour), and not background bleed: points whose
    distance to the median point exceeds median + n_mad * 1.4826 * MAD of those distances are
    dropped (two rounds). Raises BopInputError when fewer than ``min_points`` remain."""
    valid = mask & (depth_mm > 0)
    if int(valid.sum()) < min_points:
        raise BopInputError(f"reference has only {int(valid.sum())} valid depth pixels inside the mask")
    # mixed pixels at silhouette edges: much farther than the nearest valid neighbour
    d = torch.where(valid, depth_mm, torch.full_like(depth_mm, float("inf")))
    pad = torch.nn.functional.pad(d[None, None], (1, 1, 1, 1), value=float("inf"))[0, 0]
    H, W = depth_mm.shape
    nb = torch.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]], 0)
    nearest = nb.min(0).values
    valid = valid & ~((depth_mm - nearest) > jump_mm)
    xyz = backproject(depth_mm, K)
    for _ in range(2):
        pts = xyz[valid]
        med = pts.median(0).values
        dist = (xyz - med).norm(dim=-1)
        dv = dist[valid]
        md = dv.median()
        mad = (dv - md).abs().median()
        thr = md + n_mad * 1.4826 * mad
        valid = valid & (dist <= thr)
    if int(valid.sum()) < min_points:
        raise BopInputError(f"reference has only {int(valid.sum())} clean points after removing outliers")
    return valid


def _reference_tensors(rgb, depth_mm, mask, K, R_m2c, t_m2c, device):
    """A reference frame's arrays on ``device``, validated: (depth (H, W) mm, mask (H, W) bool,
    rgb (H, W, 3) uint8 (float [0, 1] scaled, grey repeated), K (3, 3), R (3, 3), t (3,) mm).
    BopInputError on a wrong shape, an empty mask, no valid depth in it, or R not a rotation."""
    depth = as_tensor(depth_mm, device=device)
    dev = depth.device
    hw = check_shape(depth, "H W", "reference depth_mm")
    H, W = depth.shape
    m = as_tensor(mask, dtype=torch.bool, device=dev)
    check_shape(m, ("H W", "H W C"), "reference mask", hw)
    if m.dim() == 3:
        m = m.any(-1)
    rgb_t = as_tensor(rgb, dtype=torch.uint8, device=dev) if not isinstance(rgb, torch.Tensor) else rgb.to(dev)
    check_shape(rgb_t, ("H W 3", "H W"), "reference rgb", hw)
    if rgb_t.dim() == 2:
        rgb_t = rgb_t[..., None].expand(H, W, 3)
    if rgb_t.dtype != torch.uint8:
        if rgb_t.is_floating_point() and rgb_t.max() <= 1.0:
            rgb_t = (rgb_t.float().clamp(0, 1) * 255).round().to(torch.uint8)
        else:
            rgb_t = rgb_t.clamp(0, 255).to(torch.uint8)
    K_t, R, t = as_tensor(K, device=dev), as_tensor(R_m2c, device=dev), as_tensor(t_m2c, device=dev)
    check_shape(K_t, ("3 3", "9"), "reference K")
    check_shape(R, ("3 3", "9"), "reference R_m2c")
    check_shape(t, ("3", "3 1", "1 3"), "reference t_m2c")
    K_t, R, t = K_t.reshape(3, 3), R.reshape(3, 3), t.reshape(3)
    if not bool(m.any()):
        raise BopInputError("reference mask is empty")
    if not bool((m & (depth > 0)).any()):
        raise BopInputError("reference has no valid depth inside the mask")
    if abs(float(torch.det(R)) - 1) > 1e-3:
        raise BopInputError(f"reference R_m2c is not a rotation (det {float(torch.det(R)):.4f})")
    return depth, m, rgb_t, K_t, R, t


@dataclass
class Reference:
    """One RGB-D reference view of an object.

    Example (a 25 x 25 mm square plate 500 mm in front of the camera; D = the norm of the 5-95 % spans):
        >>> import numpy as np
        >>> K = np.array([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])
        >>> depth = np.zeros((64, 64), np.float32); depth[20:45, 20:45] = 500.0
        >>> rgb = np.full((64, 64, 3), 128, np.uint8)
        >>> ref = Reference.from_rgbd(rgb, depth, depth > 0, K, np.eye(3), [0.0, 0.0, 500.0])
        >>> ref.points_obj.shape, round(ref.size_mm)
        (torch.Size([625, 3]), 31)
        >>> ref.symmetry_plane  # a plate seen face-on is its own mirror image across x = 0 (and y = 0)
        'x'

    points_obj (P, 3) mm: cleaned reference points in the object frame (p_obj = R^T (p_cam - t));
    colors (P, 3) float [0, 1]; R_m2c (3, 3), t_m2c (3,) mm: the reference pose; K (3, 3);
    depth_mm (H, W), valid (H, W) bool: the cleaned reference depth and its valid pixels;
    rgb (H, W, 3) uint8; size_mm: D estimated from the points; center_obj (3,) mm: the centre
    of the points' bounding box in the object frame; symmetry_plane: "x" | "y" | "z" | None;
    self_check: {plane: distortion / D} of the symmetry self-check.
    """

    points_obj: torch.Tensor
    colors: torch.Tensor
    R_m2c: torch.Tensor
    t_m2c: torch.Tensor
    K: torch.Tensor
    depth_mm: torch.Tensor
    valid: torch.Tensor
    rgb: torch.Tensor
    size_mm: float
    center_obj: torch.Tensor
    symmetry_plane: Optional[str]
    self_check: dict = field(default_factory=dict)
    obj_id: Optional[int] = None

    @property
    def best_plane(self) -> str:
        """The plane of minimal self-check distortion among x, y, z (even if it failed the check)."""
        c = {k: v for k, v in self.self_check.items() if k != "none"}
        return min(c, key=c.get) if c else "x"

    @classmethod
    def from_rgbd(
        cls,
        rgb: ArrayLike,
        depth_mm: ArrayLike,
        mask: ArrayLike,
        K: ArrayLike,
        R_m2c: ArrayLike,
        t_m2c: ArrayLike,
        obj_id: int | None = None,
        *,
        symmetry_plane: str | None = "auto",
        self_check_threshold: float | None = None,
        device: DeviceLike = None,
        config: PipelineConfig | None = None,
    ) -> "Reference":
        """Build a reference from arrays (numpy or torch).

        rgb (H, W, 3) uint8; depth_mm (H, W) float mm, 0 = invalid; mask (H, W) bool (may bleed
        onto the background); K (3, 3); R_m2c (3, 3), t_m2c (3,) mm: the object's pose in this
        frame (it defines the object frame). ``symmetry_plane``: "auto" = run the self-check,
        or "x" / "y" / "z" / None to set it. ``config``: the PipelineConfig whose reference
        constants (self_check_threshold, reference_*) are used (None = the defaults);
        ``self_check_threshold`` given here overrides the config's. Raises BopInputError on bad input.
        """
        cfg = config if config is not None else PipelineConfig()
        if self_check_threshold is None:
            self_check_threshold = cfg.self_check_threshold
        depth, m, rgb_t, K_t, R, t = _reference_tensors(rgb, depth_mm, mask, K, R_m2c, t_m2c, device)
        valid = clean_reference_mask(
            depth,
            m,
            K_t,
            jump_mm=cfg.reference_edge_jump_mm,
            n_mad=cfg.reference_outlier_n_mad,
            min_points=cfg.reference_min_points,
        )
        xyz = backproject(depth, K_t)
        pts_cam = xyz[valid]
        pts_obj = (pts_cam - t) @ R  # R^T (p - t)
        colors = rgb_t[valid].float() / 255.0
        size = estimate_size_mm(pts_obj, n_sigma=cfg.reference_size_n_sigma)
        lo, hi = pts_obj.min(0).values, pts_obj.max(0).values
        ref = cls(
            points_obj=pts_obj,
            colors=colors,
            R_m2c=R,
            t_m2c=t,
            K=K_t,
            depth_mm=torch.where(valid, depth, torch.zeros_like(depth)),
            valid=valid,
            rgb=rgb_t,
            size_mm=size,
            center_obj=(lo + hi) / 2,
            symmetry_plane=None,
            obj_id=obj_id,
        )
        ref.self_check = self_check_distortions(pts_obj, colors, R, t, K_t, ref.depth_mm, valid, size)
        if symmetry_plane == "auto":
            best = ref.best_plane
            ref.symmetry_plane = best if ref.self_check[best] <= self_check_threshold else None
        elif symmetry_plane in (None, "none"):
            ref.symmetry_plane = None
        elif symmetry_plane in ("x", "y", "z"):
            ref.symmetry_plane = symmetry_plane
        else:
            raise BopInputError(f"symmetry_plane: expected auto, x, y, z or None, got {symmetry_plane!r}")
        return ref

    @classmethod
    def from_files(
        cls,
        rgb_path: str | Path,
        depth_path: str | Path,
        mask_path: str | Path,
        K: ArrayLike,
        R_m2c: ArrayLike,
        t_m2c: ArrayLike,
        depth_scale: float = 1.0,
        obj_id: int | None = None,
        **kw,
    ) -> "Reference":
        """Build a reference from image files: rgb (any format imageio reads), depth (16-bit PNG;
        value * depth_scale = mm), mask (nonzero = object)."""

        def read(p):
            p = Path(p)
            if not p.exists():
                raise BopInputError("file not found", path=p)
            try:
                return np.asarray(iio.imread(p))
            except Exception as e:  # noqa: BLE001 - report any decoder error as bad input
                raise BopInputError(f"cannot read image: {e}", path=p) from e

        rgb = read(rgb_path)
        if rgb.ndim == 3 and rgb.shape[2] == 4:
            rgb = rgb[..., :3]
        depth = read(depth_path).astype(np.float32) * float(depth_scale)
        mask = read(mask_path)
        if mask.ndim == 3:
            mask = mask[..., 0]
        return cls.from_rgbd(rgb, depth, mask > 0, K, R_m2c, t_m2c, obj_id=obj_id, **kw)

    def fused(self, mirror: str = "auto") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Points used by the projection: (points_obj (P', 3) mm, colors (P', 3), is_mirrored (P',)).
        ``mirror``: "auto" = the self-checked plane, "on" = the best plane even if the check
        failed, "off" = no fusion."""
        plane = {"auto": self.symmetry_plane, "on": self.symmetry_plane or self.best_plane, "off": None}[mirror]
        return mirror_fuse(self.points_obj, self.colors, plane)

    def to(self, device: DeviceLike) -> "Reference":
        kw = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in self.__dict__.items()}
        return Reference(**kw)
