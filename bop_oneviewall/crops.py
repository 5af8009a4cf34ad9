"""Per-hypothesis 160 x 160 network crops, built exactly as the FoundationPose checkpoints were trained.

For hypothesis n with translation t_n (mm, camera frame) and object diameter D (mm):

- window: centre c = pi(t_n) (projection with K); r = D * crop_ratio / 2; half-size = the largest
  pixel offset |pi(t_n +/- r e_x) - c|, |pi(t_n +/- r e_y) - c| (both image axes, 4 points);
  left/right/top/bottom = c -/+ half-size, each rounded to an integer pixel.
- ``tf`` (N, 3, 3) maps an original pixel (u, v, 1) to the crop: u' = (u - left) * S / (right - left)
  (S = out_size); ``K_crop = tf @ K``, so projecting with K_crop lands directly in the crop.
- the query RGB is warped bilinearly, the query XYZ map (back-projected depth) with nearest
  neighbour; crop pixel (x', y') samples the original image at tf^-1 (x', y', 1) (pixel centres at
  integer coordinates on both sides; zeros outside the image).
- network input, 6 channels (N, 6, S, S): RGB in [0, 1], then XYZ normalised as
  (xyz - t_n) / (D / 2); a coordinate is set to 0 where the camera z < ``z_min_mm`` (refiner 1 mm,
  scorer 100 mm: the checkpoints' 0.001 m / 0.1 m) or where that coordinate's |value| >= 2
  (per channel, as in the training code).

Everything is batched over hypotheses (no Python loops) and runs on the device of the inputs.
"""

from __future__ import annotations

import torch

from .geometry import as_tensor, backproject
from .projection import splat, transform_points

#: network crop side (pixels)
CROP_SIZE = 160  # 160 / 8 = 20 -> 400 network tokens
#: default crop ratio (FoundationPose's default when the run config leaves it out)
CROP_RATIO = 1.2
#: camera z below which an XYZ pixel is invalid, mm (checkpoint training: refiner 0.001 m, scorer 0.1 m)
Z_MIN_REFINE_MM = 1.0
Z_MIN_SCORE_MM = 100.0
#: |normalised coordinate| at or above which it is zeroed
XYZ_BOUND = 2.0


def crop_windows(
    K: torch.Tensor,
    t: torch.Tensor,
    diameter_mm: float | torch.Tensor,
    crop_ratio: float = CROP_RATIO,
    out_size: int = CROP_SIZE,
) -> torch.Tensor:
    """Crop transforms ``tf`` (N, 3, 3): original pixel -> crop pixel, for translations t (N, 3) mm.

    K (3, 3); diameter_mm a float or (N,) tensor. See the module docstring for the window.
    """
    t = as_tensor(t)
    K = as_tensor(K, dtype=t.dtype, device=t.device)
    N = t.shape[0]
    D = torch.as_tensor(diameter_mm, dtype=t.dtype, device=t.device).reshape(-1).expand(N)
    r = (D * crop_ratio / 2)[:, None, None]  # (N,1,1)
    offs = torch.tensor([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=t.dtype, device=t.device)
    pts = t[:, None, :] + r * offs[None]  # (N,5,3)
    proj = pts @ K.T
    uv = proj[..., :2] / proj[..., 2:3].clamp_min(1e-6)
    center = uv[:, 0]
    half = (uv - center[:, None]).abs().reshape(N, -1).amax(-1).clamp_min(1.0)  # (N,)
    left = torch.round(center[:, 0] - half)
    right = torch.round(center[:, 0] + half)
    top = torch.round(center[:, 1] - half)
    bottom = torch.round(center[:, 1] + half)
    sx = out_size / (right - left).clamp_min(1.0)
    sy = out_size / (bottom - top).clamp_min(1.0)
    tf = torch.zeros(N, 3, 3, dtype=t.dtype, device=t.device)
    tf[:, 0, 0] = sx
    tf[:, 0, 2] = -left * sx
    tf[:, 1, 1] = sy
    tf[:, 1, 2] = -top * sy
    tf[:, 2, 2] = 1
    return tf


def crop_transform_intrinsics(K: torch.Tensor, tf: torch.Tensor) -> torch.Tensor:
    """K_crop (N, 3, 3) = tf @ K for crop transforms tf (N, 3, 3) and K (3, 3)."""
    K = as_tensor(K, dtype=tf.dtype, device=tf.device)
    return tf @ K


def _source_coords(tf: torch.Tensor, out_size: int) -> torch.Tensor:
    """(N, S, S, 2) original-image (u, v) sampled by each crop pixel."""
    N = tf.shape[0]
    ar = torch.arange(out_size, dtype=tf.dtype, device=tf.device)
    yy, xx = torch.meshgrid(ar, ar, indexing="ij")
    grid = torch.stack([xx, yy, torch.ones_like(xx)], -1).reshape(-1, 3)  # (S*S,3)
    inv = torch.linalg.inv(tf)  # (N,3,3)
    src = grid[None] @ inv.transpose(1, 2)  # (N,S*S,3)
    src = src[..., :2] / src[..., 2:3]
    return src.reshape(N, out_size, out_size, 2)


def warp_to_crops(
    image: torch.Tensor, tf: torch.Tensor, out_size: int = CROP_SIZE, mode: str = "bilinear"
) -> torch.Tensor:
    """Warp one image (H, W, C) (any float/uint8 dtype) into N crops -> (N, C, S, S) float32.

    mode 'bilinear' (RGB) or 'nearest' (XYZ / depth, no mixing across edges); pixels sampling
    outside the image get 0. Gathers from the single image (memory O(N S^2 C), never N full images).
    """
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"mode must be 'bilinear' or 'nearest', got {mode!r}")
    img = image.to(device=tf.device, dtype=torch.float32)
    if img.dim() == 2:
        img = img[..., None]
    H, W, C = img.shape
    src = _source_coords(tf.float(), out_size)  # (N,S,S,2)
    u, v = src[..., 0], src[..., 1]
    flat = img.reshape(H * W, C)

    def gather(ui, vi):
        ok = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        idx = (vi.clamp(0, H - 1) * W + ui.clamp(0, W - 1)).reshape(-1)
        val = flat[idx].reshape(*ui.shape, C)
        return val * ok[..., None]

    if mode == "nearest":
        out = gather(torch.round(u).long(), torch.round(v).long())
    else:
        u0f, v0f = torch.floor(u), torch.floor(v)
        au, av = (u - u0f)[..., None], (v - v0f)[..., None]
        u0, v0 = u0f.long(), v0f.long()
        out = (
            gather(u0, v0) * (1 - au) * (1 - av)
            + gather(u0 + 1, v0) * au * (1 - av)
            + gather(u0, v0 + 1) * (1 - au) * av
            + gather(u0 + 1, v0 + 1) * au * av
        )
    return out.permute(0, 3, 1, 2).contiguous()


def normalize_xyz(xyz: torch.Tensor, t: torch.Tensor, diameter_mm, z_min_mm: float) -> torch.Tensor:
    """(N, 3, S, S) camera XYZ mm -> normalised (xyz - t) / (D/2); zero where camera z < z_min_mm
    (all three channels) or where a channel's |value| >= 2 (that channel)."""
    N = xyz.shape[0]
    D = torch.as_tensor(diameter_mm, dtype=xyz.dtype, device=xyz.device).reshape(-1).expand(N)
    invalid_z = xyz[:, 2:3] < z_min_mm
    out = (xyz - t.to(xyz.dtype)[:, :, None, None]) / (D / 2)[:, None, None, None]
    invalid = invalid_z.expand_as(out) | (out.abs() >= XYZ_BOUND)
    return out.masked_fill(invalid, 0.0)


def rgb_to_unit(rgb: torch.Tensor) -> torch.Tensor:
    """Colours to [0, 1]: uint8 / values above 1.5 are divided by 255, float [0, 1] kept."""
    if rgb.dtype == torch.uint8:
        return rgb.float() / 255.0
    rgb = rgb.float()
    if rgb.numel() and float(rgb.max()) > 1.5:
        return rgb / 255.0
    return rgb


class QueryCrops:
    """The query-side (B) crops for N hypotheses, plus the crop intrinsics for the A side.

    ``QueryCrops.build(rgb (H,W,3), xyz_map (H,W,3) mm, K (3,3), t (N,3) mm, diameter_mm, ...)``
    -> attributes ``tf`` (N,3,3), ``K_crop`` (N,3,3), ``rgb`` (N,3,S,S) in [0,1], ``xyz`` (N,3,S,S) mm.
    """

    def __init__(self, tf, K_crop, rgb, xyz):
        self.tf, self.K_crop, self.rgb, self.xyz = tf, K_crop, rgb, xyz

    @classmethod
    def build(
        cls, rgb, xyz_map, K, t, diameter_mm, crop_ratio: float = CROP_RATIO, out_size: int = CROP_SIZE
    ) -> "QueryCrops":
        t = as_tensor(t)
        tf = crop_windows(K, t, diameter_mm, crop_ratio, out_size)
        K_crop = crop_transform_intrinsics(K, tf)
        rgb_c = rgb_to_unit(warp_to_crops(as_tensor(rgb, device=t.device), tf, out_size, "bilinear"))
        xyz_c = warp_to_crops(as_tensor(xyz_map, device=t.device), tf, out_size, "nearest")
        return cls(tf, K_crop, rgb_c, xyz_c)


def query_xyz_map(depth_mm: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-projected query depth (H, W) mm -> camera XYZ (H, W, 3) mm (0 where depth is 0)."""
    return backproject(as_tensor(depth_mm), as_tensor(K))


def network_input(
    rgb01: torch.Tensor, xyz_mm: torch.Tensor, t: torch.Tensor, diameter_mm, z_min_mm: float
) -> torch.Tensor:
    """Stack RGB (N,3,S,S) in [0,1] and normalised XYZ -> (N, 6, S, S) float32."""
    return torch.cat([rgb01.float(), normalize_xyz(xyz_mm.float(), t.float(), diameter_mm, z_min_mm)], 1)


def splat_to_channels(xyz: torch.Tensor, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Projection output (N, S, S, 3) xyz mm and colours -> ((N,3,S,S) [0,1] rgb, (N,3,S,S) xyz mm)."""
    return rgb_to_unit(rgb).permute(0, 3, 1, 2).float(), xyz.permute(0, 3, 1, 2).float()


def make_pair_inputs(
    points_obj: torch.Tensor,
    colors: torch.Tensor,
    rgb: torch.Tensor,
    xyz_map: torch.Tensor,
    K: torch.Tensor,
    diameter_mm,
    R: torch.Tensor,
    t: torch.Tensor,
    *,
    crop_ratio: float = CROP_RATIO,
    z_min_mm: float = Z_MIN_REFINE_MM,
    out_size: int = CROP_SIZE,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Network inputs for N hypotheses in one batched call.

    points_obj (P, 3) mm object frame (mirror-fused reference points), colors (P, 3) [0,1];
    rgb (H, W, 3) query image (uint8 or [0,1]); xyz_map (H, W, 3) mm back-projected query depth;
    K (3, 3); R (N, 3, 3), t (N, 3) mm. Returns A (projected reference, splatted with the
    per-hypothesis K_crop) and B (query crop), each (N, 6, S, S) float32.
    """
    crops = QueryCrops.build(rgb, xyz_map, K, t, diameter_mm, crop_ratio, out_size)
    pts_cam = transform_points(points_obj.to(t.dtype), R, t)  # (N,P,3)
    sp = splat(pts_cam, colors, crops.K_crop, out_size, out_size)
    rgbA, xyzA = splat_to_channels(sp.xyz, sp.rgb)
    A = network_input(rgbA, xyzA, t, diameter_mm, z_min_mm)
    B = network_input(crops.rgb, crops.xyz, t, diameter_mm, z_min_mm)
    return A, B
