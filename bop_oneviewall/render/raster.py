"""The rasteriser core of :mod:`bop_oneviewall.render`: one chunk of poses of one mesh into flat
output buffers, in steps (no Python loop over faces or pixels):

1. :func:`_project` -- camera coordinates (mm) and sample-space projection of the vertices;
2. :func:`_sample_window` -- the inclusive sample-space window (per pose with a bbox);
3. :func:`_front_triangles` -- culling (outside the window, degenerate, behind the near plane);
4. :func:`_clip_crossing` -- triangles crossing the near plane clipped against it;
5. :func:`_zbuffer_layout` -- one z-buffer window per pose, the union of its triangles' ranges;
6. :func:`_triangle_table` -- per-triangle edge functions, 1/z plane and tie flags;
7. :func:`_rasterise` -- the (face, sample) candidates z-tested into the z-buffer in three passes;
8. :func:`_resolve` -- exact depth and barycentric colour of every winning pixel.

See the package docstring for the conventions (pixel offset, near plane, tie rule, colour).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .primitives import (
    TILE,
    TILE_MIN,
    clip_near,
    cull,
    enumerate_candidates,
    max3,
    min3,
    nonzero_1d,
    rot_index,
    sample_texture,
    take,
)

_INT64_MAX = torch.iinfo(torch.int64).max
_LOW32 = 0xFFFFFFFF


@dataclass
class _Tris:
    """The triangles of a chunk kept for rasterisation, (3,T) per-vertex rows (row i = vertex i) so
    each step is one op on contiguous memory: sample-space X3, Y3, inverse depth IZ3; the integral
    candidate ranges xlo..xhi, ylo..yhi (T,); twice the signed area area2 (T,); pose tb (T,) (None
    for a single pose) and face tf (T,) of each."""

    X3: torch.Tensor
    Y3: torch.Tensor
    IZ3: torch.Tensor
    xlo: torch.Tensor
    xhi: torch.Tensor
    ylo: torch.Tensor
    yhi: torch.Tensor
    area2: torch.Tensor
    tb: Optional[torch.Tensor]
    tf: torch.Tensor


@dataclass
class _Layout:
    """Where the z-buffer keeps each pose's window (the union of its triangles' pixel ranges), the
    windows one after the other: flat index = pix_base + py * stride + px (per triangle with
    several poses). Single pose: window origin (wx0, wy0), width ww; several: per-pose origin
    (bx0, by0), width bww and [bstart, bend) in the buffer."""

    zsize: int
    stride: object
    pix_base: object
    wx0: int = 0
    wy0: int = 0
    ww: int = 0
    bx0: Optional[torch.Tensor] = None
    by0: Optional[torch.Tensor] = None
    bww: Optional[torch.Tensor] = None
    bstart: Optional[torch.Tensor] = None
    bend: Optional[torch.Tensor] = None


def render_chunk(
    mesh,
    Kl,
    Kinvl,
    R,
    t,
    win,
    b_base,
    H,
    W,
    offset,
    near,
    depth_out,
    rgb_out,
    face_out,
    max_pairs,
    subpixel_bits=None,
    planes=None,
    crop=None,
):
    """Render poses b_base .. b_base + Bc - 1 of ``mesh`` into the flat outputs (see render_mesh).

    Kl, Kinvl: (Bc,9) float64 numpy (row-major K and its inverse); R (Bc,3,3); t (Bc,3) mm;
    win: (Bc,4) int numpy half-open pixel windows or None; outputs flat (B*H*W,) / (B*H*W,3);
    subpixel_bits: None, or snap the projected vertices to the 2^-n grid of sample space (samples are at
    integers there, ox and oy are integers), as a fixed-point GPU rasteriser does.
    planes: None, or the mesh's :func:`face_planes`: the back faces :func:`_facing` proves can
    change nothing are dropped before anything else is done with them (closed oriented meshes).
    crop: None (outputs are full images), or (Wc, Hc * Wc, x0 (B,), y0 (B,)): outputs are windows of
    Hc x Wc pixels whose corner is image pixel (x0, y0) of each pose (global pose index).
    """
    ox, oy = W // 2, H // 2
    kc, cam, u, v, fidx = _project(mesh, Kl, R, t, offset, ox, oy)
    if subpixel_bits is not None:
        s = float(2 ** int(subpixel_bits))
        u, v = torch.round(u * s) / s, torch.round(v * s) / s
    nF = mesh.faces_t.shape[1]
    sel = None if planes is None else _facing(planes, cam, kc, R, t, near, subpixel_bits)
    wlo, whi, wsel = _sample_window(win, R.shape[0], nF, ox, oy, H, W, mesh.vertices_t, sel)
    tris, crossing = _front_triangles(cam, u, v, fidx, nF, R.shape[0], wlo, whi, near, sel)
    if crossing is not None:
        tris = _clip_crossing(tris, crossing, cam, fidx, nF, kc, wlo, whi, wsel, near)
    if tris.tf.numel() == 0:
        return
    nx = (tris.xhi - tris.xlo).to(torch.int64) + 1
    ny = (tris.yhi - tris.ylo).to(torch.int64) + 1
    pxlo = tris.xlo.to(torch.int64) + ox
    pylo = tris.ylo.to(torch.int64) + oy
    lay = _zbuffer_layout(tris, pxlo, pylo, nx, ny, ox, oy, R.shape[0])
    Tf = _triangle_table(tris)
    zbuf = _rasterise(Tf, tris, lay, pxlo, pylo, nx, ny, ox, oy, max_pairs)
    _resolve(
        mesh, zbuf, lay, tris.tb is None, cam, Kinvl, b_base, H, W, offset, near, depth_out, rgb_out, face_out, crop
    )


def _project(mesh, Kl, R, t, offset, ox, oy):
    """Camera coordinates (mm) and projection to sample space (pixel (px, py) samples (px - ox, py - oy)
    exactly), with the same elementwise operations for any number of poses, so that a pose renders
    bit-identically alone or in a batch. Returns kc (Bc,5) float64 numpy (fx, s, cx, fy, cy in sample
    space), cam = (xv, yv, zv, izv) flat per (pose, vertex), u, v flat and fidx (3, Bc*F) vertex rows."""
    vT, fcsT = mesh.vertices_t, mesh.faces_t
    dev, dt = vT.device, vT.dtype
    Bc = R.shape[0]
    nV, nF = vT.shape[1], fcsT.shape[1]
    kc = np.stack([Kl[:, 0], Kl[:, 1], Kl[:, 2] - (offset + ox), Kl[:, 4], Kl[:, 5] - (offset + oy)], 1)  # float64
    vx, vy, vz = vT[0], vT[1], vT[2]
    if Bc == 1:
        r = [float(c) for c in R.reshape(9).tolist()] if R.device.type == "cpu" else R.reshape(9)
        tv = [float(c) for c in t.reshape(3).tolist()] if t.device.type == "cpu" else t.reshape(3)
        xv = r[0] * vx + r[1] * vy + r[2] * vz + tv[0]
        yv = r[3] * vx + r[4] * vy + r[5] * vz + tv[1]
        zv = r[6] * vx + r[7] * vy + r[8] * vz + tv[2]
        fx, sk, cx, fy, cy = (float(c) for c in kc[0])
        izv = torch.reciprocal(zv)
        u = (fx * xv + sk * yv) * izv + cx
        v = (fy * yv) * izv + cy
        return kc, (xv, yv, zv, izv), u, v, fcsT  # (3,N) flat vertex rows
    r = R.reshape(Bc, 9, 1)
    tv = t.reshape(Bc, 3, 1)
    xv = r[:, 0] * vx + r[:, 1] * vy + r[:, 2] * vz + tv[:, 0]  # (Bc,V)
    yv = r[:, 3] * vx + r[:, 4] * vy + r[:, 5] * vz + tv[:, 1]
    zv = r[:, 6] * vx + r[:, 7] * vy + r[:, 8] * vz + tv[:, 2]
    kt = torch.as_tensor(kc, dtype=dt, device=dev)[:, :, None]  # (Bc,5,1)
    izv = torch.reciprocal(zv)
    u = ((kt[:, 0] * xv + kt[:, 1] * yv) * izv + kt[:, 2]).reshape(-1)
    v = ((kt[:, 3] * yv) * izv + kt[:, 4]).reshape(-1)
    cam = (xv.reshape(-1), yv.reshape(-1), zv.reshape(-1), izv.reshape(-1))
    fidx = (fcsT[:, None, :] + (torch.arange(Bc, device=dev) * nV)[None, :, None]).reshape(3, Bc * nF)
    return kc, cam, u, v, fidx


def face_planes(vertices_t: torch.Tensor, faces_t: torch.Tensor, sign):
    """Per-face data for back-face culling (see :func:`_facing`), float64 (8, F): rows n = sign
    (v1 - v0) x (v2 - v0) and d = n . v0; L = |v1 - v0| + |v2 - v0| (mm), 1 and the rounding bounds
    of n . c - d. ``sign`` (scalar or (F,)) is +1 for the faces that wind counter-clockwise seen from
    outside."""
    v = vertices_t.to(torch.float64)
    p0, p1, p2 = (take(v, 1, faces_t[i]).t() for i in range(3))  # (F,3)
    sign = torch.as_tensor(sign, dtype=torch.float64, device=v.device).reshape(-1, 1)
    e1, e2 = p1 - p0, p2 - p0
    n = torch.linalg.cross(e1, e2) * sign
    d = (n * p0).sum(1)
    nn = torch.linalg.norm(n, dim=1)
    L = torch.linalg.norm(e1, dim=1) + torch.linalg.norm(e2, dim=1)
    # rows: n (3), d, then L, 1, and the rounding bounds of s = n . c - d (1e-9 |n| |c| + 1e-9 |n| |v0|)
    B = torch.stack([L, torch.ones_like(L), 1e-9 * nn, 1e-9 * nn * torch.linalg.norm(p0, dim=1)])
    return torch.cat([n.t(), d[None], B]).contiguous()


def _facing(planes, cam, kc, R, t, near: float, subpixel_bits) -> torch.Tensor:
    """Flat indices b * F + f of the faces of the chunk's poses to rasterise: all but the back faces
    whose projected (and snapped) triangle is certainly back-facing too.

    A face is dropped when s = n . (c - v0) < 0 (c = -R^T t, the camera centre in the model frame) by
    more than rounding and its projected doubly signed area, |fx fy| |s| / (z0 z1 z2) >= |fx fy| |s| /
    z_max^3, exceeds what snapping each vertex by up to h = 2^-(bits+1) px can change,
    2 sqrt(2) h (|e1| + |e2|) + 8 h^2 with |e_i| <= |K| (1 + w) |E_i| / z_min px (w = max |x, y| / z
    over the vertices): the sample-space triangle is then back-facing with the same orientation.
    For a closed oriented mesh the back-facing triangles cover no sample that the front-facing ones
    do not cover (the projection of a closed surface has degree 0, and the tie rule is a consistent
    perturbation of the sample), and along a ray the nearest surface of a closed solid is a front
    face. Poses with a vertex at z <= near keep every face (clipped triangles)."""
    Bc = R.shape[0]
    R64, t64 = R.to(torch.float64), t.to(torch.float64)
    c = -(R64.transpose(1, 2) @ t64[:, :, None])[:, :, 0]  # (Bc,3) camera centres, model frame
    xv, yv, zv = (q.reshape(Bc, -1).to(torch.float64) for q in cam[:3])
    zmin, zmax = zv.amin(1), zv.amax(1)
    w = (torch.sqrt(xv * xv + yv * yv) / zv.clamp_min(1e-300)).amax(1)
    kct = torch.as_tensor(kc, dtype=torch.float64, device=planes.device)
    fxfy = (kct[:, 0] * kct[:, 3]).abs()
    knorm = torch.sqrt(kct[:, 0] ** 2 + kct[:, 1] ** 2 + kct[:, 3] ** 2)
    h = (0.5 ** (int(subpixel_bits) + 1) if subpixel_bits is not None else 0.0) + 1e-9
    a = fxfy / zmax**3  # doubly signed area per unit of -s
    b = 2.0 * np.sqrt(2.0) * h * knorm * (1.0 + w) / zmin  # snapping bound per mm of L
    # back face iff s + rounding + (b L + 8 h^2) / a < 0 (a sum of the two bounds: conservative)
    one = torch.ones_like(a)
    lhs = torch.cat(
        [c, -one[:, None], torch.stack([b / a, 8.0 * h * h * 1.01 / a, torch.linalg.norm(c, dim=1), one], 1)], 1
    )
    back = (lhs @ planes < 0) & (zmin > near)[:, None]
    return nonzero_1d((~back).reshape(-1)).to(planes.device)


def _sample_window(win, Bc, nF, ox, oy, H, W, like, sel=None):
    """The inclusive sample-space window: (lo (x, y), hi (x, y), wsel) with floats, or per face
    instance (T,) tensors when there is a per-pose bbox (the instances ``sel`` only, flat b * F + f,
    when given); wsel(b) gives the window of pose indices b (None unless several poses have windows)."""
    dev, dt = like.device, like.dtype
    if win is None:
        return (float(-ox), float(-oy)), (float(W - 1 - ox), float(H - 1 - oy)), None
    wt = torch.as_tensor(win, dtype=dt, device=dev)
    wt = torch.stack([wt[:, 0] - ox, wt[:, 1] - oy, wt[:, 2] - 1 - ox, wt[:, 3] - 1 - oy], 0)  # (4,Bc)
    if Bc == 1:
        return (float(wt[0, 0]), float(wt[1, 0])), (float(wt[2, 0]), float(wt[3, 0])), None

    def wsel(b):  # window of pose index tensor b
        w = take(wt, 1, b)
        return (w[0], w[1]), (w[2], w[3])

    if sel is None:
        wlo, whi = wsel(torch.arange(Bc, device=dev).repeat_interleave(nF))
    else:
        wlo, whi = wsel(torch.div(sel, nF, rounding_mode="floor"))
    return wlo, whi, wsel


def _front_triangles(cam, u, v, fidx, nF, Bc, wlo, whi, near, sel=None):
    """The triangles entirely in front of the near plane that can cover a sample of the window
    (:class:`_Tris`), and the flat (pose, face) indices of those crossing the plane (None when
    every vertex is in front); only among the flat (pose, face) indices ``sel`` when given."""
    xv, yv, zv, izv = cam
    if sel is not None:
        fidx = take(fidx, 1, sel)
    N = fidx.shape[1]
    all_front = bool(zv.min() > near)
    fflat = fidx.reshape(-1)
    X3 = take(u, 0, fflat).view(3, N)
    Y3 = take(v, 0, fflat).view(3, N)
    xlo, xhi, ylo, yhi, area2, keep = cull(X3, Y3, wlo, whi)
    crossing = None
    if not all_front:
        Z3 = take(zv, 0, fflat).view(3, N)
        zmin, zmax = Z3.amin(0), Z3.amax(0)
        full = zmin > near
        keep = keep & full
        crossing = nonzero_1d((~full) & (zmax > near))
        if sel is not None:
            crossing = take(sel, 0, crossing)
    kidx = nonzero_1d(keep)  # flat b * F + f (positions in sel when given)
    vk = take(fidx, 1, kidx)  # (3,T) vertex rows of the kept triangles
    X3 = take(X3, 1, kidx)
    Y3 = take(Y3, 1, kidx)
    IZ3 = take(izv, 0, vk.reshape(-1)).view(vk.shape)
    xlo, xhi, ylo, yhi, area2 = (take(a, 0, kidx) for a in (xlo, xhi, ylo, yhi, area2))
    if sel is not None:
        kidx = take(sel, 0, kidx)
    if Bc == 1:
        tb, tf = None, kidx
    else:
        tb = torch.div(kidx, nF, rounding_mode="floor")
        tf = kidx - tb * nF
    return _Tris(X3, Y3, IZ3, xlo, xhi, ylo, yhi, area2, tb, tf), crossing


def _clip_crossing(tris: _Tris, cidx, cam, fidx, nF, kc, wlo, whi, wsel, near) -> _Tris:
    """Append the near-plane clippings of the crossing triangles ``cidx`` (flat (pose, face)) to
    ``tris``, projected with the same formula as the vertices (shared edges stay exact)."""
    if not cidx.numel():
        return tris
    xv, yv, zv, _ = cam
    dev, dt = xv.device, xv.dtype
    cv = take(fidx, 1, cidx)  # (3,M)
    n_in = (take(zv, 0, cv.reshape(-1)).view(cv.shape) > near).sum(0)
    Pk = [torch.stack([take(xv, 0, r), take(yv, 0, r), take(zv, 0, r)], 1) for r in cv]
    A, Bv, C, src = clip_near(*Pk, n_in, near)
    cidx = take(cidx, 0, src)
    cb = torch.div(cidx, nF, rounding_mode="floor")
    cf = cidx - cb * nF
    kq = take(torch.as_tensor(kc, dtype=dt, device=dev), 0, cb)
    cX, cY, cIZ = [], [], []
    for Q in (A, Bv, C):
        iz = torch.reciprocal(Q[:, 2])
        cX.append((kq[:, 0] * Q[:, 0] + kq[:, 1] * Q[:, 1]) * iz + kq[:, 2])
        cY.append((kq[:, 3] * Q[:, 1]) * iz + kq[:, 4])
        cIZ.append(iz)
    cX, cY, cIZ = torch.stack(cX), torch.stack(cY), torch.stack(cIZ)
    clo, chi = (wlo, whi) if wsel is None else wsel(cb)
    c_xlo, c_xhi, c_ylo, c_yhi, c_area2, ckeep = cull(cX, cY, clo, chi)
    ck = nonzero_1d(ckeep & torch.isfinite(c_area2))
    xlo, xhi, ylo, yhi, area2 = (
        torch.cat([a, take(b, 0, ck)])
        for a, b in zip((tris.xlo, tris.xhi, tris.ylo, tris.yhi, tris.area2), (c_xlo, c_xhi, c_ylo, c_yhi, c_area2))
    )
    return _Tris(
        X3=torch.cat([tris.X3, take(cX, 1, ck)], 1),
        Y3=torch.cat([tris.Y3, take(cY, 1, ck)], 1),
        IZ3=torch.cat([tris.IZ3, take(cIZ, 1, ck)], 1),
        xlo=xlo,
        xhi=xhi,
        ylo=ylo,
        yhi=yhi,
        area2=area2,
        tb=torch.cat([tris.tb if tris.tb is not None else torch.zeros_like(tris.tf), take(cb, 0, ck)]),
        tf=torch.cat([tris.tf, take(cf, 0, ck)]),
    )


def _zbuffer_layout(tris: _Tris, pxlo, pylo, nx, ny, ox, oy, Bc) -> _Layout:
    """Integer pixel ranges -> the z-buffer layout (see :class:`_Layout`)."""
    if tris.tb is None:
        ext = torch.stack([tris.xlo.min(), tris.ylo.min(), tris.xhi.max(), tris.yhi.max()]).tolist()
        wx0, wy0 = int(ext[0]) + ox, int(ext[1]) + oy
        ww, wh = int(ext[2]) + ox + 1 - wx0, int(ext[3]) + oy + 1 - wy0
        return _Layout(zsize=wh * ww, stride=ww, pix_base=-(wy0 * ww) - wx0, wx0=wx0, wy0=wy0, ww=ww)
    tb = tris.tb
    big = torch.full((Bc,), 1 << 40, dtype=torch.int64, device=pxlo.device)
    bx0 = big.scatter_reduce(0, tb, pxlo, reduce="amin")
    by0 = big.scatter_reduce(0, tb, pylo, reduce="amin")
    bx1 = (-big).scatter_reduce(0, tb, pxlo + nx, reduce="amax")
    by1 = (-big).scatter_reduce(0, tb, pylo + ny, reduce="amax")
    bww = (bx1 - bx0).clamp_min(0)
    bsize = bww * (by1 - by0).clamp_min(0)
    bend = bsize.cumsum(0)
    bstart = bend - bsize
    return _Layout(
        zsize=int(bend[-1]),
        stride=take(bww, 0, tb),
        pix_base=take(bstart - by0 * bww - bx0, 0, tb),
        bx0=bx0,
        by0=by0,
        bww=bww,
        bstart=bstart,
        bend=bend,
    )


def _triangle_table(tris: _Tris) -> torch.Tensor:
    """Per-triangle table Tf (17,T): rows 0-8 edge functions E_i = a_i x + b_i y + c_i of the edge
    opposite vertex i (from vertex i+1 to i+2), sign-normalised so that the interior is E > 0;
    rows 9-13 the 1/z plane (1/z is affine in screen space) and its clamp range; rows 14-16 the tie
    flags. The coefficients of an edge shared by two triangles are exact negatives of each other
    (IEEE), so with the tie rule every sample on it goes to exactly one side."""
    X3, Y3, IZ3, area2 = tris.X3, tris.Y3, tris.IZ3, tris.area2
    dev, dt = X3.device, X3.dtype
    i1, i2 = rot_index(dev)
    Xa, Xb = take(X3, 0, i1), take(X3, 0, i2)
    Ya, Yb = take(Y3, 0, i1), take(Y3, 0, i2)
    Tf = torch.empty(17, X3.shape[1], dtype=dt, device=dev)
    ea, eb, ec = Tf[0:3], Tf[3:6], Tf[6:9]
    torch.sub(Ya, Yb, out=ea)
    torch.sub(Xb, Xa, out=eb)
    torch.sub(Xa * Yb, Xb * Ya, out=ec)
    inv_a2 = torch.reciprocal(area2)
    # iz(x, y) = sum_i E_i(x, y) iz_i / area2 (signed coefficients, before the normalisation)
    torch.mul((ea * IZ3).sum(0), inv_a2, out=Tf[9])
    torch.mul((eb * IZ3).sum(0), inv_a2, out=Tf[10])
    torch.mul((ec * IZ3).sum(0), inv_a2, out=Tf[11])
    torch.amin(IZ3, 0, out=Tf[12])
    torch.amax(IZ3, 0, out=Tf[13])
    Tf[0:9].mul_(torch.sign(area2))
    # tie rule for E == 0: take the sample iff moving it by (eps, eps^2) puts it inside, i.e. iff
    # a > 0 or (a == 0 and b > 0)  <=>  2 sign(a) + sign(b) > 0. The sample is inside iff for every
    # edge sign(E) + tie >= 1.
    Tf[14:17] = (2 * torch.sign(ea) + torch.sign(eb)) > 0
    return Tf


def _ztest(zbuf, c, fid, xs, ys, flat) -> None:
    """z-test samples at sample-space coordinates (xs, ys) with z-buffer indices ``flat`` against
    the triangle table ``c`` (17, *S) whose rows broadcast against the samples' shape S; the
    64-bit key float32 bits of z << 32 | face id goes into ``zbuf`` with amin (nearest wins, ties
    to the lower face id)."""
    E = c[0:3] * xs + c[3:6] * ys + c[6:9]
    m = (torch.sign(E) + c[14:17]).amin(0)
    iz = torch.clamp(c[9] * xs + c[10] * ys + c[11], c[12], c[13])
    z32 = torch.reciprocal(iz).to(torch.float32)
    key = (z32.view(torch.int32).to(torch.int64) << 32) | fid
    key = torch.maximum(key, (m < 0.5).to(torch.int64) * _INT64_MAX)
    zbuf.scatter_reduce_(0, flat.reshape(-1), key.reshape(-1), reduce="amin", include_self=True)


def _flat_index(lay: _Layout, single: bool, g, px, py, tile: bool = False):
    """z-buffer indices of pixels (px, py) of triangles ``g`` (per-triangle stride/base with several poses)."""
    if single:
        return py * lay.stride + px + lay.pix_base
    stride, base = take(lay.stride, 0, g), take(lay.pix_base, 0, g)
    if tile:
        stride, base = stride[:, None], base[:, None]
    return py * stride + px + base


def _rasterise(Tf, tris: _Tris, lay: _Layout, pxlo, pylo, nx, ny, ox, oy, max_pairs) -> torch.Tensor:
    """The z-buffer (lay.zsize,) int64 keys after testing every candidate (face, sample): pass 1 the
    first candidate of every triangle elementwise (most faces have only one), pass 2 the other
    candidates of small triangles one by one, pass 3 big triangles in TILE x TILE tiles."""
    tf, single = tris.tf, tris.tb is None
    dev, dt = Tf.device, Tf.dtype
    zbuf = torch.full((lay.zsize,), _INT64_MAX, dtype=torch.int64, device=dev)
    _ztest(zbuf, Tf, tf, tris.xlo, tris.ylo, pylo * lay.stride + pxlo + lay.pix_base)
    count = nx * ny
    if not bool((count > 1).any()):
        return zbuf
    # pass 2: the other candidates of small triangles (2 .. TILE_MIN - 1 samples), one by one
    small = nonzero_1d((count > 1) & (count < TILE_MIN))
    if small.numel():
        rest = take(count, 0, small) - 1
        for ti, k in enumerate_candidates(rest, max_pairs):
            g = take(small, 0, ti)
            k = k + 1  # candidates 1 .. count-1 (0 was pass 1)
            nxi = take(nx, 0, g)
            dy = torch.div(k, nxi, rounding_mode="floor")
            py = take(pylo, 0, g) + dy
            px = take(pxlo, 0, g) + (k - dy * nxi)
            _ztest(
                zbuf,
                take(Tf, 1, g),
                take(tf, 0, g),
                (px - ox).to(dt),
                (py - oy).to(dt),
                _flat_index(lay, single, g, px, py),
            )
    # pass 3: big triangles in tiles of TILE x TILE samples: the table row is gathered once per
    # tile and broadcast over its samples (samples past the triangle's box are clamped onto its
    # last row/column: duplicates of real candidates, harmless for the min)
    big = nonzero_1d(count >= TILE_MIN)
    if big.numel():
        bnx, bny = take(nx, 0, big), take(ny, 0, big)
        tx = torch.div(bnx + (TILE - 1), TILE, rounding_mode="floor")
        ty = torch.div(bny + (TILE - 1), TILE, rounding_mode="floor")
        Tbig = take(Tf, 1, big).t().contiguous()  # (nb,17): one row gather per tile
        dxy = torch.arange(TILE, device=dev)
        ddx = dxy.repeat(TILE)[None]  # (1, TILE*TILE)
        ddy = dxy.repeat_interleave(TILE)[None]
        for ti, k in enumerate_candidates(tx * ty, max(1, max_pairs // (TILE * TILE))):
            g = take(big, 0, ti)
            txi = take(tx, 0, ti)
            ky = torch.div(k, txi, rounding_mode="floor")
            x0 = take(pxlo, 0, g)
            y0 = take(pylo, 0, g)
            x_last = (x0 + take(bnx, 0, ti) - 1)[:, None]
            px = torch.minimum((x0 + (k - ky * txi) * TILE)[:, None] + ddx, x_last)
            py = torch.minimum((y0 + ky * TILE)[:, None] + ddy, (y0 + take(bny, 0, ti) - 1)[:, None])
            _ztest(
                zbuf,
                take(Tbig, 0, ti).t()[:, :, None],
                take(tf, 0, g)[:, None],
                (px - ox).to(dt),
                (py - oy).to(dt),
                _flat_index(lay, single, g, px, py, tile=True),
            )
    return zbuf


def _resolve(
    mesh,
    zbuf,
    lay: _Layout,
    single: bool,
    cam,
    Kinvl,
    b_base,
    H,
    W,
    offset,
    near,
    depth_out,
    rgb_out,
    face_out,
    crop=None,
) -> None:
    """Winners: exact depth (pixel ray / face plane in camera space) and barycentric colour, written
    into the flat outputs."""
    won = nonzero_1d(zbuf != _INT64_MAX)
    if won.numel() == 0:
        return
    xv, yv, zv, _ = cam
    dev, dt = xv.device, xv.dtype
    fcsT, nV = mesh.faces_t, mesh.vertices_t.shape[1]
    key = take(zbuf, 0, won)
    f = key & _LOW32
    zk = (key >> 32).to(torch.int32).view(torch.float32).to(dt)
    if single:
        bl = None
        ry = torch.div(won, lay.ww, rounding_mode="floor")
        px = won - ry * lay.ww + lay.wx0
        py = ry + lay.wy0
    else:
        bl = torch.searchsorted(lay.bend, won, right=True)
        sw = take(lay.bww, 0, bl)
        rem = won - take(lay.bstart, 0, bl)
        ry = torch.div(rem, sw, rounding_mode="floor")
        px = rem - ry * sw + take(lay.bx0, 0, bl)
        py = ry + take(lay.by0, 0, bl)
    vid = [take(fcsT[i], 0, f) for i in range(3)]  # (N,) vertex ids
    rows = vid if bl is None else [r + bl * nV for r in vid]
    ax, ay, az = ([take(a, 0, r) for r in rows] for a in (xv, yv, zv))  # camera, mm
    qx = px.to(dt) + offset
    qy = py.to(dt) + offset
    if bl is None:
        i0, i1, i2, _, i4, i5 = (float(c) for c in Kinvl[0, :6])
        rx = i0 * qx + i1 * qy + i2
        rY = i4 * qy + i5
    else:
        ki = take(torch.as_tensor(Kinvl, dtype=dt, device=dev), 0, bl)
        rx = ki[:, 0] * qx + ki[:, 1] * qy + ki[:, 2]
        rY = ki[:, 4] * qy + ki[:, 5]
    e1 = [ax[1] - ax[0], ay[1] - ay[0], az[1] - az[0]]
    e2 = [ax[2] - ax[0], ay[2] - ay[0], az[2] - az[0]]
    n0 = e1[1] * e2[2] - e1[2] * e2[1]
    n1 = e1[2] * e2[0] - e1[0] * e2[2]
    n2 = e1[0] * e2[1] - e1[1] * e2[0]
    num = n0 * ax[0] + n1 * ay[0] + n2 * az[0]
    den = n0 * rx + n1 * rY + n2
    # den == 0 (a ray parallel to a face that covers the sample) can only come from rounding on a
    # degenerate face: nan/inf there is replaced by the z-buffer's value
    z = num / den
    z = torch.clamp(torch.where(torch.isfinite(z), z, zk), min3(*az).clamp_min(near), max3(*az))
    if crop is None:
        out_idx = py * W + px + (b_base * (H * W) if bl is None else (bl + b_base) * (H * W))
    elif bl is None:
        Wc, HWc, x0, y0 = crop
        out_idx = (py - int(y0[b_base])) * Wc + (px - int(x0[b_base])) + b_base * HWc
    else:
        Wc, HWc, x0, y0 = crop
        bg = bl + b_base
        out_idx = (py - take(y0, 0, bg)) * Wc + (px - take(x0, 0, bg)) + bg * HWc
    depth_out.index_copy_(0, out_idx, z)
    if face_out is not None:
        face_out.index_copy_(0, out_idx, f)
    if rgb_out is not None:
        rgb_out.index_copy_(0, out_idx, _colour(mesh, vid, (ax, ay, az), e1, e2, rx, rY, z))


def _colour(mesh, vid, a, e1, e2, rx, rY, z) -> torch.Tensor:
    """(N,3) colour in [0,1] of the winning samples: barycentric weights of the camera-space point
    (rx z, rY z, z) in its face (vertices a, edges e1, e2), then vertex colours or the texture."""
    ax, ay, az = a
    v2 = [rx * z - ax[0], rY * z - ay[0], z - az[0]]
    d00 = e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]
    d01 = e1[0] * e2[0] + e1[1] * e2[1] + e1[2] * e2[2]
    d11 = e2[0] * e2[0] + e2[1] * e2[1] + e2[2] * e2[2]
    d20 = v2[0] * e1[0] + v2[1] * e1[1] + v2[2] * e1[2]
    d21 = v2[0] * e2[0] + v2[1] * e2[1] + v2[2] * e2[2]
    den2 = d00 * d11 - d01 * d01
    den2 = torch.where(den2 != 0, den2, 1.0)
    w1 = (d11 * d20 - d01 * d21) / den2
    w2 = (d00 * d21 - d01 * d20) / den2
    w = torch.stack([1 - w1 - w2, w1, w2], 1).clamp(0, 1)
    w = w / w.sum(1, keepdim=True).clamp_min(1e-12)
    if mesh.colors is not None:
        col = sum(take(mesh.colors, 0, vid[i]) * w[:, i : i + 1] for i in range(3))
    else:
        tc = sum(take(mesh.uv, 0, vid[i]) * w[:, i : i + 1] for i in range(3))  # (N,2)
        col = sample_texture(mesh.texture, tc)
    return col.clamp(0, 1)
