"""The four mini-split object meshes (mm, vertex colours, normals, BOP symmetries), independent of
the seed: a truncated cone (continuous symmetry), a box with a ridge (Rz(180 deg) only), an L-shape and a
capsule with a box (no symmetry)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist


@dataclass
class MiniObject:
    """A generated object model, model frame in mm.

    vertices (V,3) float64 mm, faces (F,3) int64, colors (V,3) uint8, normals (V,3) unit;
    symmetries in BOP models_info format; ``rest_down`` = model-frame directions that may point
    down (towards the plane) when the object rests on it.
    """

    obj_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    symmetries_discrete: list = field(default_factory=list)  # each 4x4 row-major, flattened (16,)
    symmetries_continuous: list = field(default_factory=list)  # [{"axis": [3], "offset": [3] mm}]
    rest_down: tuple = ((0.0, 0.0, -1.0),)

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices, mm."""
        hull = self.vertices[ConvexHull(self.vertices).vertices]
        return float(pdist(hull).max())


def _concat(parts):
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(np.asarray(v, np.float64))
        faces.append(np.asarray(f, np.int64) + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _box(extents, center=(0.0, 0.0, 0.0)):
    m = trimesh.creation.box(extents=extents)
    return np.asarray(m.vertices) + np.asarray(center, float), np.asarray(m.faces)


def _frustum(r_bottom, r_top, height, sections=48, rings=12):
    """Closed truncated cone along z, z in [-h/2, h/2], outward-facing triangles."""
    ang = 2 * np.pi * np.arange(sections) / sections
    zs = np.linspace(-height / 2, height / 2, rings + 1)
    rs = np.linspace(r_bottom, r_top, rings + 1)
    side = np.stack(
        [
            np.repeat(rs, sections) * np.tile(np.cos(ang), rings + 1),
            np.repeat(rs, sections) * np.tile(np.sin(ang), rings + 1),
            np.repeat(zs, sections),
        ],
        1,
    )
    # caps: concentric rings towards the centre so the colour has vertices to vary on
    cap_rings = 4
    caps, cap_idx = [], []
    base = len(side)
    for z, r, sign in ((zs[0], rs[0], -1), (zs[-1], rs[-1], 1)):
        idx = []
        for k in range(1, cap_rings):
            rr = r * (1 - k / cap_rings)
            caps.append(np.stack([rr * np.cos(ang), rr * np.sin(ang), np.full(sections, z)], 1))
            idx.append(base + np.arange(sections))
            base += sections
        caps.append(np.array([[0.0, 0.0, z]]))
        idx.append(np.array([base]))
        base += 1
        cap_idx.append((idx, sign))
    verts = np.concatenate([side] + caps)
    j = np.arange(sections)
    jn = (j + 1) % sections
    faces = []
    for i in range(rings):  # side quads
        a, b = i * sections + j, i * sections + jn
        c, d = (i + 1) * sections + jn, (i + 1) * sections + j
        faces += [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    for (idx, _sign), outer in zip(cap_idx, (np.arange(sections), rings * sections + np.arange(sections))):
        ring_list = [outer] + idx[:-1]
        for r0, r1 in zip(ring_list[:-1], ring_list[1:]):
            tri1 = np.stack([r0[j], r1[j], r0[jn]], 1)
            tri2 = np.stack([r0[jn], r1[j], r1[jn]], 1)
            faces += [tri1, tri2]
        centre = idx[-1][0]
        last = ring_list[-1]
        faces.append(np.stack([last[j], np.full(sections, centre), last[jn]], 1))
    faces = np.concatenate(faces)
    # orient outwards: flip faces whose normal points towards the axis / inside
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = tri.mean(1)
    outward = c.copy()
    is_cap = np.abs(np.abs(c[:, 2]) - height / 2) < 1e-9
    outward[~is_cap, 2] = 0.0
    outward[is_cap] = [0.0, 0.0, 1.0] * np.sign(c[is_cap, 2:3])
    flip = (n * outward).sum(1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, faces


def _capsule(radius, length):
    m = trimesh.creation.capsule(height=length - 2 * radius, radius=radius, count=[24, 24])
    v = np.asarray(m.vertices, float)
    v -= (v.max(0) + v.min(0)) / 2
    return v, np.asarray(m.faces)


def _finish(obj_id, name, v, f, color_fn, max_edge=8.0, **kw) -> MiniObject:
    v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge)
    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    v = v - (v.max(0) + v.min(0)) / 2  # centre the model on its bounding box (BOP convention)
    lo, hi = v.min(0), v.max(0)
    u = (v - lo) / (hi - lo)  # normalised coordinates in [0, 1]
    col = np.clip(color_fn(v, u), 0.0, 1.0)
    colors = np.round(col * 255).astype(np.uint8)
    mesh = trimesh.Trimesh(v, f, process=False)
    normals = np.asarray(mesh.vertex_normals, np.float64)
    return MiniObject(obj_id, name, v, f, colors, normals, **kw)


def _rz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def make_objects() -> list[MiniObject]:
    """The four mini-split objects (independent of the seed)."""
    objs = []

    # 1: truncated cone, continuous symmetry about z; colour depends on z (and the radius on the caps)
    def cone_color(v, u):
        tz = u[:, 2]
        r = np.hypot(v[:, 0], v[:, 1]) / 40.0
        cap = np.abs(np.abs(v[:, 2]) - 50.0) < 1e-6
        base = np.stack([0.85 - 0.6 * tz, 0.25 + 0.5 * (0.5 + 0.5 * np.cos(6 * np.pi * tz)), 0.2 + 0.7 * tz], 1)
        capc = np.stack([0.95 - 0.5 * r, 0.9 - 0.3 * r, 0.3 + 0.2 * r], 1)
        return np.where(cap[:, None], capc, base)

    v, f = _frustum(40.0, 25.0, 100.0)
    objs.append(
        _finish(
            1,
            "cone",
            v,
            f,
            cone_color,
            max_edge=10.0,
            symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
            rest_down=((0.0, 0.0, -1.0), (0.0, 0.0, 1.0)),
        )
    )

    # 2: box with a ridge, symmetric under Rz(180) only; colour invariant under (x,y) -> (-x,-y)
    def box_color(v, u):
        xy = v[:, 0] * v[:, 1] / (60.0 * 35.0)
        return np.stack(
            [0.5 + 0.4 * np.tanh(3 * xy), 0.2 + 0.6 * u[:, 2], 0.45 + 0.35 * np.cos(4 * np.pi * v[:, 0] / 120.0)], 1
        )

    v, f = _concat([_box([120, 70, 35], [0, 0, -7.5]), _box([60, 30, 15], [0, 0, 17.5])])
    rz = np.eye(4)
    rz[:3, :3] = np.round(_rz(180.0)) + 0.0  # + 0.0: no negative zeros in the file
    objs.append(
        _finish(
            2,
            "ridge-box",
            v,
            f,
            box_color,
            symmetries_discrete=[rz.reshape(-1).tolist()],
            rest_down=((0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0)),
        )
    )

    # 3: L-shape, asymmetric; colour = position
    def l_color(v, u):
        return np.stack([0.15 + 0.75 * u[:, 0], 0.15 + 0.75 * u[:, 1], 0.2 + 0.6 * u[:, 2]], 1)

    v, f = _concat([_box([140, 40, 40], [70, 20, 0]), _box([40, 80, 40], [20, 80, 0])])
    objs.append(_finish(3, "l-shape", v, f, l_color, rest_down=((0.0, 0.0, -1.0), (0.0, 0.0, 1.0))))

    # 4: capsule with a box on its side, off-centre in z; colour = angle around the axis + height
    def caps_color(v, u):
        ang = np.arctan2(v[:, 1], v[:, 0] + 12.5)
        return np.stack([0.5 + 0.4 * np.cos(ang), 0.5 + 0.4 * np.sin(ang), 0.15 + 0.7 * u[:, 2]], 1)

    v, f = _concat([_capsule(25.0, 130.0), _box([50, 30, 30], [45, 0, 25])])
    objs.append(_finish(4, "capsule-box", v, f, caps_color, rest_down=((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))))
    return objs
