"""Object models of a BOP dataset: the PLY meshes (mm, vertex order kept) and models_info.json
(diameters, symmetries)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import BopInputError
from .bop_files import as_matrix, read_json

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


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _read_binary_ply(path: Path) -> ObjectModel | None:
    """The common BOP layout read directly with numpy (no trimesh import, ~50x faster): binary, one
    ``vertex`` element of scalar properties (x, y, z; optional normals; optional uchar red, green,
    blue[, alpha]) and one ``face`` element whose only property is a list of 3 indices. Gives what the
    trimesh path gives (same vertex order, float32 vertices, int64 faces, colours / 255, no normals);
    None for anything else (ASCII, textures, other elements, polygons), which trimesh then reads."""
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        return None
    nl = data.find(b"\n", end)
    if nl < 0:
        return None
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements = None, []
    for line in lines[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            if w and w[0] == "comment" and "texture" in line.lower():
                return None
            continue
        if w[0] == "format" and len(w) >= 2:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3:
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements:
            elements[-1][2].append(w[1:])
        else:
            return None
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    if order is None or [e[0] for e in elements] != ["vertex", "face"]:
        return None
    (_, n_v, vprops), (_, n_f, fprops) = elements
    if any(len(p) != 2 or p[0] not in _PLY_TYPES for p in vprops):
        return None
    names = [p[1] for p in vprops]
    if not {"x", "y", "z"} <= set(names) or any(k in names for k in ("s", "t", "u", "v", "texture_u", "texture_v")):
        return None
    if len(fprops) != 1 or len(fprops[0]) != 4 or fprops[0][0] != "list":
        return None
    _, count_t, index_t, list_name = fprops[0]
    if list_name not in ("vertex_indices", "vertex_index") or count_t not in _PLY_TYPES or index_t not in _PLY_TYPES:
        return None
    vdt = np.dtype([(nm, order + _PLY_TYPES[t]) for t, nm in vprops])
    fdt = np.dtype([("n", order + _PLY_TYPES[count_t]), ("i", order + _PLY_TYPES[index_t], (3,))])
    start = nl + 1
    if len(data) < start + n_v * vdt.itemsize + n_f * fdt.itemsize:
        return None
    vert = np.frombuffer(data, vdt, n_v, start)
    face = np.frombuffer(data, fdt, n_f, start + n_v * vdt.itemsize)
    if not np.all(face["n"] == 3):
        return None
    faces = face["i"].astype(np.int64)
    if n_v == 0 or (n_f and (faces.min() < 0 or faces.max() >= n_v)):
        return None
    verts = np.stack([vert["x"], vert["y"], vert["z"]], 1).astype(np.float64).astype(np.float32)
    colors = None
    if {"red", "green", "blue"} <= set(names):
        if any(vert.dtype[c] != np.dtype("u1") for c in ("red", "green", "blue")):
            return None
        colors = np.stack([vert["red"], vert["green"], vert["blue"]], 1).astype(np.float32) / 255.0
    return ObjectModel(0, verts, faces, None, colors, None, None)


def load_ply(path: Path, obj_id: int = 0) -> ObjectModel:
    """Load a BOP PLY model (binary or ASCII), keeping the vertex order (no merging), which the ADD
    error relies on: the common binary layout directly (:func:`_read_binary_ply`), anything else
    with trimesh."""
    path = Path(path)
    if not path.is_file():
        raise BopInputError("model not found", path)
    try:
        fast = _read_binary_ply(path)
    except (OSError, ValueError, TypeError):
        fast = None
    if fast is not None:
        fast.obj_id = obj_id
        return fast
    return _load_ply_trimesh(path, obj_id)


def _load_ply_trimesh(path: Path, obj_id: int = 0) -> ObjectModel:
    import trimesh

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
