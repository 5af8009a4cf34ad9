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
face's integer pixel bounding box, enumerate the candidate (face, pixel) samples -- the first sample of
every face elementwise, the other samples of small faces with ``repeat_interleave``, big faces in 8x8
tiles whose coefficients broadcast over the tile (all in chunks of about ``max_pairs`` samples) -- run
the edge-function inside test, z-buffer with ``scatter_reduce(amin)`` on a 64-bit key (float32 bits of
z << 32 | face id; nearest wins, ties go to the lower face id) into one window per pose, then a
per-pixel pass on the winners for the exact depth and the barycentric colour.

Speed (CPU, one thread, LM-O 640x480 at GT poses; ``benchmarks/bench_render.py``): about 2 ms per
render for obj 1 (11.7k faces) and 6 ms for obj 5 (45.7k faces); batched calls cost the same per pose.
Results are bit-identical whatever the batch size or chunking (the same elementwise operations).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from .errors import BopInputError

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

    def __post_init__(self):
        self.vertices_t = self.vertices.t().contiguous()  # (3,V)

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


def _host(x, name: str) -> np.ndarray:
    """A small array (pose, intrinsics) as float64 numpy, for checks on the host."""
    try:
        if isinstance(x, torch.Tensor):
            return x.detach().to("cpu", torch.float64).numpy()
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise BopInputError(f"render_mesh: field '{name}' cannot be converted to an array ({exc})") from None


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
                max_pairs: int = 1 << 21, max_faces_per_chunk: int = 1 << 16,
                cpu_threads: Optional[int] = 1) -> RenderOutput:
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
        cpu_threads: torch intra-op threads while rendering on CPU (restored afterwards); None keeps
            the caller's setting. Default 1: the rasteriser's many small ops gain nothing from OpenMP,
            and on a loaded machine 2 threads made it 10-30x slower (spinning, oversubscription).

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

    # pose and intrinsics: checked on the host (numpy), so a CUDA caller pays no extra syncs
    Rn = _host(R, "R")
    if Rn.ndim == 2:
        Rn = Rn[None]
    if Rn.ndim != 3 or Rn.shape[1:] != (3, 3):
        raise BopInputError(f"render_mesh: field 'R' must have shape (B, 3, 3) or (3, 3), got {Rn.shape}")
    B = Rn.shape[0]
    tn = _host(t, "t")
    if tn.size != 3 * B:
        raise BopInputError(f"render_mesh: field 't' must have shape ({B}, 3), got {tn.shape}")
    tn = tn.reshape(B, 3)
    Kc = _host(K, "K")
    if Kc.shape == (3, 3):
        Kc = np.broadcast_to(Kc, (B, 3, 3))
    if Kc.shape != (B, 3, 3):
        raise BopInputError(f"render_mesh: field 'K' must have shape (3, 3) or ({B}, 3, 3), got {Kc.shape}")
    Kc = np.array(Kc, dtype=np.float64).reshape(B, 9)  # writable copy
    if (not np.isfinite(Kc).all() or (Kc[:, 0] == 0).any() or (Kc[:, 4] == 0).any()
            or (Kc[:, [3, 6, 7]] != 0).any() or (Kc[:, 8] != 1).any()):
        raise BopInputError("render_mesh: field 'K' must be a finite pinhole matrix [[fx, s, cx], [0, fy, cy], "
                            "[0, 0, 1]] with non-zero fx, fy")
    if not (np.isfinite(Rn).all() and np.isfinite(tn).all()):
        raise BopInputError("render_mesh: fields 'R' and 't' must be finite")
    Rt = R.to(device=dev, dtype=dt).reshape(B, 3, 3) if isinstance(R, torch.Tensor) else \
        torch.as_tensor(Rn, dtype=dt, device=dev)
    tt = t.to(device=dev, dtype=dt).reshape(B, 3) if isinstance(t, torch.Tensor) else \
        torch.as_tensor(tn, dtype=dt, device=dev)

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
        Kinv = np.linalg.inv(Kc.reshape(B, 3, 3)).reshape(B, 9)
        winn = None if win is None else win.cpu().numpy()
        bc = max(1, min(B, int(max_faces_per_chunk) // nF))
        with _cpu_threads(dev, cpu_threads):
            for b0 in range(0, B, bc):
                b1 = min(B, b0 + bc)
                _render_chunk(mesh, Kc[b0:b1], Kinv[b0:b1], Rt[b0:b1], tt[b0:b1],
                              None if winn is None else winn[b0:b1], b0, H, W, float(pixel_offset), float(near),
                              depth, rgb, face_out, int(max_pairs))

    return RenderOutput(
        depth=depth.view(B, H, W),
        rgb=rgb.view(B, H, W, 3) if rgb is not None else None,
        face_id=face_out.view(B, H, W) if face_out is not None else None,
    )


class _cpu_threads:
    """Context: torch intra-op threads = n while rendering on a CPU device (n None: unchanged)."""

    def __init__(self, dev: torch.device, n: Optional[int]):
        self.n = n if (dev.type == "cpu" and n) else None
        self.prev = None

    def __enter__(self):
        if self.n is not None and torch.get_num_threads() != self.n:
            self.prev = torch.get_num_threads()
            torch.set_num_threads(self.n)
        return self

    def __exit__(self, *exc):
        if self.prev is not None:
            torch.set_num_threads(self.prev)
        return False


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


def _nz(mask: torch.Tensor) -> torch.Tensor:
    """Indices of the True entries of a 1-D bool tensor (numpy's flatnonzero on CPU: much faster)."""
    if mask.device.type == "cpu":
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return mask.nonzero().squeeze(1)


def _cull(X3, Y3, win_lo, win_hi):
    """Candidate sample range and twice the signed area of triangles in sample space.

    X3, Y3: (3,T) vertex coordinates (sample space: pixel px samples X = px - ox);
    win_lo, win_hi: (x_lo, y_lo), (x_hi, y_hi) inclusive sample-space window, floats or (T,) tensors.
    Returns xlo, xhi, ylo, yhi (T,) float with integral values (empty when xhi < xlo), area2 (T,), keep (T,) bool.
    """
    xlo = torch.ceil(X3.amin(0))
    xhi = torch.floor(X3.amax(0))
    ylo = torch.ceil(Y3.amin(0))
    yhi = torch.floor(Y3.amax(0))
    if isinstance(win_lo[0], torch.Tensor):
        xlo, ylo = torch.maximum(xlo, win_lo[0]), torch.maximum(ylo, win_lo[1])
        xhi, yhi = torch.minimum(xhi, win_hi[0]), torch.minimum(yhi, win_hi[1])
    else:
        xlo, ylo = xlo.clamp_min(win_lo[0]), ylo.clamp_min(win_lo[1])
        xhi, yhi = xhi.clamp_max(win_hi[0]), yhi.clamp_max(win_hi[1])
    area2 = (X3[1] - X3[0]) * (Y3[2] - Y3[0]) - (X3[2] - X3[0]) * (Y3[1] - Y3[0])
    keep = (xhi >= xlo) & (yhi >= ylo) & (area2 != 0)
    return xlo, xhi, ylo, yhi, area2, keep


_ROT = {}
_TILE = 8  # big triangles are rasterised in tiles of _TILE x _TILE samples
_TILE_MIN = 48  # ... from this many candidate samples on


def _enumerate(counts: torch.Tensor, max_items: int):
    """Enumerate ``counts[i]`` items for each i, in chunks of about ``max_items`` items.

    Yields (ti, k): ti (P,) the index i of each item, k (P,) its rank 0 .. counts[i]-1.
    """
    cum = counts.cumsum(0)
    total = int(cum[-1])
    n = counts.numel()
    if total <= max_items:
        bounds = [0, n]
    else:  # chunks of about max_items (a single bigger count alone)
        marks = torch.arange(max_items, total, max_items, device=counts.device, dtype=cum.dtype)
        bounds = sorted(set([0, n] + torch.searchsorted(cum, marks, right=True).tolist()))
    excl = cum - counts
    for s, e in zip(bounds[:-1], bounds[1:]):
        before = int(cum[s - 1]) if s > 0 else 0
        P = int(cum[e - 1]) - before
        if P == 0:
            continue
        ti = torch.repeat_interleave(counts[s:e], output_size=P) + s
        k = torch.arange(before, before + P, device=counts.device) - (excl.index_select(0, ti))
        yield ti, k


def _rot_index(dev):
    """Index tensors [1, 2, 0] and [2, 0, 1] on ``dev`` (the edge opposite vertex i runs i+1 -> i+2)."""
    if dev not in _ROT:
        _ROT[dev] = (torch.tensor([1, 2, 0], device=dev), torch.tensor([2, 0, 1], device=dev))
    return _ROT[dev]


def _render_chunk(mesh, Kl, Kinvl, R, t, win, b_base, H, W, offset, near, depth_out, rgb_out, face_out,
                  max_pairs):
    """Render poses b_base .. b_base + Bc - 1 of ``mesh`` into the flat outputs (see render_mesh).

    Kl, Kinvl: (Bc,9) float64 numpy (row-major K and its inverse); R (Bc,3,3); t (Bc,3) mm;
    win: (Bc,4) int numpy half-open pixel windows or None; outputs flat (B*H*W,) / (B*H*W,3).
    Triangle data is kept as (3,T) tensors (row i = vertex i) so each step is one op on contiguous memory.
    """
    vT, fcsT = mesh.vertices_t, mesh.faces_t
    dev, dt = vT.device, vT.dtype
    Bc = R.shape[0]
    nV, nF = vT.shape[1], fcsT.shape[1]
    N = Bc * nF
    ox, oy = W // 2, H // 2
    # camera coordinates (mm) and projection to sample space (pixel (px, py) samples (px - ox, py - oy)
    # exactly), with the same elementwise operations for any number of poses, so that a pose renders
    # bit-identically alone or in a batch
    kc = np.stack([Kl[:, 0], Kl[:, 1], Kl[:, 2] - (offset + ox), Kl[:, 4], Kl[:, 5] - (offset + oy)], 1)  # float64
    if Bc == 1:
        r = [float(c) for c in R.reshape(9).tolist()] if R.device.type == "cpu" else R.reshape(9)
        tv = [float(c) for c in t.reshape(3).tolist()] if t.device.type == "cpu" else t.reshape(3)
        vx, vy, vz = vT[0], vT[1], vT[2]
        xv = r[0] * vx + r[1] * vy + r[2] * vz + tv[0]
        yv = r[3] * vx + r[4] * vy + r[5] * vz + tv[1]
        zv = r[6] * vx + r[7] * vy + r[8] * vz + tv[2]
        fx, sk, cx, fy, cy = (float(c) for c in kc[0])
        izv = torch.reciprocal(zv)
        u = (fx * xv + sk * yv) * izv + cx
        v = (fy * yv) * izv + cy
        fidx = fcsT  # (3,N) flat vertex rows
    else:
        r = R.reshape(Bc, 9, 1)
        tv = t.reshape(Bc, 3, 1)
        vx, vy, vz = vT[0], vT[1], vT[2]
        xv = r[:, 0] * vx + r[:, 1] * vy + r[:, 2] * vz + tv[:, 0]  # (Bc,V)
        yv = r[:, 3] * vx + r[:, 4] * vy + r[:, 5] * vz + tv[:, 1]
        zv = r[:, 6] * vx + r[:, 7] * vy + r[:, 8] * vz + tv[:, 2]
        kt = torch.as_tensor(kc, dtype=dt, device=dev)[:, :, None]  # (Bc,5,1)
        izv = torch.reciprocal(zv)
        u = ((kt[:, 0] * xv + kt[:, 1] * yv) * izv + kt[:, 2]).reshape(-1)
        v = ((kt[:, 3] * yv) * izv + kt[:, 4]).reshape(-1)
        xv, yv, zv, izv = xv.reshape(-1), yv.reshape(-1), zv.reshape(-1), izv.reshape(-1)
        fidx = (fcsT[:, None, :] + (torch.arange(Bc, device=dev) * nV)[None, :, None]).reshape(3, N)
    all_front = bool(zv.min() > near)

    # sample-space window (inclusive), per face when there is a per-pose bbox
    wsel = None
    if win is None:
        wlo, whi = (float(-ox), float(-oy)), (float(W - 1 - ox), float(H - 1 - oy))
    else:
        wt = torch.as_tensor(win, dtype=dt, device=dev)
        wt = torch.stack([wt[:, 0] - ox, wt[:, 1] - oy, wt[:, 2] - 1 - ox, wt[:, 3] - 1 - oy], 0)  # (4,Bc)
        if Bc == 1:
            wlo, whi = (float(wt[0, 0]), float(wt[1, 0])), (float(wt[2, 0]), float(wt[3, 0]))
        else:
            def wsel(b):  # window of pose index tensor b
                w = wt.index_select(1, b)
                return (w[0], w[1]), (w[2], w[3])

            wlo, whi = wsel(torch.arange(Bc, device=dev).repeat_interleave(nF))

    fflat = fidx.reshape(-1)
    X3 = u.index_select(0, fflat).view(3, N)
    Y3 = v.index_select(0, fflat).view(3, N)
    xlo, xhi, ylo, yhi, area2, keep = _cull(X3, Y3, wlo, whi)
    if not all_front:
        Z3 = zv.index_select(0, fflat).view(3, N)
        zmin, zmax = Z3.amin(0), Z3.amax(0)
        full = zmin > near
        keep = keep & full
    kidx = _nz(keep)  # flat b * F + f
    vk = fidx.index_select(1, kidx)  # (3,T) vertex rows of the kept triangles
    X3 = X3.index_select(1, kidx)
    Y3 = Y3.index_select(1, kidx)
    IZ3 = izv.index_select(0, vk.reshape(-1)).view(vk.shape)
    xlo, xhi, ylo, yhi, area2 = (a.index_select(0, kidx) for a in (xlo, xhi, ylo, yhi, area2))
    if Bc == 1:
        tb, tf = None, kidx
    else:
        tb = torch.div(kidx, nF, rounding_mode="floor")
        tf = kidx - tb * nF

    if not all_front:  # triangles crossing the near plane: clip them
        cidx = _nz((~full) & (zmax > near))
        if cidx.numel():
            cv = fidx.index_select(1, cidx)  # (3,M)
            n_in = (zv.index_select(0, cv.reshape(-1)).view(cv.shape) > near).sum(0)
            Pk = [torch.stack([xv.index_select(0, r), yv.index_select(0, r), zv.index_select(0, r)], 1) for r in cv]
            A, Bv, C, src = _clip_near(*Pk, n_in, near)
            cidx = cidx.index_select(0, src)
            cb = torch.div(cidx, nF, rounding_mode="floor")
            cf = cidx - cb * nF
            kq = torch.as_tensor(kc, dtype=dt, device=dev).index_select(0, cb)
            cX, cY, cIZ = [], [], []
            for Q in (A, Bv, C):  # the same formula as for the vertices (shared edges stay exact)
                iz = torch.reciprocal(Q[:, 2])
                cX.append((kq[:, 0] * Q[:, 0] + kq[:, 1] * Q[:, 1]) * iz + kq[:, 2])
                cY.append((kq[:, 3] * Q[:, 1]) * iz + kq[:, 4])
                cIZ.append(iz)
            cX, cY, cIZ = torch.stack(cX), torch.stack(cY), torch.stack(cIZ)
            clo, chi = (wlo, whi) if wsel is None else wsel(cb)
            c_xlo, c_xhi, c_ylo, c_yhi, c_area2, ckeep = _cull(cX, cY, clo, chi)
            ck = _nz(ckeep & torch.isfinite(c_area2))
            X3 = torch.cat([X3, cX.index_select(1, ck)], 1)
            Y3 = torch.cat([Y3, cY.index_select(1, ck)], 1)
            IZ3 = torch.cat([IZ3, cIZ.index_select(1, ck)], 1)
            xlo, xhi, ylo, yhi, area2 = (torch.cat([a, b.index_select(0, ck)]) for a, b in
                                         zip((xlo, xhi, ylo, yhi, area2), (c_xlo, c_xhi, c_ylo, c_yhi, c_area2)))
            tb = torch.cat([tb if tb is not None else torch.zeros_like(tf), cb.index_select(0, ck)])
            tf = torch.cat([tf, cf.index_select(0, ck)])
    T = tf.numel()
    if T == 0:
        return

    # integer pixel ranges; the z-buffer holds one window per pose, the union of its triangle ranges,
    # stored one after the other: flat index = base + py * stride + px (base, stride per pose)
    nx = (xhi - xlo).to(torch.int64) + 1
    ny = (yhi - ylo).to(torch.int64) + 1
    pxlo = xlo.to(torch.int64) + ox
    pylo = ylo.to(torch.int64) + oy
    if tb is None:
        ext = torch.stack([xlo.min(), ylo.min(), xhi.max(), yhi.max()]).tolist()
        wx0, wy0 = int(ext[0]) + ox, int(ext[1]) + oy
        ww, wh = int(ext[2]) + ox + 1 - wx0, int(ext[3]) + oy + 1 - wy0
        zsize = wh * ww
        stride, pix_base = ww, -(wy0 * ww) - wx0
    else:
        big = torch.full((Bc,), 1 << 40, dtype=torch.int64, device=dev)
        bx0 = big.scatter_reduce(0, tb, pxlo, reduce="amin")
        by0 = big.scatter_reduce(0, tb, pylo, reduce="amin")
        bx1 = (-big).scatter_reduce(0, tb, pxlo + nx, reduce="amax")
        by1 = (-big).scatter_reduce(0, tb, pylo + ny, reduce="amax")
        bww = (bx1 - bx0).clamp_min(0)
        bsize = bww * (by1 - by0).clamp_min(0)
        bend = bsize.cumsum(0)
        bstart = bend - bsize
        zsize = int(bend[-1])
        stride = bww.index_select(0, tb)
        pix_base = (bstart - by0 * bww - bx0).index_select(0, tb)

    # per-triangle table Tf (17,T): rows 0-8 edge functions E_i = a_i x + b_i y + c_i of the edge
    # opposite vertex i (from vertex i+1 to i+2), sign-normalised so that the interior is E > 0;
    # rows 9-13 the 1/z plane (1/z is affine in screen space) and its clamp range; rows 14-16 the tie
    # flags. The coefficients of an edge shared by two triangles are exact negatives of each other
    # (IEEE), so with the tie rule every sample on it goes to exactly one side.
    i1, i2 = _rot_index(dev)
    Xa, Xb = X3.index_select(0, i1), X3.index_select(0, i2)
    Ya, Yb = Y3.index_select(0, i1), Y3.index_select(0, i2)
    Tf = torch.empty(17, T, dtype=dt, device=dev)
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
    zbuf = torch.full((zsize,), _INT64_MAX, dtype=torch.int64, device=dev)

    def splat(c, fid, xs, ys, flat):
        """z-test samples at sample-space coordinates (xs, ys) with z-buffer indices ``flat`` against
        the triangle table ``c`` (17, *S) whose rows broadcast against the samples' shape S."""
        E = c[0:3] * xs + c[3:6] * ys + c[6:9]
        m = (torch.sign(E) + c[14:17]).amin(0)
        iz = torch.clamp(c[9] * xs + c[10] * ys + c[11], c[12], c[13])
        z32 = torch.reciprocal(iz).to(torch.float32)
        key = (z32.view(torch.int32).to(torch.int64) << 32) | fid
        key = torch.maximum(key, (m < 0.5).to(torch.int64) * _INT64_MAX)
        zbuf.scatter_reduce_(0, flat.reshape(-1), key.reshape(-1), reduce="amin", include_self=True)

    # pass 1: the first candidate (xlo, ylo) of every triangle, elementwise (most faces have only one)
    splat(Tf, tf, xlo, ylo, pylo * stride + pxlo + pix_base)
    count = nx * ny
    if not bool((count > 1).any()):
        pass
    else:
        # pass 2: the other candidates of small triangles (2 .. _TILE_MIN - 1 samples), one by one
        small = _nz((count > 1) & (count < _TILE_MIN))
        if small.numel():
            rest = count.index_select(0, small) - 1
            for ti, k in _enumerate(rest, max_pairs):
                g = small.index_select(0, ti)
                k = k + 1  # candidates 1 .. count-1 (0 was pass 1)
                nxi = nx.index_select(0, g)
                dy = torch.div(k, nxi, rounding_mode="floor")
                py = pylo.index_select(0, g) + dy
                px = pxlo.index_select(0, g) + (k - dy * nxi)
                if tb is None:
                    flat = py * stride + px + pix_base
                else:
                    flat = py * stride.index_select(0, g) + px + pix_base.index_select(0, g)
                splat(Tf.index_select(1, g), tf.index_select(0, g), (px - ox).to(dt), (py - oy).to(dt), flat)
        # pass 3: big triangles in tiles of _TILE x _TILE samples: the table row is gathered once per
        # tile and broadcast over its samples (samples past the triangle's box are clamped onto its
        # last row/column: duplicates of real candidates, harmless for the min)
        big = _nz(count >= _TILE_MIN)
        if big.numel():
            bnx, bny = nx.index_select(0, big), ny.index_select(0, big)
            tx = torch.div(bnx + (_TILE - 1), _TILE, rounding_mode="floor")
            ty = torch.div(bny + (_TILE - 1), _TILE, rounding_mode="floor")
            Tbig = Tf.index_select(1, big).t().contiguous()  # (nb,17): one row gather per tile
            dxy = torch.arange(_TILE, device=dev)
            ddx = dxy.repeat(_TILE)[None]  # (1, TILE*TILE)
            ddy = dxy.repeat_interleave(_TILE)[None]
            for ti, k in _enumerate(tx * ty, max(1, max_pairs // (_TILE * _TILE))):
                g = big.index_select(0, ti)
                txi = tx.index_select(0, ti)
                ky = torch.div(k, txi, rounding_mode="floor")
                x0 = pxlo.index_select(0, g)
                y0 = pylo.index_select(0, g)
                px = torch.minimum((x0 + (k - ky * txi) * _TILE)[:, None] + ddx, (x0 + bnx.index_select(0, ti) - 1)[:, None])
                py = torch.minimum((y0 + ky * _TILE)[:, None] + ddy, (y0 + bny.index_select(0, ti) - 1)[:, None])
                if tb is None:
                    flat = py * stride + px + pix_base
                else:
                    flat = py * stride.index_select(0, g)[:, None] + px + pix_base.index_select(0, g)[:, None]
                splat(Tbig.index_select(0, ti).t()[:, :, None], tf.index_select(0, g)[:, None],
                      (px - ox).to(dt), (py - oy).to(dt), flat)

    # winners: exact depth (pixel ray / face plane in camera space) and barycentric colour
    won = _nz(zbuf != _INT64_MAX)
    if won.numel() == 0:
        return
    key = zbuf.index_select(0, won)
    f = key & _LOW32
    zk = (key >> 32).to(torch.int32).view(torch.float32).to(dt)
    if tb is None:
        bl = None
        ry = torch.div(won, ww, rounding_mode="floor")
        px = won - ry * ww + wx0
        py = ry + wy0
    else:
        bl = torch.searchsorted(bend, won, right=True)
        sw = bww.index_select(0, bl)
        rem = won - bstart.index_select(0, bl)
        ry = torch.div(rem, sw, rounding_mode="floor")
        px = rem - ry * sw + bx0.index_select(0, bl)
        py = ry + by0.index_select(0, bl)
    vid = [fcsT[i].index_select(0, f) for i in range(3)]  # (N,) vertex ids
    rows = vid if bl is None else [r + bl * nV for r in vid]
    ax, ay, az = ([a.index_select(0, r) for r in rows] for a in (xv, yv, zv))  # camera, mm
    qx = px.to(dt) + offset
    qy = py.to(dt) + offset
    if bl is None:
        i0, i1, i2, _, i4, i5 = (float(c) for c in Kinvl[0, :6])
        rx = i0 * qx + i1 * qy + i2
        rY = i4 * qy + i5
    else:
        ki = torch.as_tensor(Kinvl, dtype=dt, device=dev).index_select(0, bl)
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
    z = torch.clamp(torch.where(torch.isfinite(z), z, zk), _min3(*az).clamp_min(near), _max3(*az))
    out_idx = py * W + px + (b_base * (H * W) if bl is None else (bl + b_base) * (H * W))
    depth_out.index_copy_(0, out_idx, z)
    if face_out is not None:
        face_out.index_copy_(0, out_idx, f)
    if rgb_out is not None:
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
            col = sum(mesh.colors.index_select(0, vid[i]) * w[:, i:i + 1] for i in range(3))
        else:
            tc = sum(mesh.uv.index_select(0, vid[i]) * w[:, i:i + 1] for i in range(3))  # (N,2)
            col = _sample_texture(mesh.texture, tc)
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
