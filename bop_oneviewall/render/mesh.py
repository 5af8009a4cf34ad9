"""Mesh input of :mod:`bop_oneviewall.render`: validation and conversion (:func:`prepare_mesh`,
:class:`PreparedMesh`) and the output container :class:`RenderOutput`. Bad input raises
BopInputError naming the field."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import BopInputError


class RenderOutput:
    """Result of :func:`render_mesh` for B poses.

    depth: (B,H,W) z in mm (computation dtype), 0 = empty.
    mask: (B,H,W) bool, True where a face was drawn (``depth > 0``, computed on first access).
    rgb: (B,H,W,3) float in [0,1] (0 on the background) or None when no colour source was given.
    face_id: (B,H,W) int64 index of the visible face, -1 = empty; only with ``return_face_id=True``.
    """

    def __init__(self, depth: torch.Tensor, rgb: Optional[torch.Tensor] = None, face_id: Optional[torch.Tensor] = None):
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
        return (
            f"RenderOutput(depth={tuple(self.depth.shape)}, rgb={self.rgb is not None}, "
            f"face_id={self.face_id is not None}, device={self.depth.device})"
        )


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


def first_device(*xs) -> torch.device:
    for x in xs:
        if isinstance(x, torch.Tensor):
            return x.device
    return torch.device("cpu")


def to_tensor(x, dtype, device, name: str) -> torch.Tensor:
    try:
        if isinstance(x, torch.Tensor):
            return x.to(device=device, dtype=dtype)
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise BopInputError(f"render_mesh: field '{name}' cannot be converted to a tensor ({exc})") from None


def host_array(x, name: str) -> np.ndarray:
    """A small array (pose, intrinsics) as float64 numpy, for checks on the host."""
    try:
        if isinstance(x, torch.Tensor):
            return x.detach().to("cpu", torch.float64).numpy()
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise BopInputError(f"render_mesh: field '{name}' cannot be converted to an array ({exc})") from None


def check_shape(x: torch.Tensor, shape: Sequence[Optional[int]], name: str) -> None:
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
        isinstance(x, torch.Tensor) and x.dtype == torch.uint8
    )


def prepare_mesh(
    vertices, faces, *, vertex_colors=None, uv=None, texture=None, device=None, dtype: Optional[torch.dtype] = None
) -> PreparedMesh:
    """Validate and convert a mesh once (for rendering it many times, e.g. in VSD).

    vertices (V,3) mm; faces (F,3) int; vertex_colors (V,3) in [0,1] (uint8 0..255 accepted);
    uv (V,2) + texture (Ht,Wt,3) uint8 (used when vertex_colors is None). device: default the
    device of the first tensor input, else CPU. dtype: float32 or float64 (default float64 when the
    vertices are float64, else float32). Raises BopInputError naming the bad field.
    """
    dev = torch.device(device) if device is not None else first_device(vertices, faces)
    dt = dtype if dtype is not None else _default_dtype(vertices)
    if dt not in (torch.float32, torch.float64):
        raise BopInputError(f"render_mesh: dtype must be float32 or float64, got {dt}")
    verts = to_tensor(vertices, dt, dev, "vertices")
    check_shape(verts, (None, 3), "vertices")
    if not bool(torch.isfinite(verts).all()):
        raise BopInputError("render_mesh: field 'vertices' has NaN or inf")
    if isinstance(faces, (torch.Tensor, np.ndarray)) and (
        faces.dtype.is_floating_point if isinstance(faces, torch.Tensor) else faces.dtype.kind == "f"
    ):
        raise BopInputError("render_mesh: field 'faces' must hold integers")
    fcs = to_tensor(faces, torch.int64, dev, "faces")
    if fcs.numel() == 0:
        fcs = fcs.reshape(0, 3)
    check_shape(fcs, (None, 3), "faces")
    nV = verts.shape[0]
    if fcs.numel() and (int(fcs.min()) < 0 or int(fcs.max()) >= nV):
        raise BopInputError(f"render_mesh: field 'faces' indexes vertices outside 0..{nV - 1}")
    colors = uvt = tex = None
    if vertex_colors is not None:
        colors = to_tensor(vertex_colors, dt, dev, "vertex_colors")
        check_shape(colors, (nV, 3), "vertex_colors")
        if _is_uint8(vertex_colors):
            colors = colors / 255.0
    elif texture is not None or uv is not None:
        if texture is None or uv is None:
            raise BopInputError("render_mesh: texturing needs both 'uv' and 'texture'")
        uvt = to_tensor(uv, dt, dev, "uv")
        check_shape(uvt, (nV, 2), "uv")
        tex = to_tensor(texture, dt, dev, "texture")
        if tex.dim() == 2:
            tex = tex[..., None].expand(-1, -1, 3)
        check_shape(tex, (None, None, 3), "texture")
        if _is_uint8(texture) or float(tex.max()) > 1.0:
            tex = tex / 255.0
    return PreparedMesh(verts, fcs.t().contiguous(), colors, uvt, tex)
