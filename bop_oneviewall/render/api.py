"""``render_mesh`` / ``render_depth``: argument checks, batching of poses into chunks, CPU threads;
the rasterisation itself is :mod:`bop_oneviewall.render.raster`."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from ..errors import BopInputError
from .mesh import PreparedMesh, RenderOutput, check_shape, first_device, host_array, prepare_mesh, to_tensor
from .raster import render_chunk

DEFAULT_NEAR_MM = 1.0


def _mesh_for(vertices, faces, vertex_colors, uv, texture, device, dtype, others) -> PreparedMesh:
    """The PreparedMesh to render: ``vertices`` itself when it is one (on its own device and dtype,
    which ``device`` / ``dtype`` must not contradict), else prepared from the arrays on ``device``
    (default: the device of the first tensor among the inputs)."""
    if isinstance(vertices, PreparedMesh):
        if (
            device is not None
            and torch.device(device) != vertices.vertices.device
            or (dtype is not None and dtype != vertices.vertices.dtype)
        ):
            raise BopInputError(
                "render_mesh: a PreparedMesh renders on its own device/dtype; prepare it "
                "with the wanted device= and dtype="
            )
        return vertices
    dev0 = torch.device(device) if device is not None else first_device(vertices, faces, *others)
    return prepare_mesh(vertices, faces, vertex_colors=vertex_colors, uv=uv, texture=texture, device=dev0, dtype=dtype)


def render_mesh(
    vertices,
    faces,
    K,
    R,
    t,
    height: int,
    width: int,
    *,
    vertex_colors=None,
    uv=None,
    texture=None,
    pixel_offset: float = 0.5,
    bbox=None,
    near: float = DEFAULT_NEAR_MM,
    device=None,
    dtype: Optional[torch.dtype] = None,
    return_face_id: bool = False,
    max_pairs: int = 1 << 21,
    max_faces_per_chunk: int = 1 << 16,
    cpu_threads: Optional[int] = 1,
    subpixel_bits: Optional[int] = None,
    cull_planes=None,
    crop_to_bbox: bool = False,
) -> RenderOutput:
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
        subpixel_bits: None (default) rasterises the exact projections. An integer n snaps the projected
            vertices to multiples of 2^-n pixel before coverage is decided, as fixed-point GPU
            rasterisers do (Mesa llvmpipe: 8); depth stays that of the exact face plane at the sample.
            Used by the bundled VSD scorer only, to reproduce the toolkit's OpenGL masks; triangles
            clipped at the near plane are not snapped.
        cull_planes: None (default: every face is drawn), or the mesh's
            :func:`~bop_oneviewall.render.raster.face_planes`: faces seen from behind (beyond rounding)
            are dropped first. Only for closed, consistently oriented meshes (every edge used as often
            in each direction), where a back face is never the nearest surface: the output is then
            the same, for about half the work. Used by the bundled VSD scorer.
        crop_to_bbox: with ``bbox``, return (B, h, w) windows instead of full images: pixel (y, x) of
            output b is image pixel (y + y0_b, x + x0_b) of its window (clipped to the image), h and w
            the largest window's size, 0 past a smaller window. The same values as cropping the full
            render, without allocating it.

    Returns:
        RenderOutput(depth (B,H,W) mm, mask (B,H,W) bool, rgb (B,H,W,3) in [0,1] or None, face_id).

    Raises:
        BopInputError: on inputs of the wrong shape or type (the message names the field).
    """
    H, W = int(height), int(width)
    if H <= 0 or W <= 0:
        raise BopInputError(f"render_mesh: image size must be positive, got height={height} width={width}")
    mesh = _mesh_for(vertices, faces, vertex_colors, uv, texture, device, dtype, (R, t, K))
    verts, fcsT = mesh.vertices, mesh.faces_t
    dev, dt = verts.device, verts.dtype
    nF = fcsT.shape[1]

    Rt, tt, Kc = _poses(R, t, K, dev, dt)
    B = Rt.shape[0]

    win = _windows(bbox, B, H, W, dev)
    Ho, Wo, crop = H, W, None
    if crop_to_bbox:
        if win is None:
            raise BopInputError("render_mesh: crop_to_bbox needs a bbox")
        Ho = max(int((win[:, 3] - win[:, 1]).max()) if B else 0, 1)
        Wo = max(int((win[:, 2] - win[:, 0]).max()) if B else 0, 1)
        crop = (Wo, Ho * Wo, win[:, 0].clone(), win[:, 1].clone())

    depth = torch.zeros(B * Ho * Wo, dtype=dt, device=dev)
    face_out = torch.full((B * Ho * Wo,), -1, dtype=torch.int64, device=dev) if return_face_id else None
    want_rgb = mesh.colors is not None or mesh.texture is not None
    rgb = torch.zeros(B * Ho * Wo, 3, dtype=dt, device=dev) if want_rgb else None

    if nF > 0 and B > 0:
        Kinv = np.linalg.inv(Kc.reshape(B, 3, 3)).reshape(B, 9)
        winn = None if win is None else win.cpu().numpy()
        bc = max(1, min(B, int(max_faces_per_chunk) // nF))
        with _cpu_threads(dev, cpu_threads):
            for b0 in range(0, B, bc):
                b1 = min(B, b0 + bc)
                render_chunk(
                    mesh,
                    Kc[b0:b1],
                    Kinv[b0:b1],
                    Rt[b0:b1],
                    tt[b0:b1],
                    None if winn is None else winn[b0:b1],
                    b0,
                    H,
                    W,
                    float(pixel_offset),
                    float(near),
                    depth,
                    rgb,
                    face_out,
                    int(max_pairs),
                    subpixel_bits,
                    cull_planes,
                    crop,
                )

    return RenderOutput(
        depth=depth.view(B, Ho, Wo),
        rgb=rgb.view(B, Ho, Wo, 3) if rgb is not None else None,
        face_id=face_out.view(B, Ho, Wo) if face_out is not None else None,
    )


def _poses(R, t, K, dev, dt):
    """Poses and intrinsics checked on the host (numpy), so a CUDA caller pays no extra syncs:
    (R (B,3,3), t (B,3) on ``dev`` in ``dt``, K (B,9) float64 numpy row-major). Raises BopInputError."""
    Rn = host_array(R, "R")
    if Rn.ndim == 2:
        Rn = Rn[None]
    if Rn.ndim != 3 or Rn.shape[1:] != (3, 3):
        raise BopInputError(f"render_mesh: field 'R' must have shape (B, 3, 3) or (3, 3), got {Rn.shape}")
    B = Rn.shape[0]
    tn = host_array(t, "t")
    if tn.size != 3 * B:
        raise BopInputError(f"render_mesh: field 't' must have shape ({B}, 3), got {tn.shape}")
    tn = tn.reshape(B, 3)
    Kc = host_array(K, "K")
    if Kc.shape == (3, 3):
        Kc = np.broadcast_to(Kc, (B, 3, 3))
    if Kc.shape != (B, 3, 3):
        raise BopInputError(f"render_mesh: field 'K' must have shape (3, 3) or ({B}, 3, 3), got {Kc.shape}")
    Kc = np.array(Kc, dtype=np.float64).reshape(B, 9)  # writable copy
    if (
        not np.isfinite(Kc).all()
        or (Kc[:, 0] == 0).any()
        or (Kc[:, 4] == 0).any()
        or (Kc[:, [3, 6, 7]] != 0).any()
        or (Kc[:, 8] != 1).any()
    ):
        raise BopInputError(
            "render_mesh: field 'K' must be a finite pinhole matrix [[fx, s, cx], [0, fy, cy], "
            "[0, 0, 1]] with non-zero fx, fy"
        )
    if not (np.isfinite(Rn).all() and np.isfinite(tn).all()):
        raise BopInputError("render_mesh: fields 'R' and 't' must be finite")
    Rt = (
        R.to(device=dev, dtype=dt).reshape(B, 3, 3)
        if isinstance(R, torch.Tensor)
        else torch.as_tensor(Rn, dtype=dt, device=dev)
    )
    tt = (
        t.to(device=dev, dtype=dt).reshape(B, 3)
        if isinstance(t, torch.Tensor)
        else torch.as_tensor(tn, dtype=dt, device=dev)
    )
    return Rt, tt, Kc


def _windows(bbox, B: int, H: int, W: int, dev):
    """(B,4) int64 half-open pixel windows intersected with the image, or None without ``bbox``."""
    win = None
    if bbox is not None:
        bb = to_tensor(bbox, torch.float64, dev, "bbox")
        if bb.dim() == 1:
            check_shape(bb, (4,), "bbox")
            bb = bb[None].expand(B, 4)
        check_shape(bb, (B, 4), "bbox")
        bb = bb.round().to(torch.int64)
        win = torch.stack([bb[:, 0].clamp(0, W), bb[:, 1].clamp(0, H), bb[:, 2].clamp(0, W), bb[:, 3].clamp(0, H)], 1)
    return win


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
