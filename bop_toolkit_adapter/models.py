"""Object models of a BOP dataset: the PLY meshes (mm, vertex order kept) and models_info.json
(diameters, symmetries)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .bop_files import as_matrix, read_json
from .errors import BopInputError

__all__ = ["ObjectModel", "ModelInfo", "load_ply", "read_models_info", "load_model_cached"]


@dataclass
class ObjectModel:
    """A mesh in the model frame, millimetres. ``colors`` are per-vertex RGB in [0, 1] (or None);
    ``uv`` and ``texture`` (H x W x 3 uint8) when the PLY is textured."""

    obj_id: int
    vertices: np.ndarray  # (V, 3) float32, mm
    faces: np.ndarray  # (F, 3) int64
    normals: np.ndarray | None = None  # (V, 3)
    colors: np.ndarray | None = None  # (V, 3) float32 in [0, 1]
    uv: np.ndarray | None = None  # (V, 2)
    texture: np.ndarray | None = None  # (H, W, 3) uint8


def load_ply(path: Path, obj_id: int = 0) -> ObjectModel:
    """Load a BOP PLY model (binary or ASCII) with trimesh, keeping the vertex order (no merging),
    which the ADD error relies on."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise BopInputError("model not found", path)
    try:
        mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    except Exception as exc:
        raise BopInputError(f"cannot read PLY model ({exc})", path) from None
    verts = np.asarray(mesh.vertices, dtype=np.float32)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) == 0:
        raise BopInputError("model has no vertices", path)
    colors = uv = texture = None
    visual = getattr(mesh, "visual", None)
    if visual is not None:
        kind = getattr(visual, "kind", None)
        if kind == "vertex":
            vc = np.asarray(visual.vertex_colors)
            if vc.shape[0] == len(verts):
                colors = vc[:, :3].astype(np.float32) / 255.0
        elif kind == "texture":
            if getattr(visual, "uv", None) is not None:
                uv = np.asarray(visual.uv, dtype=np.float32)
            img = getattr(getattr(visual, "material", None), "image", None)
            if img is not None:
                texture = np.asarray(img.convert("RGB"))
    normals = None
    if "vertex_normals" in mesh._cache or getattr(mesh, "_vertex_normals", None) is not None:
        normals = np.asarray(mesh.vertex_normals, dtype=np.float32)
    return ObjectModel(obj_id, verts, faces, normals, colors, uv, texture)


@dataclass(frozen=True)
class ModelInfo:
    """models_info.json entry: diameter (mm) and the raw symmetry annotations."""

    obj_id: int
    diameter: float
    extent: tuple[float, float, float] | None
    symmetries_discrete: tuple[np.ndarray, ...] = ()  # each 4x4, t in mm
    symmetries_continuous: tuple[dict, ...] = ()  # {"axis": (3,), "offset": (3,) mm}

    @property
    def is_symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)


def read_models_info(path: Path) -> dict[int, ModelInfo]:
    data = read_json(path)
    if not isinstance(data, dict):
        raise BopInputError("expected an object {obj_id: info}", path)
    out = {}
    for key, d in data.items():
        try:
            obj_id = int(key)
            diameter = float(d["diameter"])
        except (KeyError, TypeError, ValueError):
            raise BopInputError(f"object '{key}': missing or bad 'diameter'", path) from None
        extent = None
        if all(k in d for k in ("size_x", "size_y", "size_z")):
            extent = (float(d["size_x"]), float(d["size_y"]), float(d["size_z"]))
        disc = tuple(as_matrix(s, (4, 4), path, f"{key}.symmetries_discrete") for s in d.get("symmetries_discrete", []))
        cont = []
        for s in d.get("symmetries_continuous", []):
            try:
                cont.append(
                    {
                        "axis": np.asarray(s["axis"], float).reshape(3),
                        "offset": np.asarray(s.get("offset", [0, 0, 0]), float).reshape(3),
                    }
                )
            except (KeyError, TypeError, ValueError):
                raise BopInputError(f"object '{key}': bad symmetries_continuous entry", path) from None
        out[obj_id] = ModelInfo(obj_id, diameter, extent, disc, tuple(cont))
    return out


@lru_cache(maxsize=64)
def load_model_cached(path: str, obj_id: int) -> ObjectModel:
    return load_ply(Path(path), obj_id)
