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

__all__ = ["RenderOutput", "PreparedMesh", "prepare_mesh", "render_mesh", "render_depth", "DEFAULT_NEAR_MM"]

DEFAULT_NEAR_MM = 1.0
_INT64_MAX = torch.iinfo(torch.int64).max
_LOW32 = 0xFFFFFFFF


class RenderOutput:
    """Result of :func:`render_mesh` for B poses.

    depth: (B,H,W) z in mm (computation dtype), 0 = empty.
    mask: (B,H,W) bool, True where a face was drawn (``depth > 0``, computed on first access).
    rgb: (B,H,W,3) float in [0,1] (0 on the background) or None when no colour source was given.
    face_id: (B,H,W) int64 index of the visible face, -1 = empty; only with ``return_face_id=True``.
    """

    def __init__(self, depth: torch.Tensor, rgb: Optional[torch.Tensor] = None,
                 face_id: Optional[torch.Tensor] = None):
        self.depth = depth
        self.rgb = rgb
        self.face_id = face_id
        self._mask = None

    @property
    def mask(self) -> torch.Tensor:
        if self._mask is None:
            self._mask = self.depth > 0
        return self._mask

    def __repr__(self) -> str:
        return (f"RenderOutput(depth={tuple(self.depth.shape)}, rgb={self.rgb is not None}, "
                f"face_id={self.face_id is not None}, device={self.depth.device})")


@dataclass
class PreparedMesh:
    """A mesh converted once for repeated rendering (see :func:`prepare_mesh`).

    vertices (V,3) mm and faces_t (3,F) int64 (faces transposed, contiguous) on ``vertices.device``;
    colors (V,3) in [0,1], or uv (V,2) + texture (Ht,Wt,3) in [0,1], or neither.
    """

    vertices: torch.Tensor
    faces_t: torch.Tensor
    colors: Optional[torch.Tensor] = None
    uv: Optional[torch.Tensor] = None
    texture: Optional[torch.Tensor] = None

    @property
    def faces(self) -> torch.Tensor:
        return self.faces_t.t()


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


def _is_uint8(x) -> bool:
    return (isinstance(x, np.ndarray) and x.dtype == np.uint8) or (
        isinstance(x, torch.Tensor) and x.dtype == torch.uint8)


def prepare_mesh(vertices, faces, *, vertex_colors=None, uv=None, texture=None, device=None,
                 dtype: Optional[torch.dtype] = None) -> PreparedMesh:
    """Validate and convert a mesh once (for rendering it many times, e.g. in VSD).

    vertices (V,3) mm; faces (F,3) int; vertex_colors (V,3) in [0,1] (uint8 0..255 accepted);
    uv (V,2) + texture (Ht,Wt,3) uint8 (used when vertex_colors is None). device: default the
    device of the first tensor input, else CPU. dtype: float32 or float64 (default float64 when the
    vertices are float64, else float32). Raises BopInputError naming the bad field.
    """
    dev = torch.device(device) if device is not None else _first_device(vertices, faces)
    dt = dtype if dtype is not None else _default_dtype(vertices)
    if dt not in (torch.float32, torch.float64):
        raise BopInputError(f"render_mesh: dtype must be float32 or float64, got {dt}")
    verts = _to(vertices, dt, dev, "vertices")
    _check_shape(verts, (None, 3), "vertices")
    if not bool(torch.isfinite(verts).all()):
        raise BopInputError("render_mesh: field 'vertices' has NaN or inf")
    if isinstance(faces, (torch.Tensor, np.ndarray)) and (
            faces.dtype.is_floating_point if isinstance(faces, torch.Tensor) else faces.dtype.kind == "f"):
        raise BopInputError("render_mesh: field 'faces' must hold integers")
    fcs = _to(faces, torch.int64, dev, "faces")
    if fcs.numel() == 0:
        fcs = fcs.reshape(0, 3)
    _check_shape(fcs, (None, 3), "faces")
    nV = verts.shape[0]
    if fcs.numel() and (int(fcs.min()) < 0 or int(fcs.max()) >= nV):
        raise BopInputError(f"render_mesh: field 'faces' indexes vertices outside 0..{nV - 1}")
    colors = uvt = tex = None
    if vertex_colors is not None:
        colors = _to(vertex_colors, dt, dev, "vertex_colors")
        _check_shape(colors, (nV, 3), "vertex_colors")
        if _is_uint8(vertex_colors):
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
        if _is_uint8(texture) or float(tex.max()) > 1.0:
            tex = tex / 255.0
    return PreparedMesh(verts, fcs.t().contiguous(), colors, uvt, tex)


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------


def render_mesh(vertices, faces, K, R, t, height: int, width: int, *, vertex_colors=None, uv=None,
                texture=None, pixel_offset: float = 0.5, bbox=None, near: float = DEFAULT_NEAR_MM,
                device=None, dtype: Optional[torch.dtype] = None, return_face_id: bool = False,
                max_pairs: int = 1 << 21, max_faces_per_chunk: int = 1 << 17) -> RenderOutput:
    """Rasterise a triangle mesh under B poses (see the module docstring for all conventions).

    Args:
        vertices: (V,3) model points, mm; or a :class:`PreparedMesh` (then ``faces`` and the colour
            arguments are ignored and may be None).
        faces: (F,3) int vertex indices.
        K: (3,3) or (B,3,3) intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (OpenCV convention).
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
        max_pairs: at most about this many candidate (face, pixel) pairs are processed at once (memory).
        max_faces_per_chunk: poses are processed in groups of at most this many face instances
            (keeps the working set in cache; the outputs are the same for any value).

    Returns:
        RenderOutput(depth (B,H,W) mm, mask (B,H,W) bool, rgb (B,H,W,3) in [0,1] or None, face_id).

    Raises:
        BopInputError: on inputs of the wrong shape or type (the message names the field).
    """
    H, W = int(height), int(width)
    if H <= 0 or W <= 0:
        raise BopInputError(f"render_mesh: image size must be positive, got height={height} width={width}")
    if isinstance(vertices, PreparedMesh):
        mesh = vertices
        if device is not None and torch.device(device) != mesh.vertices.device or (
                dtype is not None and dtype != mesh.vertices.dtype):
            raise BopInputError("render_mesh: a PreparedMesh renders on its own device/dtype; prepare it "
                                "with the wanted device= and dtype=")
    else:
        dev0 = torch.device(device) if device is not None else _first_device(vertices, faces, R, t, K)
        mesh = prepare_mesh(vertices, faces, vertex_colors=vertex_colors, uv=uv, texture=texture,
                            device=dev0, dtype=dtype)
    verts, fcsT = mesh.vertices, mesh.faces_t
    dev, dt = verts.device, verts.dtype
    nF = fcsT.shape[1]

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
    Kc = Kt.reshape(B, 9).to(torch.float64).cpu().numpy()
    if (not np.isfinite(Kc).all() or (Kc[:, 0] == 0).any() or (Kc[:, 4] == 0).any()
            or (Kc[:, [3, 6, 7]] != 0).any() or (Kc[:, 8] != 1).any()):
        raise BopInputError("render_mesh: field 'K' must be a finite pinhole matrix [[fx, s, cx], [0, fy, cy], "
                            "[0, 0, 1]] with non-zero fx, fy")
    if not bool(torch.isfinite(Rt).all()) or not bool(torch.isfinite(tt).all()):
        raise BopInputError("render_mesh: fields 'R' and 't' must be finite")

    # window per pose (half-open), intersected with the image
    win = None
    if bbox is not None:
        bb = _to(bbox, torch.float64, dev, "bbox")
        if bb.dim() == 1:
            _check_shape(bb, (4,), "bbox")
            bb = bb[None].expand(B, 4)
        _check_shape(bb, (B, 4), "bbox")
        bb = bb.round().to(torch.int64)
        win = torch.stack([bb[:, 0].clamp(0, W), bb[:, 1].clamp(0, H), bb[:, 2].clamp(0, W),
                           bb[:, 3].clamp(0, H)], 1)

    depth = torch.zeros(B * H * W, dtype=dt, device=dev)
    face_out = torch.full((B * H * W,), -1, dtype=torch.int64, device=dev) if return_face_id else None
    want_rgb = mesh.colors is not None or mesh.texture is not None
    rgb = torch.zeros(B * H * W, 3, dtype=dt, device=dev) if want_rgb else None

    if nF > 0 and B > 0:
        Kinv = torch.linalg.inv(Kt)
        bc = max(1, min(B, int(max_faces_per_chunk) // nF))
        for b0 in range(0, B, bc):
            b1 = min(B, b0 + bc)
            _render_chunk(verts, fcsT, Kt[b0:b1], Kinv[b0:b1], Rt[b0:b1], tt[b0:b1],
                          None if win is None else win[b0:b1], b0, H, W, float(pixel_offset), float(near),
                          mesh.colors, mesh.uv, mesh.texture, depth, rgb, face_out, int(max_pairs))

    return RenderOutput(
        depth=depth.view(B, H, W),
        rgb=rgb.view(B, H, W, 3) if rgb is not None else None,
        face_id=face_out.view(B, H, W) if face_out is not None else None,
    )


def render_depth(vertices, faces, K, R, t, height: int, width: int, **kwargs) -> torch.Tensor:
    """Depth only: (B,H,W) z in mm (0 = empty). Same arguments as :func:`render_mesh` (colour ignored).
    ``vertices`` may be a :class:`PreparedMesh` (faces None) to avoid re-converting the mesh per call."""
    for k in ("vertex_colors", "uv", "texture"):
        kwargs.pop(k, None)
    if isinstance(vertices, PreparedMesh) and (vertices.colors is not None or vertices.texture is not None):
        vertices = PreparedMesh(vertices.vertices, vertices.faces_t)
    return render_mesh(vertices, faces, K, R, t, height, width, **kwargs).depth


# ---------------------------------------------------------------------------------------------
# core
# ---------------------------------------------------------------------------------------------


def _min3(a, b, c):
    return torch.minimum(torch.minimum(a, b), c)


def _max3(a, b, c):
    return torch.maximum(torch.maximum(a, b), c)


def _clip_near(P0, P1, P2, n_in, near: float):
    """Clip triangles crossing the plane z = near (mm) against it.

    P0, P1, P2: (M,3) camera-space vertices of triangles with 1 or 2 vertices in front (z > near);
    n_in: (M,) number of vertices in front. Returns the clipped triangles as three (T,3) vertex
    tensors (all z >= near) and src (T,) the index of the input triangle each comes from.
    """
    M = P0.shape[0]
    dev = P0.device
    tri = torch.stack([P0, P1, P2], 1)  # (M,3,3)
    inside = tri[:, :, 2] > near
    one = n_in == 1
    # rotate the vertex order to (in, out, out) for one-in and (in, in, out) for two-in triangles
    k_in = inside.to(torch.int64).argmax(-1)
    k_out = (~inside).to(torch.int64).argmax(-1)
    start = torch.where(one, k_in, (k_out + 1) % 3)
    perm = (start[:, None] + torch.arange(3, device=dev)[None]) % 3
    P = torch.gather(tri, 1, perm[..., None].expand(M, 3, 3))
    Q0, Q1, Q2 = P[:, 0], P[:, 1], P[:, 2]

    def cut(Pi, Po):  # point of segment Pi (z > near) -> Po (z <= near) at z = near
        s = (near - Pi[:, 2:3]) / (Po[:, 2:3] - Pi[:, 2:3])
        X = Pi + (Po - Pi) * s
        X[:, 2] = near
        return X

    I01, I02, I12 = cut(Q0, Q1), cut(Q0, Q2), cut(Q1, Q2)
    i_one = one.nonzero().squeeze(1)
    i_two = (~one).nonzero().squeeze(1)
    # one-in: (Q0, I01, I02); two-in: (Q0, Q1, I12) and (Q0, I12, I02)
    A = torch.cat([Q0[i_one], Q0[i_two], Q0[i_two]])
    Bv = torch.cat([I01[i_one], Q1[i_two], I12[i_two]])
    C = torch.cat([I02[i_one], I12[i_two], I02[i_two]])
    return A, Bv, C, torch.cat([i_one, i_two, i_two])


def _boxes(X, Y, b, win, H, W, ox, oy):
    """Integer pixel ranges of the sample points that may fall inside each triangle.

    X, Y: tuples of three (T,) sample-space vertex coordinates (pixel px samples X = px - ox);
    b: (T,) pose index; win: (Bc,4) half-open pixel window per pose or None (= whole image).
    Returns xlo, ylo, nx, ny (T,) int64 (nx or ny <= 0: no candidate) and twice the signed area (T,).
    """
    big = float(4 * (H + W) + 8)
    xlo = torch.ceil(_min3(*X).clamp(-big, big)).to(torch.int64) + ox
    xhi = torch.floor(_max3(*X).clamp(-big, big)).to(torch.int64) + ox
    ylo = torch.ceil(_min3(*Y).clamp(-big, big)).to(torch.int64) + oy
    yhi = torch.floor(_max3(*Y).clamp(-big, big)).to(torch.int64) + oy
    if win is None:
        xlo, ylo = xlo.clamp_min(0), ylo.clamp_min(0)
        xhi, yhi = xhi.clamp_max(W - 1), yhi.clamp_max(H - 1)
    else:
        wb = win.index_select(0, b)
        xlo, ylo = torch.maximum(xlo, wb[:, 0]), torch.maximum(ylo, wb[:, 1])
        xhi, yhi = torch.minimum(xhi, wb[:, 2] - 1), torch.minimum(yhi, wb[:, 3] - 1)
    area2 = (X[1] - X[0]) * (Y[2] - Y[0]) - (X[2] - X[0]) * (Y[1] - Y[0])
    return xlo, ylo, xhi - xlo + 1, yhi - ylo + 1, area2


def _render_chunk(verts, fcsT, K, Kinv, R, t, win, b_base, H, W, offset, near, colors, uv, tex,
                  depth_out, rgb_out, face_out, max_pairs):
    """Render poses b_base .. b_base + Bc - 1 into the flat outputs (see render_mesh).

    verts (V,3) mm; fcsT (3,F) int64 (faces transposed, contiguous); K, Kinv (Bc,3,3); R (Bc,3,3);
    t (Bc,3) mm; win (Bc,4) int64 or None; outputs are flat (B*H*W,) / (B*H*W,3).
    """
    dev, dt = verts.device, verts.dtype
    Bc = R.shape[0]
    nV, nF = verts.shape[0], fcsT.shape[1]
    ox, oy = W // 2, H // 2
    Pc = (torch.matmul(verts[None], R.transpose(1, 2)) + t[:, None, :]).reshape(Bc * nV, 3)  # camera, mm
    # per-vertex projection to sample space: pixel (px, py) samples (px - ox, py - oy) exactly
    kk = K.reshape(Bc, 9)
    if Bc == 1:
        kv = [kk[0, i] for i in (0, 1, 2, 4, 5)]
    else:
        kv = [kk[:, i].repeat_interleave(nV) for i in (0, 1, 2, 4, 5)]
    fx, sk, cx, fy, cy = kv
    Xc, Yc, Zc = Pc[:, 0], Pc[:, 1], Pc[:, 2].contiguous()
    izv = 1.0 / Zc
    uv_x = (fx * Xc + sk * Yc) * izv + (cx - (offset + ox))
    uv_y = (fy * Yc) * izv + (cy - (offset + oy))
    if Bc == 1:
        fi = [fcsT[k] for k in range(3)]
    else:
        base = (torch.arange(Bc, device=dev) * nV)[:, None]
        fi = [(fcsT[k][None] + base).reshape(-1) for k in range(3)]
    Z = [Zc.index_select(0, fi[k]) for k in range(3)]
    X = [uv_x.index_select(0, fi[k]) for k in range(3)]
    Y = [uv_y.index_select(0, fi[k]) for k in range(3)]
    zmin, zmax = _min3(*Z), _max3(*Z)
    full = zmin > near
    gb = None if Bc == 1 else torch.div(torch.arange(Bc * nF, device=dev), nF, rounding_mode="floor")
    xlo, ylo, nx, ny, area2 = _boxes(X, Y, gb, win, H, W, ox, oy)
    keep = full & (nx > 0) & (ny > 0) & (area2 != 0)
    kidx = keep.nonzero().squeeze(1)  # flat (b * F + f)
    X = [x.index_select(0, kidx) for x in X]
    Y = [y.index_select(0, kidx) for y in Y]
    IZ = [1.0 / z.index_select(0, kidx) for z in Z]
    xlo, ylo, nx, ny, area2 = (a.index_select(0, kidx) for a in (xlo, ylo, nx, ny, area2))
    tb = torch.div(kidx, nF, rounding_mode="floor")
    tf = kidx - tb * nF

    # triangles crossing the near plane: clip them (rare)
    crossing = (~full) & (zmax > near)
    cidx = crossing.nonzero().squeeze(1)
    if cidx.numel():
        n_in = sum((z.index_select(0, cidx) > near).to(torch.int64) for z in Z)
        A, Bv, C, src = _clip_near(*(Pc.index_select(0, fi[k].index_select(0, cidx)) for k in range(3)), n_in, near)
        cidx = cidx.index_select(0, src)
        cb = torch.div(cidx, nF, rounding_mode="floor")
        cf = cidx - cb * nF
        kc = kk.index_select(0, cb)
        cX, cY, cIZ = [], [], []
        for Pk in (A, Bv, C):
            iz = 1.0 / Pk[:, 2]
            cX.append((kc[:, 0] * Pk[:, 0] + kc[:, 1] * Pk[:, 1]) * iz + kc[:, 2] - (offset + ox))
            cY.append(kc[:, 4] * Pk[:, 1] * iz + kc[:, 5] - (offset + oy))
            cIZ.append(iz)
        c_xlo, c_ylo, c_nx, c_ny, c_area2 = _boxes(cX, cY, cb, win, H, W, ox, oy)
        ck = ((c_nx > 0) & (c_ny > 0) & (c_area2 != 0) & torch.isfinite(c_area2)).nonzero().squeeze(1)
        X = [torch.cat([a, b.index_select(0, ck)]) for a, b in zip(X, cX)]
        Y = [torch.cat([a, b.index_select(0, ck)]) for a, b in zip(Y, cY)]
        IZ = [torch.cat([a, b.index_select(0, ck)]) for a, b in zip(IZ, cIZ)]
        xlo, ylo, nx, ny, area2 = (torch.cat([a, b.index_select(0, ck)]) for a, b in
                                   zip((xlo, ylo, nx, ny, area2), (c_xlo, c_ylo, c_nx, c_ny, c_area2)))
        tb = torch.cat([tb, cb.index_select(0, ck)])
        tf = torch.cat([tf, cf.index_select(0, ck)])
    T = tb.numel()
    if T == 0:
        return

    # zbuffer window = union of the triangle boxes (shared by the poses of this chunk)
    ext = torch.stack([xlo.min(), ylo.min(), (xlo + nx).max(), (ylo + ny).max()]).tolist()
    wx0, wy0, wx1, wy1 = (int(e) for e in ext)
    ww, wh = wx1 - wx0, wy1 - wy0

    # per-triangle columns. Edge functions E_i = a_i x + b_i y + c_i for the edge opposite vertex i
    # (from vertex i+1 to vertex i+2), sign-normalised so that the interior is E > 0. The coefficients
    # of an edge shared by two triangles are exact negatives of each other (IEEE), so with the tie rule
    # every sample on it goes to exactly one side.
    x0, x1, x2 = X
    y0, y1, y2 = Y
    ea = [y1 - y2, y2 - y0, y0 - y1]
    eb = [x2 - x1, x0 - x2, x1 - x0]
    ec = [x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0]
    inv_a2 = 1.0 / area2
    # 1/z is affine in screen space: iz(x, y) = sum_i E_i(x, y) iz_i / area2 (signed coefficients)
    pa = (ea[0] * IZ[0] + ea[1] * IZ[1] + ea[2] * IZ[2]) * inv_a2
    pb = (eb[0] * IZ[0] + eb[1] * IZ[1] + eb[2] * IZ[2]) * inv_a2
    pc = (ec[0] * IZ[0] + ec[1] * IZ[1] + ec[2] * IZ[2]) * inv_a2
    sgn = torch.sign(area2)
    ea = [a * sgn for a in ea]
    eb = [b * sgn for b in eb]
    ec = [c * sgn for c in ec]
    # tie rule for E == 0: take the sample iff moving it by (eps, eps^2) puts it inside: a > 0 or (a == 0 and b > 0)
    tie = [(a > 0) | ((a == 0) & (b > 0)) for a, b in zip(ea, eb)]
    cols = ea + eb + ec + tie + [pa, pb, pc, _min3(*IZ), _max3(*IZ), tf]
    pix_base = tb * (wh * ww) - wy0 * ww - wx0  # flat zbuf index = base + py * ww + px
    zbuf = torch.full((Bc * wh * ww,), _INT64_MAX, dtype=torch.int64, device=dev)

    def splat(c, px, py, base):
        """z-test the samples (px, py) (int64 pixels) against triangle columns c (gathered per sample)."""
        xs = (px - ox).to(dt)
        ys = (py - oy).to(dt)
        ins = None
        for i in range(3):
            E = c[i] * xs + c[3 + i] * ys + c[6 + i]
            ok = (E > 0) | ((E == 0) & c[9 + i])
            ins = ok if ins is None else ins & ok
        iz = c[12] * xs + c[13] * ys + c[14]
        iz = torch.minimum(torch.maximum(iz, c[15]), c[16])
        z32 = (1.0 / iz).to(torch.float32)
        key = (z32.view(torch.int32).to(torch.int64) << 32) | c[17]
        key = torch.where(ins, key, torch.full_like(key, _INT64_MAX))
        zbuf.scatter_reduce_(0, base + py * ww + px, key, reduce="amin", include_self=True)

    # pass 1: the first candidate (xlo, ylo) of every triangle, elementwise (most faces have only one)
    splat(cols, xlo, ylo, pix_base)
    # pass 2: the other candidates of the triangles that have more, enumerated with repeat_interleave
    rest = nx * ny - 1
    multi = (rest > 0).nonzero().squeeze(1)
    if multi.numel():
        rest = rest.index_select(0, multi)
        mx, my, mnx, mbase = (a.index_select(0, multi) for a in (xlo, ylo, nx, pix_base))
        cum = rest.cumsum(0)
        total = int(cum[-1])
        Tm = multi.numel()
        if total <= max_pairs:
            bounds = [0, Tm]
        else:  # chunks of about max_pairs pairs (a single bigger face alone)
            marks = torch.arange(max_pairs, total, max_pairs, device=dev, dtype=cum.dtype)
            bounds = sorted(set([0, Tm] + torch.searchsorted(cum, marks, right=True).tolist()))
        for s, e in zip(bounds[:-1], bounds[1:]):
            before = int(cum[s - 1]) if s > 0 else 0
            P = int(cum[e - 1]) - before
            if P == 0:
                continue
            cnt = rest[s:e]
            ti = torch.repeat_interleave(cnt, output_size=P) + s  # (P,) index into multi
            k = torch.arange(1, P + 1, device=dev) - (cum - rest - before).index_select(0, ti)  # 1..count-1
            nxi = mnx.index_select(0, ti)
            dy = torch.div(k, nxi, rounding_mode="floor")
            py = my.index_select(0, ti) + dy
            px = mx.index_select(0, ti) + (k - dy * nxi)
            gti = multi.index_select(0, ti)
            splat([c.index_select(0, gti) for c in cols], px, py, mbase.index_select(0, ti))

    # winners: exact depth (pixel ray / face plane in camera space) and barycentric colour
    won = (zbuf != _INT64_MAX).nonzero().squeeze(1)
    if won.numel() == 0:
        return
    key = zbuf.index_select(0, won)
    f = key & _LOW32
    zk = (key >> 32).to(torch.int32).view(torch.float32).to(dt)
    bl = torch.div(won, wh * ww, rounding_mode="floor")
    rem = won - bl * (wh * ww)
    ry = torch.div(rem, ww, rounding_mode="floor")
    px = rem - ry * ww + wx0
    py = ry + wy0
    vid = [fcsT[i].index_select(0, f) for i in range(3)]  # (N,) vertex ids
    rows = vid if Bc == 1 else [v + bl * nV for v in vid]
    A0, A1, A2 = (Pc.index_select(0, r) for r in rows)  # (N,3) camera, mm
    ki = Kinv.reshape(Bc, 9)
    ki = ki.index_select(0, bl) if Bc > 1 else ki.expand(bl.numel(), 9)
    qx = px.to(dt) + offset
    qy = py.to(dt) + offset
    rx = ki[:, 0] * qx + ki[:, 1] * qy + ki[:, 2]
    ry_ = ki[:, 4] * qy + ki[:, 5]
    e1 = A1 - A0
    e2 = A2 - A0
    n = torch.linalg.cross(e1, e2)
    num = (n * A0).sum(1)
    den = n[:, 0] * rx + n[:, 1] * ry_ + n[:, 2]
    good = den != 0
    z = torch.where(good, num / torch.where(good, den, torch.ones_like(den)), zk)
    zmin = _min3(A0[:, 2], A1[:, 2], A2[:, 2]).clamp_min(near)
    zmax = _max3(A0[:, 2], A1[:, 2], A2[:, 2])
    z = torch.minimum(torch.maximum(z, zmin), zmax)
    out_idx = (bl + b_base) * (H * W) + py * W + px
    depth_out.index_copy_(0, out_idx, z)
    if face_out is not None:
        face_out.index_copy_(0, out_idx, f)
    if rgb_out is not None:
        Pp = torch.stack([rx * z, ry_ * z, z], 1)
        d00 = (e1 * e1).sum(1)
        d01 = (e1 * e2).sum(1)
        d11 = (e2 * e2).sum(1)
        v2 = Pp - A0
        d20 = (v2 * e1).sum(1)
        d21 = (v2 * e2).sum(1)
        den2 = d00 * d11 - d01 * d01
        den2 = torch.where(den2 != 0, den2, torch.ones_like(den2))
        w1 = (d11 * d20 - d01 * d21) / den2
        w2 = (d00 * d21 - d01 * d20) / den2
        w = torch.stack([1 - w1 - w2, w1, w2], 1).clamp(0, 1)
        w = w / w.sum(1, keepdim=True).clamp_min(1e-12)
        if colors is not None:
            col = sum(colors.index_select(0, vid[i]) * w[:, i:i + 1] for i in range(3))
        else:
            tc = sum(uv.index_select(0, vid[i]) * w[:, i:i + 1] for i in range(3))  # (N,2)
            col = _sample_texture(tex, tc)
        rgb_out.index_copy_(0, out_idx, col.clamp(0, 1))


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
