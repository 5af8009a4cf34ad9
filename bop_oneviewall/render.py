"""Batched triangle-mesh rasteriser in pure torch (no OpenGL): depth, mask and unshaded colour.

``render_mesh`` renders one mesh under B poses in one call, on the device of its inputs (CPU or CUDA).

Conventions
-----------
* Units: millimetres for vertices, translations and depth; pixels for image coordinates.
* Poses are model-to-camera: a model point X maps to the camera point ``R X + t`` (mm).
* Camera: OpenCV pinhole, ``u = fx X/Z + s Y/Z + cx``, ``v = fy Y/Z + cy`` (K row-major, skew allowed).
* ``pixel_offset``: pixel (x, y) samples the image point (u, v) = (x + pixel_offset, y + pixel_offset).
  0.5 (default) reproduces the BOP toolkit's OpenGL/vispy renderer (its pixel x is the square
  [x, x+1) whose centre is u = x + 0.5), which is what the BOP ground truth (masks, rendered depth)
  and VSD scoring use. 0.0 is the OpenCV / back-projection convention (pixel x is at u = x), the one
  ``geometry.backproject`` assumes. Rendering with offset ``o`` and principal point (cx, cy) equals
  rendering with offset 0 and principal point (cx - o, cy - o).
* Depth is z along the optical axis (not the ray length), exact for planar triangles: the winning
  face of a pixel is intersected with the pixel's ray in camera space (perspective-correct).
  0 = background. Nearest surface wins; back faces are drawn (BOP meshes need not be closed or
  consistently oriented).
* Near plane: camera-space z <= ``near`` (mm) is cut away: triangles entirely behind are dropped and
  triangles crossing the plane are clipped against it, so nothing behind the camera is ever drawn.
* Coverage: a pixel belongs to a triangle when its sample point lies inside it; sample points
  exactly on an edge follow one consistent tie rule (symbolic perturbation of the sample point
  along (1, eps)), so meshes are watertight: no pixel on a shared edge is missed or drawn twice.
* Colour: ``vertex_colors`` (V,3) in [0,1], interpolated with perspective-correct barycentric
  weights, or ``uv`` (V,2) + ``texture`` (Ht,Wt,3) uint8 sampled bilinearly with the OpenGL texture
  convention (uv origin at the bottom-left of the image, texel centres at (i + 0.5) / Wt, clamp to
  edge). No lighting/shading (albedo only).

Algorithm (no Python loop over faces or pixels): project the vertices, clip/cull faces, compute each
face's integer pixel bounding box, enumerate the candidate (face, pixel) pairs with
``repeat_interleave`` (in chunks of at most ``max_pairs`` pairs), run the edge-function inside test,
z-buffer with one ``scatter_reduce(amin)`` on a 64-bit key (float32 bits of z << 32 | face id), then a
per-pixel pass on the winners for the exact depth and the barycentric colour.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from bop_toolkit_adapter.errors import BopInputError

__all__ = ["RenderOutput", "render_mesh", "render_depth", "DEFAULT_NEAR_MM"]

DEFAULT_NEAR_MM = 1.0
_INT64_MAX = torch.iinfo(torch.int64).max
_LOW32 = 0xFFFFFFFF


@dataclass
class RenderOutput:
    """Result of :func:`render_mesh` for B poses.

    depth: (B,H,W) z in mm (computation dtype), 0 = empty.
    mask: (B,H,W) bool, True where a face was drawn.
    rgb: (B,H,W,3) float in [0,1] (0 on the background) or None when no colour source was given.
    face_id: (B,H,W) int64 index of the visible face, -1 = empty; only with ``return_face_id=True``.
    """

    depth: torch.Tensor
    mask: torch.Tensor
    rgb: Optional[torch.Tensor] = None
    face_id: Optional[torch.Tensor] = None


# ---------------------------------------------------------------------------------------------
# input handling
# ---------------------------------------------------------------------------------------------


def _first_device(*xs) -> torch.device:
    for x in xs:
        if isinstance(x, torch.Tensor):
            return x.device
    return torch.device("cpu")


def _to(x, dtype, device, name: str) -> torch.Tensor:
    try:
        if isinstance(x, torch.Tensor):
            return x.to(device=device, dtype=dtype)
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise BopInputError(f"render_mesh: field '{name}' cannot be converted to a tensor ({exc})") from None


def _check_shape(x: torch.Tensor, shape: Sequence[Optional[int]], name: str) -> None:
    ok = x.dim() == len(shape) and all(s is None or s == d for s, d in zip(shape, x.shape))
    if not ok:
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise BopInputError(f"render_mesh: field '{name}' must have shape {want}, got {tuple(x.shape)}")


def _default_dtype(vertices) -> torch.dtype:
    dt = vertices.dtype if isinstance(vertices, (torch.Tensor, np.ndarray)) else None
    if dt in (torch.float64, np.float64, np.dtype("float64")):
        return torch.float64
    return torch.float32


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------


def render_mesh(vertices, faces, K, R, t, height: int, width: int, *, vertex_colors=None, uv=None,
                texture=None, pixel_offset: float = 0.5, bbox=None, near: float = DEFAULT_NEAR_MM,
                device=None, dtype: Optional[torch.dtype] = None, return_face_id: bool = False,
                max_pairs: int = 1 << 22, max_faces_per_chunk: int = 1 << 21) -> RenderOutput:
    """Rasterise a triangle mesh under B poses (see the module docstring for all conventions).

    Args:
        vertices: (V,3) model points, mm.
        faces: (F,3) int vertex indices.
        K: (3,3) or (B,3,3) intrinsics (OpenCV, pixel centres at integer u when pixel_offset = 0).
        R: (B,3,3) (or (3,3) for B = 1) model-to-camera rotations.
        t: (B,3) (or (3,)) model-to-camera translations, mm.
        height, width: image size in pixels.
        vertex_colors: optional (V,3) colours in [0,1] (uint8 0..255 accepted too).
        uv, texture: optional (V,2) texture coordinates and (Ht,Wt,3) uint8 image (used when
            vertex_colors is None).
        pixel_offset: pixel (x, y) samples the image point (x + offset, y + offset); 0.5 = BOP toolkit
            OpenGL renderer (VSD, BOP masks), 0.0 = OpenCV convention.
        bbox: optional window (x0, y0, x1, y1) in pixels, half-open (x0 <= x < x1, y0 <= y < y1), or
            (B,4) one per pose: only pixels inside are rasterised, the others stay empty.
        near: near-plane distance in mm (z <= near is clipped away).
        device: computation device (default: the device of the first tensor input, else CPU).
        dtype: computation/output float dtype (default: float64 if vertices are float64, else float32).
        return_face_id: also return the visible face index per pixel.
        max_pairs: at most this many candidate (face, pixel) pairs are processed at once (memory bound).
        max_faces_per_chunk: poses are processed in groups of at most this many face instances.

    Returns:
        RenderOutput(depth (B,H,W) mm, mask (B,H,W) bool, rgb (B,H,W,3) in [0,1] or None, face_id).

    Raises:
        BopInputError: on inputs of the wrong shape or type (the message names the field).
    """
    H, W = int(height), int(width)
    if H <= 0 or W <= 0:
        raise BopInputError(f"render_mesh: image size must be positive, got height={height} width={width}")
    dev = torch.device(device) if device is not None else _first_device(vertices, faces, R, t, K)
    dt = dtype if dtype is not None else _default_dtype(vertices)
    if dt not in (torch.float32, torch.float64):
        raise BopInputError(f"render_mesh: dtype must be float32 or float64, got {dt}")

    verts = _to(vertices, dt, dev, "vertices")
    _check_shape(verts, (None, 3), "vertices")
    fcs = _to(faces, torch.int64, dev, "faces")
    _check_shape(fcs, (None, 3), "faces")
    nV, nF = verts.shape[0], fcs.shape[0]
    if nF and (int(fcs.min()) < 0 or int(fcs.max()) >= nV):
        raise BopInputError(f"render_mesh: field 'faces' indexes vertices outside 0..{nV - 1}")
    Rt = _to(R, dt, dev, "R")
    if Rt.dim() == 2:
        Rt = Rt[None]
    _check_shape(Rt, (None, 3, 3), "R")
    B = Rt.shape[0]
    tt = _to(t, dt, dev, "t")
    if tt.numel() != 3 * B:
        raise BopInputError(f"render_mesh: field 't' must have shape ({B}, 3), got {tuple(tt.shape)}")
    tt = tt.reshape(B, 3)
    Kt = _to(K, dt, dev, "K")
    if Kt.dim() == 2:
        _check_shape(Kt, (3, 3), "K")
        Kt = Kt[None].expand(B, 3, 3)
    _check_shape(Kt, (B, 3, 3), "K")
    if not bool(torch.isfinite(Kt).all()) or bool((Kt[:, 0, 0] == 0).any()) or bool((Kt[:, 1, 1] == 0).any()):
        raise BopInputError("render_mesh: field 'K' must be finite with non-zero fx, fy")

    colors = tex = uvt = None
    if vertex_colors is not None:
        colors = _to(vertex_colors, dt, dev, "vertex_colors")
        _check_shape(colors, (nV, 3), "vertex_colors")
        if isinstance(vertex_colors, np.ndarray) and vertex_colors.dtype == np.uint8 or (
                isinstance(vertex_colors, torch.Tensor) and vertex_colors.dtype == torch.uint8):
            colors = colors / 255.0
    elif texture is not None or uv is not None:
        if texture is None or uv is None:
            raise BopInputError("render_mesh: texturing needs both 'uv' and 'texture'")
        uvt = _to(uv, dt, dev, "uv")
        _check_shape(uvt, (nV, 2), "uv")
        tex = _to(texture, dt, dev, "texture")
        if tex.dim() == 2:
            tex = tex[..., None].expand(-1, -1, 3)
        _check_shape(tex, (None, None, 3), "texture")
        is_u8 = (isinstance(texture, np.ndarray) and texture.dtype == np.uint8) or (
            isinstance(texture, torch.Tensor) and texture.dtype == torch.uint8)
        if is_u8 or float(tex.max()) > 1.0:
            tex = tex / 255.0

    # window per pose (half-open), intersected with the image
    win = torch.tensor([0, 0, W, H], dtype=torch.int64, device=dev).expand(B, 4).clone()
    if bbox is not None:
        bb = _to(bbox, torch.float64, dev, "bbox")
        if bb.dim() == 1:
            _check_shape(bb, (4,), "bbox")
            bb = bb[None].expand(B, 4)
        _check_shape(bb, (B, 4), "bbox")
        bb = bb.round().to(torch.int64)
        win[:, 0] = bb[:, 0].clamp(0, W)
        win[:, 1] = bb[:, 1].clamp(0, H)
        win[:, 2] = bb[:, 2].clamp(0, W)
        win[:, 3] = bb[:, 3].clamp(0, H)

    depth = torch.zeros(B * H * W, dtype=dt, device=dev)
    face_out = torch.full((B * H * W,), -1, dtype=torch.int64, device=dev) if return_face_id else None
    want_rgb = colors is not None or tex is not None
    rgb = torch.zeros(B * H * W, 3, dtype=dt, device=dev) if want_rgb else None

    if nF > 0 and B > 0:
        Kinv = torch.linalg.inv(Kt)
        bc = max(1, min(B, max_faces_per_chunk // max(nF, 1), (1 << 23) // (H * W)))
        for b0 in range(0, B, bc):
            b1 = min(B, b0 + bc)
            _render_chunk(verts, fcs, Kt[b0:b1], Kinv[b0:b1], Rt[b0:b1], tt[b0:b1], win[b0:b1], b0, H, W,
                          float(pixel_offset), float(near), colors, uvt, tex, depth, rgb, face_out,
                          int(max_pairs))

    depth = depth.view(B, H, W)
    return RenderOutput(
        depth=depth,
        mask=depth > 0,
        rgb=rgb.view(B, H, W, 3) if rgb is not None else None,
        face_id=face_out.view(B, H, W) if face_out is not None else None,
    )


def render_depth(vertices, faces, K, R, t, height: int, width: int, **kwargs) -> torch.Tensor:
    """Depth only: (B,H,W) z in mm (0 = empty). Same arguments as :func:`render_mesh`."""
    kwargs.pop("vertex_colors", None)
    kwargs.pop("uv", None)
    kwargs.pop("texture", None)
    return render_mesh(vertices, faces, K, R, t, height, width, **kwargs).depth


# ---------------------------------------------------------------------------------------------
# core
# ---------------------------------------------------------------------------------------------


def _project(P: torch.Tensor, K: torch.Tensor):
    """Camera points (N,...,3) with per-row K (N,3,3) broadcast over the middle dims -> u, v, 1/z."""
    shape = [K.shape[0]] + [1] * (P.dim() - 2)
    fx, s, cx = K[:, 0, 0].view(shape), K[:, 0, 1].view(shape), K[:, 0, 2].view(shape)
    fy, cy = K[:, 1, 1].view(shape), K[:, 1, 2].view(shape)
    iz = 1.0 / P[..., 2]
    u = (fx * P[..., 0] + s * P[..., 1]) * iz + cx
    v = (fy * P[..., 1]) * iz + cy
    return u, v, iz


def _clip_near(tri: torch.Tensor, inside: torch.Tensor, near: float):
    """Clip triangles crossing z = near.

    tri: (M,3,3) camera-space vertices of faces with 1 or 2 vertices in front (z > near);
    inside: (M,3) bool. Returns (T,3,3) triangles (z >= near) and (T,) index into the M inputs.
    """
    M = tri.shape[0]
    dev = tri.device
    n_in = inside.sum(-1)
    one = n_in == 1
    # rotate so that (in, out, out) for one-in faces and (in, in, out) for two-in faces
    k_in = inside.to(torch.int64).argmax(-1)
    k_out = (~inside).to(torch.int64).argmax(-1)
    start = torch.where(one, k_in, (k_out + 1) % 3)
    perm = (start[:, None] + torch.arange(3, device=dev)[None]) % 3  # (M,3)
    P = torch.gather(tri, 1, perm[..., None].expand(M, 3, 3))
    P0, P1, P2 = P[:, 0], P[:, 1], P[:, 2]

    def cut(Pi, Po):  # point on segment Pi (z > near) -> Po (z <= near) at z = near
        s = (near - Pi[:, 2:3]) / (Po[:, 2:3] - Pi[:, 2:3])
        X = Pi + (Po - Pi) * s
        X[:, 2] = near
        return X

    I01, I02, I12 = cut(P0, P1), cut(P0, P2), cut(P1, P2)
    ar = torch.arange(M, device=dev)
    # one-in: (P0, I01, I02); two-in: (P0, P1, I12) and (P0, I12, I02)
    t_one = torch.stack([P0, I01, I02], 1)[one]
    two = ~one
    t_two_a = torch.stack([P0, P1, I12], 1)[two]
    t_two_b = torch.stack([P0, I12, I02], 1)[two]
    tris = torch.cat([t_one, t_two_a, t_two_b], 0)
    src = torch.cat([ar[one], ar[two], ar[two]], 0)
    return tris, src


def _render_chunk(verts, fcs, K, Kinv, R, t, win, b_base, H, W, offset, near, colors, uv, tex,
                  depth_out, rgb_out, face_out, max_pairs):
    """Render poses b_base .. b_base + Bc - 1 into the flat outputs (see render_mesh)."""
    dev, dt = verts.device, verts.dtype
    Bc = R.shape[0]
    nF = fcs.shape[0]
    Pc = torch.matmul(verts[None], R.transpose(1, 2)) + t[:, None, :]  # (Bc,V,3) camera, mm
    zf = Pc[..., 2][:, fcs]  # (Bc,F,3)
    inside = zf > near
    n_in = inside.sum(-1)  # (Bc,F)

    # --- faces entirely in front: gather projected vertices
    uv_, vv_, iz_ = _project(Pc, K)  # (Bc,V)
    if bool((n_in == 3).all()):
        bf = None
        X = uv_[:, fcs].reshape(-1, 3)
        Y = vv_[:, fcs].reshape(-1, 3)
        IZ = iz_[:, fcs].reshape(-1, 3)
        tri_b = torch.arange(Bc, device=dev).repeat_interleave(nF)
        tri_f = torch.arange(nF, device=dev).repeat(Bc)
    else:
        bf = (n_in == 3).nonzero()
        tri_b, tri_f = bf[:, 0], bf[:, 1]
        vid = fcs[tri_f]  # (T,3)
        X = uv_[tri_b[:, None], vid]
        Y = vv_[tri_b[:, None], vid]
        IZ = iz_[tri_b[:, None], vid]
        cross = ((n_in == 1) | (n_in == 2)).nonzero()
        if cross.shape[0]:
            cb, cf = cross[:, 0], cross[:, 1]
            tri = Pc[cb[:, None], fcs[cf]]  # (M,3,3)
            ctri, src = _clip_near(tri, inside[cb, cf], near)
            cb, cf = cb[src], cf[src]
            cu, cv, ciz = _project(ctri, K[cb])
            X, Y, IZ = torch.cat([X, cu]), torch.cat([Y, cv]), torch.cat([IZ, ciz])
            tri_b, tri_f = torch.cat([tri_b, cb]), torch.cat([tri_f, cf])

    # --- sample-space coordinates: pixel (px, py) samples (px - ox, py - oy) exactly
    ox, oy = float(W // 2), float(H // 2)
    X = X - (offset + ox)
    Y = Y - (offset + oy)

    # --- integer bbox of sample points inside each triangle's bbox, clamped to the pose window
    wb = win[tri_b]  # (T,4)
    xlo = torch.ceil(X.amin(-1)) + ox
    xhi = torch.floor(X.amax(-1)) + ox
    ylo = torch.ceil(Y.amin(-1)) + oy
    yhi = torch.floor(Y.amax(-1)) + oy
    finite = torch.isfinite(xlo) & torch.isfinite(xhi) & torch.isfinite(ylo) & torch.isfinite(yhi)
    big = float(4 * (H + W) + 8)
    xlo = torch.maximum(xlo.clamp(-big, big).nan_to_num(0).to(torch.int64), wb[:, 0])
    xhi = torch.minimum(xhi.clamp(-big, big).nan_to_num(0).to(torch.int64), wb[:, 2] - 1)
    ylo = torch.maximum(ylo.clamp(-big, big).nan_to_num(0).to(torch.int64), wb[:, 1])
    yhi = torch.minimum(yhi.clamp(-big, big).nan_to_num(0).to(torch.int64), wb[:, 3] - 1)
    nx = xhi - xlo + 1
    ny = yhi - ylo + 1
    x0, x1, x2 = X[:, 0], X[:, 1], X[:, 2]
    y0, y1, y2 = Y[:, 0], Y[:, 1], Y[:, 2]
    area2 = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    keep = finite & (nx > 0) & (ny > 0) & (area2 != 0) & torch.isfinite(area2)
    sel = keep.nonzero().squeeze(1)
    if sel.numel() == 0:
        return
    X, Y, IZ, area2 = X[sel], Y[sel], IZ[sel], area2[sel]
    tri_b, tri_f = tri_b[sel], tri_f[sel]
    xlo, ylo, nx, ny = xlo[sel], ylo[sel], nx[sel], ny[sel]
    # zbuffer window = union of the face boxes (shared by the poses of this chunk)
    wx0, wy0 = int(xlo.min()), int(ylo.min())
    wx1, wy1 = int((xlo + nx).max()), int((ylo + ny).max())
    ww, wh = wx1 - wx0, wy1 - wy0

    # --- per-triangle coefficient table: edge functions E_i = a_i x + b_i y + c_i (edge opposite
    # vertex i, from vertex i+1 to i+2), sign-normalised so that the interior is E > 0; 1/z plane.
    x0, x1, x2 = X[:, 0], X[:, 1], X[:, 2]
    y0, y1, y2 = Y[:, 0], Y[:, 1], Y[:, 2]
    xa = torch.stack([x1, x2, x0], 1)  # edge start
    ya = torch.stack([y1, y2, y0], 1)
    xb = torch.stack([x2, x0, x1], 1)  # edge end
    yb = torch.stack([y2, y0, y1], 1)
    ea = ya - yb
    eb = xb - xa
    ec = xa * yb - xb * ya
    sgn = torch.sign(area2)[:, None]
    inv_a2 = 1.0 / area2[:, None]
    # 1/z is affine in screen space: iz(x,y) = sum_i E_i(x,y) iz_i / area2 (signed, before flipping)
    pa = (ea * IZ * inv_a2).sum(1)
    pb = (eb * IZ * inv_a2).sum(1)
    pc = (ec * IZ * inv_a2).sum(1)
    ea, eb, ec = ea * sgn, eb * sgn, ec * sgn
    # tie rule for E == 0: include iff the sample moved by (1, eps) is inside: a > 0 or (a == 0 and b > 0)
    tie = ((ea > 0) | ((ea == 0) & (eb > 0))).to(dt)
    izmin, izmax = IZ.amin(1), IZ.amax(1)
    table = torch.cat([ea, eb, ec, tie, torch.stack([pa, pb, pc, izmin, izmax], 1)], 1)  # (T,17)
    pix_base = (tri_b * (wh * ww) - wy0 * ww - wx0)  # flat index = base + py*ww + px

    zbuf = torch.full((Bc * wh * ww,), _INT64_MAX, dtype=torch.int64, device=dev)
    counts = nx * ny
    cum = counts.cumsum(0)
    total = int(cum[-1])
    # chunk boundaries over triangles so that each chunk holds <= max_pairs pairs (a bigger single face alone)
    if total <= max_pairs:
        bounds = [0, counts.numel()]
    else:
        marks = torch.arange(max_pairs, total, max_pairs, device=dev, dtype=cum.dtype)
        cut = torch.searchsorted(cum, marks, right=True).tolist()
        bounds = sorted(set([0] + [c for c in cut] + [counts.numel()]))
    for s, e in zip(bounds[:-1], bounds[1:]):
        if e <= s:
            continue
        cnt = counts[s:e]
        P = int(cnt.sum())
        if P == 0:
            continue
        ti = torch.repeat_interleave(torch.arange(s, e, device=dev), cnt, output_size=P)  # (P,)
        excl = (cum[s:e] - cnt)[ti - s] - (cum[s] - cnt[0])
        k = torch.arange(P, device=dev) - excl
        nxi = nx[ti]
        py = ylo[ti] + torch.div(k, nxi, rounding_mode="floor")
        px = xlo[ti] + k - (py - ylo[ti]) * nxi
        xs = (px - int(ox)).to(dt)
        ys = (py - int(oy)).to(dt)
        c = table[ti]  # (P,17)
        E = c[:, 0:3] * xs[:, None] + c[:, 3:6] * ys[:, None] + c[:, 6:9]
        ins = ((E > 0) | ((E == 0) & (c[:, 9:12] > 0))).all(1)
        hit = ins.nonzero().squeeze(1)
        if hit.numel() == 0:
            continue
        c = c[hit]
        xs, ys = xs[hit], ys[hit]
        iz = (c[:, 12] * xs + c[:, 13] * ys + c[:, 14])
        iz = torch.minimum(torch.maximum(iz, c[:, 15]), c[:, 16])
        z32 = (1.0 / iz).to(torch.float32)
        tih = ti[hit]
        key = (z32.view(torch.int32).to(torch.int64) << 32) | tri_f[tih]
        flat = pix_base[tih] + py[hit] * ww + px[hit]
        zbuf.scatter_reduce_(0, flat, key, reduce="amin", include_self=True)

    # --- winners: exact depth (ray / face plane in camera space) and barycentric colour
    won = (zbuf != _INT64_MAX).nonzero().squeeze(1)
    if won.numel() == 0:
        return
    key = zbuf[won]
    f = key & _LOW32
    zk = (key >> 32).to(torch.int32).view(torch.float32).to(dt)
    bl = torch.div(won, wh * ww, rounding_mode="floor")
    rem = won - bl * (wh * ww)
    py = torch.div(rem, ww, rounding_mode="floor") + wy0
    px = rem - (py - wy0) * ww + wx0
    vid = fcs[f]  # (N,3)
    A = Pc[bl[:, None], vid]  # (N,3,3)
    ki = Kinv[bl]  # (N,3,3)
    q = torch.stack([px.to(dt) + offset, py.to(dt) + offset, torch.ones_like(zk)], 1)
    ray = torch.matmul(ki, q[:, :, None]).squeeze(2)
    ray = ray / ray[:, 2:3]  # z component exactly 1
    e1 = A[:, 1] - A[:, 0]
    e2 = A[:, 2] - A[:, 0]
    n = torch.linalg.cross(e1, e2)
    num = (n * A[:, 0]).sum(1)
    den = (n * ray).sum(1)
    good = den.abs() > 1e-12 * n.norm(dim=1) * ray.norm(dim=1)
    z = torch.where(good, num / torch.where(good, den, torch.ones_like(den)), zk)
    zmin = A[:, :, 2].amin(1).clamp_min(near)
    zmax = A[:, :, 2].amax(1)
    z = torch.minimum(torch.maximum(z, zmin), zmax)
    out_idx = (bl + b_base) * (H * W) + py * W + px
    depth_out[out_idx] = z
    if face_out is not None:
        face_out[out_idx] = f
    if rgb_out is not None:
        Pp = ray * z[:, None]
        d00 = (e1 * e1).sum(1)
        d01 = (e1 * e2).sum(1)
        d11 = (e2 * e2).sum(1)
        v2 = Pp - A[:, 0]
        d20 = (v2 * e1).sum(1)
        d21 = (v2 * e2).sum(1)
        den2 = d00 * d11 - d01 * d01
        den2 = torch.where(den2 != 0, den2, torch.ones_like(den2))
        w1 = (d11 * d20 - d01 * d21) / den2
        w2 = (d00 * d21 - d01 * d20) / den2
        w = torch.stack([1 - w1 - w2, w1, w2], 1).clamp(0, 1)
        w = w / w.sum(1, keepdim=True).clamp_min(1e-12)
        if colors is not None:
            col = (colors[vid] * w[:, :, None]).sum(1)
        else:
            tc = (uv[vid] * w[:, :, None]).sum(1)  # (N,2)
            col = _sample_texture(tex, tc)
        rgb_out[out_idx] = col.clamp(0, 1)


def _sample_texture(tex: torch.Tensor, tc: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup, OpenGL convention. tex (Ht,Wt,3) float in [0,1]; tc (N,2) uv -> (N,3)."""
    Ht, Wt = tex.shape[0], tex.shape[1]
    tx = tc[:, 0] * Wt - 0.5
    ty = (1.0 - tc[:, 1]) * Ht - 0.5
    x0 = torch.floor(tx)
    y0 = torch.floor(ty)
    ax = (tx - x0)[:, None]
    ay = (ty - y0)[:, None]
    x0 = x0.to(torch.int64)
    y0 = y0.to(torch.int64)
    x1 = (x0 + 1).clamp(0, Wt - 1)
    y1 = (y0 + 1).clamp(0, Ht - 1)
    x0 = x0.clamp(0, Wt - 1)
    y0 = y0.clamp(0, Ht - 1)
    return ((tex[y0, x0] * (1 - ax) + tex[y0, x1] * ax) * (1 - ay)
            + (tex[y1, x0] * (1 - ax) + tex[y1, x1] * ax) * ay)
