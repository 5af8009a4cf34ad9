"""The projection module Pi: relative pose transform, mirror fusion, weighted z-buffer splatting
and the symmetry self-check.

Units: mm for points and depth, pixels for images. All hypotheses of a query go through one
batched call (no Python loop over hypotheses or points); computation happens on the device of
the input tensors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import MIRROR_PLANES, SPLAT_KERNEL_MM, SPLAT_LAMBDA
from .geometry import as_tensor, project
from .shapes import check_shape

_PLANE_AXIS = {"x": 0, "y": 1, "z": 2}


def transform_points(points_obj: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Object-frame points (P, 3) mm to the camera frames of N poses: (N, P, 3) = R p + t.

    With reference camera points X_r and reference pose P_r, the paper's relative transform
    p' = R_n R_r^T (p - t_r) + t_n is ``transform_points(R_r^T (X_r - t_r), R_n, t_n)``.

    Example:
        >>> R = torch.eye(3).expand(2, 3, 3)
        >>> t = torch.tensor([[0.0, 0.0, 500.0], [10.0, 0.0, 600.0]])
        >>> transform_points(torch.tensor([[1.0, 2.0, 3.0]]), R, t)
        tensor([[[  1.,   2., 503.]],
        <BLANKLINE>
                [[ 11.,   2., 603.]]])
    """
    n = check_shape(points_obj, "P 3", "points_obj")
    n = check_shape(R, "N 3 3", "R", n)
    check_shape(t, "N 3", "t", n)
    return torch.einsum("nij,pj->npi", R, points_obj) + t[:, None, :]


def relative_transform(points_ref_cam, R_ref, t_ref, R, t) -> torch.Tensor:
    """Reference-camera points (P, 3) mm -> hypothesis cameras (N, P, 3):
    p' = R_n R_r^T (p - t_r) + t_n."""
    points_obj = (points_ref_cam - t_ref) @ R_ref  # R_r^T (p - t_r), row form
    return transform_points(points_obj, R, t)


def mirror_points(points_obj: torch.Tensor, plane: str) -> torch.Tensor:
    """Reflect object-frame points (P, 3) across the plane x=0, y=0 or z=0 (negate that axis)."""
    if plane not in _PLANE_AXIS:
        raise ValueError(f"mirror plane must be one of {MIRROR_PLANES}, got {plane!r}")
    s = torch.ones(3, dtype=points_obj.dtype, device=points_obj.device)
    s[_PLANE_AXIS[plane]] = -1
    return points_obj * s


def grey(colors: torch.Tensor) -> torch.Tensor:
    """(P, 3) colours -> (P, 3) grey = mean(R, G, B) in every channel (the code's aggregate)."""
    return colors.mean(-1, keepdim=True).expand_as(colors).contiguous()


def mirror_fuse(points_obj: torch.Tensor, colors: torch.Tensor, plane: str | None):
    """Mirror fusion: append the reflection of the object-frame points across ``plane`` (None =
    no fusion) with grey colours. Returns (points (P', 3), colors (P', 3), is_mirrored (P',) bool);
    originals first."""
    P = points_obj.shape[0]
    if plane is None or plane == "none":
        return points_obj, colors, torch.zeros(P, dtype=torch.bool, device=points_obj.device)
    pts = torch.cat([points_obj, mirror_points(points_obj, plane)], 0)
    col = torch.cat([colors, grey(colors)], 0)
    mir = torch.cat(
        [torch.zeros(P, dtype=torch.bool, device=pts.device), torch.ones(P, dtype=torch.bool, device=pts.device)]
    )
    return pts, col, mir


@dataclass
class SplatOutput:
    """xyz (N, H, W, 3) camera-frame mm of the winning point (0 where empty); rgb (N, H, W, 3)
    its colour (0 where empty; dtype of the colours given); valid (N, H, W) bool; index
    (N, H, W) long, the winning point's index in P (-1 where empty)."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    valid: torch.Tensor
    index: torch.Tensor

    def __iter__(self):  # allows ``xyz, rgb, valid = splat(...)`` (index dropped)
        return iter((self.xyz, self.rgb, self.valid))


#: packed splat key: quantised energy (1/256 mm) in the high bits, point index in the low 24 bits
_Q = 256.0
_IDX_BITS = 24
_IDX_MASK = (1 << _IDX_BITS) - 1
_EMPTY = 1 << 62
_VALID_BELOW = 1 << 61


def _kernel_taps():
    """The 9 (du, dv, K mm) taps of the splat kernel."""
    return [(du, dv, SPLAT_KERNEL_MM[dv + 1][du + 1]) for dv in (-1, 0, 1) for du in (-1, 0, 1)]


def _pixels(points_cam: torch.Tensor, K: torch.Tensor, height: int, width: int, near_mm: float = 1.0):
    """Rounded pixels of (N, P, 3) camera points: (u0, v0) (N, P) long (clamped to a 10-px margin,
    NaN -> -10) and ``ok`` (N, P) bool: in front (z > near_mm) with the centre pixel inside the
    image or one pixel outside (such a point may still reach the image through the kernel)."""
    K = as_tensor(K, dtype=points_cam.dtype, device=points_cam.device)
    uv = project(points_cam, K)  # (N,P,2)
    z = points_cam[..., 2]
    u0 = torch.round(uv[..., 0]).nan_to_num(-10).clamp(-10, width + 10).long()
    v0 = torch.round(uv[..., 1]).nan_to_num(-10).clamp(-10, height + 10).long()
    ok = (z > near_mm) & (u0 >= -1) & (u0 <= width) & (v0 >= -1) & (v0 <= height)
    return u0, v0, ok


def _packed_zbuffer1(points_cam: torch.Tensor, u0, v0, ok, height: int, width: int) -> torch.Tensor:
    """The ordinary 1-pixel z-buffer of packed keys with a 1-px margin, flattened:
    ((N * (height + 2) * (width + 2)) + 1,) int64, entry (n, v + 1, u + 1) = the minimal key
    round(z * 256) << 24 | index of the points of hypothesis n whose rounded pixel is (u, v)
    (``_EMPTY`` where none; the last entry is a dump slot)."""
    N, P, _ = points_cam.shape
    if P > _IDX_MASK:
        raise ValueError(f"splat: at most {_IDX_MASK} points per hypothesis, got {P}")
    device = points_cam.device
    Hp, Wp = height + 2, width + 2
    total = N * Hp * Wp
    pix = (torch.arange(N, device=device)[:, None] * Hp + (v0 + 1)) * Wp + (u0 + 1)
    pix = torch.where(ok, pix, torch.full_like(pix, total))
    zq = torch.round(points_cam[..., 2].double() * _Q).clamp(0, (1 << 36)).long()
    key = (zq << _IDX_BITS) | torch.arange(P, device=device)[None, :]
    buf = torch.full((total + 1,), _EMPTY, dtype=torch.long, device=device)
    return buf.scatter_reduce(0, pix.reshape(-1), key.reshape(-1), reduce="amin", include_self=True)


def _tap_adds(kernel_lambda: float):
    """Integer key increments of the 9 taps {(du, dv): round(lambda K(du, dv) 256) << 24}."""
    return {(du, dv): int(round(kernel_lambda * k * _Q)) << _IDX_BITS for du, dv, k in _kernel_taps()}


def _separable(adds: dict):
    """(a(dv), b(du)) with adds[(du, dv)] == a[dv] + b[du] for every tap, or None."""
    a = {dv: adds[(0, dv)] for dv in (-1, 0, 1)}
    b = {du: adds[(du, 0)] - adds[(0, 0)] for du in (-1, 0, 1)}
    if all(adds[(du, dv)] == a[dv] + b[du] for du in (-1, 0, 1) for dv in (-1, 0, 1)):
        return a, b
    return None


def _min3(centre: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, add: dict):
    """min(centre + add[0], lo + add[-1], hi + add[1]) elementwise, in as few passes as the taps allow:
    a 0 tap adds nothing, and equal outer taps are added once to min(lo, hi) (exact: adding the same
    constant is monotone, in integers and in floats, so min(a + c, b + c) == min(a, b) + c)."""
    if add[-1] == add[1]:
        outer = torch.minimum(lo, hi)
        if add[1]:
            outer = outer + add[1]
    else:
        outer = torch.minimum(lo + add[-1] if add[-1] else lo, hi + add[1] if add[1] else hi)
    return torch.minimum(centre + add[0] if add[0] else centre, outer)


def _separable_min(buf: torch.Tensor, a: dict, b: dict, height: int, width: int) -> torch.Tensor:
    """The 9-tap minimum of a 1-px padded buffer buf (N, height + 2, width + 2) with the separable
    taps a(dv) + b(du): best[:, y, x] = min over dv, du of buf[:, y + 1 - dv, x + 1 - du] + a[dv] + b[du],
    (N, height, width): a 3-tap minimum over rows, then one over columns (min and + commute exactly)."""
    rows = _min3(buf[:, 1 : 1 + height], buf[:, 2 : 2 + height], buf[:, 0:height], a)  # dv = 0, -1, +1
    return _min3(rows[:, :, 1 : 1 + width], rows[:, :, 2 : 2 + width], rows[:, :, 0:width], b)


def _packed_zbuffer(
    points_cam: torch.Tensor,
    K: torch.Tensor,
    height: int,
    width: int,
    kernel_lambda: float = SPLAT_LAMBDA,
    near_mm: float = 1.0,
) -> torch.Tensor:
    """Per-pixel minimal packed key (N, H, W) int64 (``_EMPTY`` where no point): key =
    round(E * 256) << 24 | point index, E = z + lambda * K(du, dv).

    A point landing (rounded) on pixel c competes for the pixels c + (du, dv) with energy
    z + lambda K(du, dv); so pixel p's minimum is min over the 9 taps of (zbuf1[p - (du, dv)] +
    lambda K(du, dv)), where zbuf1 is the ordinary 1-pixel z-buffer of packed keys (one
    scatter_reduce amin over all N*P points, flattened to N*H*W) -- identical winners, 9x less
    scattering. The kernel of the paper is separable (K(du, dv) = k(du) + k(dv)), so the 9-tap
    min is done as a 3-tap min over rows then over columns (min and + commute exactly on the
    integer keys)."""
    if points_cam.dim() != 3 or points_cam.shape[-1] != 3:
        raise ValueError(f"points_cam must be (N, P, 3), got {tuple(points_cam.shape)}")
    N = points_cam.shape[0]
    u0, v0, ok = _pixels(points_cam, K, height, width, near_mm)
    buf = _packed_zbuffer1(points_cam, u0, v0, ok, height, width)
    buf = buf[:-1].reshape(N, height + 2, width + 2)  # padded 1-px z-buffer: buf[:, c_v + 1, c_u + 1]
    adds = _tap_adds(kernel_lambda)
    sep = _separable(adds)
    if sep is not None:
        return _separable_min(buf, *sep, height, width)
    best = torch.full((N, height, width), _EMPTY, dtype=torch.long, device=points_cam.device)
    for (du, dv), add in adds.items():  # 9 fixed taps (not a loop over points or hypotheses)
        src = buf[:, 1 - dv : 1 - dv + height, 1 - du : 1 - du + width]
        best = torch.minimum(best, src + add)  # _EMPTY + add stays above every real key
    return best


#: the float z-buffer quantises z to 1/256 mm exactly like the packed keys; float32 holds those
#: values exactly below 2^24 / 256 mm = 65.5 m (farther points are clamped there)
_FLOAT_Z_MAX_MM = float((1 << 24) - 1) / _Q


def _float_zbuffer(
    points_cam: torch.Tensor, u0, v0, ok, height: int, width: int, kernel_lambda: float = SPLAT_LAMBDA
) -> torch.Tensor:
    """Minimal splat energy per pixel (N, H, W) float32 mm (inf where empty) from float keys:
    the same values as the packed-key z-buffer (z rounded to 1/256 mm, kernel taps in whole
    1/256 mm, all exact in float32), at half the memory traffic of int64 keys, for callers that need
    no winner index."""
    N = points_cam.shape[0]
    Hp, Wp = height + 2, width + 2
    total = N * Hp * Wp
    pix = (torch.arange(N, device=points_cam.device)[:, None] * Hp + (v0 + 1)) * Wp + (u0 + 1)
    pix = torch.where(ok, pix, total)
    # quantise in the input dtype (float64 points round exactly like the packed keys), then float32
    zq = (torch.round(points_cam[..., 2].clamp(0, _FLOAT_Z_MAX_MM) * _Q) / _Q).float()
    buf = torch.full((total + 1,), float("inf"), dtype=torch.float32, device=points_cam.device)
    buf = buf.scatter_reduce(0, pix.reshape(-1), zq.reshape(-1), reduce="amin", include_self=True)
    buf = buf[:-1].reshape(N, Hp, Wp)
    adds = _tap_adds(kernel_lambda)
    sep = _separable(adds)
    if sep is None:
        best = torch.full((N, height, width), float("inf"), dtype=torch.float32, device=points_cam.device)
        for (du, dv), add in adds.items():
            src = buf[:, 1 - dv : 1 - dv + height, 1 - du : 1 - du + width]
            best = torch.minimum(best, src + (add >> _IDX_BITS) / _Q)
        return best
    a, b = ({k: (v >> _IDX_BITS) / _Q for k, v in d.items()} for d in sep)
    return _separable_min(buf, a, b, height, width)


def zbuffer_at_points(
    points_cam: torch.Tensor,
    K: torch.Tensor,
    height: int,
    width: int,
    kernel_lambda: float = SPLAT_LAMBDA,
    near_mm: float = 1.0,
):
    """The splat z-buffer of :func:`zbuffer` read at each point's own rounded pixel, sharing
    the projection: (energy (N, P) mm, inf where the point's pixel is outside the image or the
    point is behind ``near_mm``; u0, v0 (N, P) long; inside (N, P) bool). Equal to
    ``zbuffer(...)[n, v0, u0]``."""
    N, P, _ = points_cam.shape
    u0, v0, ok = _pixels(points_cam, K, height, width, near_mm)
    zb = _float_zbuffer(points_cam, u0, v0, ok, height, width, kernel_lambda)
    inside = ok & (u0 >= 0) & (u0 < width) & (v0 >= 0) & (v0 < height)
    pix = torch.arange(N, device=points_cam.device)[:, None] * (height * width) + v0 * width + u0
    pix = torch.where(inside, pix, 0)
    e = zb.reshape(-1).index_select(0, pix.reshape(-1)).reshape(pix.shape).to(points_cam.dtype)
    e = torch.where(inside, e, float("inf"))
    return e, u0, v0, inside


def zbuffer(
    points_cam: torch.Tensor, K: torch.Tensor, height: int, width: int, kernel_lambda: float = SPLAT_LAMBDA
) -> torch.Tensor:
    """Minimal splat energy per pixel (N, H, W) in mm (inf where empty), the z-buffer of
    :func:`splat` without retrieving the winners (same values, computed on float keys)."""
    if points_cam.dim() != 3 or points_cam.shape[-1] != 3:
        raise ValueError(f"points_cam must be (N, P, 3), got {tuple(points_cam.shape)}")
    u0, v0, ok = _pixels(points_cam, K, height, width)
    return _float_zbuffer(points_cam, u0, v0, ok, height, width, kernel_lambda).to(points_cam.dtype)


def splat(
    points_cam: torch.Tensor,
    colors: torch.Tensor | None,
    K: torch.Tensor,
    height: int,
    width: int,
    *,
    kernel_lambda: float = SPLAT_LAMBDA,
    near_mm: float = 1.0,
) -> SplatOutput:
    """Weighted z-buffer 3x3 splatting of N point sets into N images, in one batched call.

    points_cam (N, P, 3) mm; colors (P, 3) or (N, P, 3) (any float range) or None;
    K (3, 3) or (N, 3, 3) (per-hypothesis crops); output size height x width.
    Each point with z > near_mm projects to (u, v), rounded to the pixel (u0, v0) (pixel centres
    at integers), and competes for the 9 pixels (u0+du, v0+dv) with energy
    E = z + lambda * K[dv][du] (K in mm: 0 centre, 1 edge, 2 corner neighbours). Per pixel the
    point of minimal E wins (E compared at 1/256 mm; ties: the lower point index); its camera
    XYZ and colour are written (index-map retrieval).
    Implementation: scatter_reduce(amin) of a packed (energy, index) key over the flattened
    (N*H*W) buffer, then a 9-tap min (see :func:`_packed_zbuffer`).

    Example (one point 500 mm in front of a 4 x 4 camera covers its pixel and the 8 around it):
        >>> K = torch.tensor([[100.0, 0, 1.0], [0, 100.0, 1.0], [0, 0, 1]])
        >>> out = splat(torch.tensor([[[0.0, 0.0, 500.0]]]), None, K, 4, 4)
        >>> out.valid[0].int()
        tensor([[1, 1, 1, 0],
                [1, 1, 1, 0],
                [1, 1, 1, 0],
                [0, 0, 0, 0]], dtype=torch.int32)
        >>> float(out.xyz[0, 1, 1, 2])  # the winner's depth (mm)
        500.0
    """
    n = check_shape(points_cam, "N P 3", "points_cam")
    if colors is not None:
        check_shape(colors, ("P C", "N P C"), "colors", n)
    check_shape(K, ("3 3", "N 3 3"), "K", n)
    N, P, _ = points_cam.shape
    device, dtype = points_cam.device, points_cam.dtype
    best = _packed_zbuffer(points_cam, K, height, width, kernel_lambda, near_mm).reshape(-1)
    valid = best < _VALID_BELOW
    idx = torch.where(valid, best & _IDX_MASK, torch.zeros_like(best))  # point index in P
    flat_idx = torch.arange(N, device=device).repeat_interleave(height * width) * P + idx
    zero = torch.zeros((), dtype=dtype, device=device)
    xyz = torch.where(valid[:, None], points_cam.reshape(N * P, 3)[flat_idx], zero)
    if colors is None:
        rgb = torch.zeros_like(xyz)
    else:
        cdt = colors.dtype if isinstance(colors, torch.Tensor) and colors.is_floating_point() else torch.float32
        colors = as_tensor(colors, dtype=cdt, device=device)
        col = colors[idx] if colors.dim() == 2 else colors.reshape(N * P, -1)[flat_idx]
        rgb = torch.where(valid[:, None], col, torch.zeros((), dtype=col.dtype, device=device))
    index = torch.where(valid, idx, torch.full_like(idx, -1))
    return SplatOutput(
        xyz=xyz.reshape(N, height, width, 3),
        rgb=rgb.reshape(N, height, width, -1),
        valid=valid.reshape(N, height, width),
        index=index.reshape(N, height, width),
    )


def splat_depth(
    points_cam: torch.Tensor,
    K: torch.Tensor,
    height: int,
    width: int,
    *,
    kernel_lambda: float = SPLAT_LAMBDA,
    near_mm: float = 1.0,
):
    """The winners of :func:`splat` without the xyz / colour images, for scorers that need the
    depth and the winner only: (z (N, H, W) mm of the winning point, meaningless (but finite)
    where not valid; valid (N, H, W) bool; index (N, H, W) long, the winner's index in P,
    0 where not valid -- mask with ``valid``)."""
    N, P, _ = points_cam.shape
    best = _packed_zbuffer(points_cam, K, height, width, kernel_lambda, near_mm)
    valid = best < _VALID_BELOW
    idx = best & _IDX_MASK  # 0 where empty (_EMPTY and the tap increments have no low bits)
    z = torch.gather(points_cam[..., 2], 1, idx.reshape(N, -1)).reshape(N, height, width)
    return z, valid, idx


def self_check_distortions(points_obj, colors, R_ref, t_ref, K_ref, depth_ref_mm, valid_ref, size_mm):
    """Symmetry self-check. For each candidate plane (x, y, z) and "none": fuse, self-project at
    the reference pose P_r with the reference K, and compare with the reference depth. All four
    candidates are splatted in one batched call.

    Distortion, in units of the object radius D/2 (as the code's normalised XYZ maps) = mean
    over the pixels valid in the reference or in the projection of |z_proj - z_ref| / (D/2)
    where both are valid, and 1 where only one is: a mirrored point that lands in front of the
    observed surface, or outside the observed silhouette (impossible for a truly symmetric
    object, whose mirror image is itself), costs.

    points_obj (P,3) mm, colors (P,3) (unused, kept for the signature), R_ref (3,3), t_ref (3,)
    mm, K_ref (3,3), depth_ref_mm (H,W), valid_ref (H,W) bool, size_mm float.
    Returns {plane: distortion} for "x", "y", "z", "none".
    """
    H, W = depth_ref_mm.shape
    # one batch of 4 "hypotheses", each with its own point set (originals + mirror, or
    # originals twice for "none" so that every batch row has 2P points)
    sets = [torch.cat([points_obj, mirror_points(points_obj, p)], 0) for p in MIRROR_PLANES]
    sets.append(torch.cat([points_obj, points_obj], 0))
    pts = torch.stack(sets, 0)  # (4, 2P, 3) object frame
    cam = torch.einsum("ij,npj->npi", R_ref, pts) + t_ref
    out = splat(cam, None, K_ref, H, W)
    zproj = out.xyz[..., 2]
    both = valid_ref[None] & out.valid
    one = valid_ref[None] ^ out.valid
    err = ((zproj - depth_ref_mm[None]).abs() / (size_mm / 2) * both).sum((1, 2)) + one.sum((1, 2))
    err = err / (valid_ref[None] | out.valid).sum((1, 2)).clamp_min(1)
    names = list(MIRROR_PLANES) + ["none"]
    return {n: float(e) for n, e in zip(names, err)}
