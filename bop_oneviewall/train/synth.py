"""Training pairs synthesised with the renderer (bop_oneviewall.render.render_mesh) from any meshes.

One *sample* = one object: a reference RGB-D view (object-frame points with colours, as the
pipeline's :class:`~bop_oneviewall.reference.Reference`), a query RGB-D view at a ground-truth pose
(R*, t*) over a random textured background plane, and perturbed hypotheses (R_n, t_n) around it.
The network inputs are then built exactly as at inference (:func:`bop_oneviewall.crops.make_pair_inputs`),
so training sees the projection module's splats, not mesh renders.

Meshes: :func:`load_mesh_folder` reads every ``*.ply`` / ``*.obj`` / ``*.off`` / ``*.stl`` / ``*.glb``
below a folder (GSO or ModelNet for real training; the mini-split's generated ``models/`` for
tests); :func:`procedural_meshes` makes coloured boxes, cylinders, capsules and ellipsoids with no
file at all. Every mesh is centred on its bounding-box centre and scaled to a diameter in mm
(GSO is in metres; ModelNet has no unit), and gets smooth random vertex colours when it has none.

Everything is deterministic given the seed (one torch.Generator per sample, derived from
``(seed, index)``), so a resumed run sees the same data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..errors import BopInputError
from ..geometry import backproject, rotation_angle_deg, so3_exp
from ..reference import Reference
from ..render import render_mesh

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb", ".gltf")


@dataclass
class Mesh:
    """vertices (V,3) mm centred on the bbox centre; faces (F,3) long; colors (V,3) [0,1];
    diameter_mm: max vertex distance (approx.: bbox diagonal when V is large); name."""

    vertices: torch.Tensor
    faces: torch.Tensor
    colors: torch.Tensor
    diameter_mm: float
    name: str = ""


def _smooth_colors(v: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Smooth random colour field over vertex positions (V,3) -> (V,3) in [0.05, 0.95]."""
    scale = (v.max(0).values - v.min(0).values).norm().clamp_min(1e-6)
    freq = torch.randn(3, 6, generator=g) * 4.0 / scale  # 6 random plane waves
    phase = torch.rand(6, generator=g) * 2 * math.pi
    mix = torch.rand(6, 3, generator=g)
    base = torch.rand(3, generator=g)
    waves = torch.sin(v @ freq + phase)  # (V,6)
    col = base + (waves @ mix) / 3.0
    return col.clamp(0.05, 0.95)


def _diameter(v: torch.Tensor) -> float:
    if v.shape[0] <= 3000:
        return float(torch.cdist(v, v).max())
    return float((v.max(0).values - v.min(0).values).norm())


def normalize_mesh(
    vertices,
    faces,
    colors=None,
    *,
    diameter_mm: Optional[float] = None,
    name: str = "",
    g: Optional[torch.Generator] = None,
) -> Mesh:
    """Centre on the bbox centre, optionally rescale to ``diameter_mm``, add colours if missing."""
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.long)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise BopInputError(f"mesh {name!r}: needs (V,3) vertices and (F,3) triangle faces")
    v = v - (v.max(0).values + v.min(0).values) / 2
    d = _diameter(v)
    if diameter_mm is not None and d > 0:
        v = v * (diameter_mm / d)
        d = float(diameter_mm)
    g = g or torch.Generator().manual_seed(0)
    if colors is None:
        c = _smooth_colors(v, g)
    else:
        c = torch.as_tensor(np.asarray(colors), dtype=torch.float32)[:, :3]
        if c.max() > 1.5:
            c = c / 255.0
    return Mesh(v, f, c, d, name)


def procedural_meshes(n: int, seed: int = 0, diameter_range=(80.0, 220.0)) -> list[Mesh]:
    """n coloured primitive meshes (box / cylinder / capsule / ellipsoid, random aspect ratios)."""
    import trimesh  # lazy: a slow import, needed only to build or read meshes

    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        kind = i % 4
        a = (0.35 + 0.65 * torch.rand(3, generator=g)).tolist()
        if kind == 0:
            m = trimesh.creation.box(extents=a)
        elif kind == 1:
            m = trimesh.creation.cylinder(radius=a[0] / 2, height=a[2], sections=24)
        elif kind == 2:
            m = trimesh.creation.capsule(radius=a[0] / 3, height=a[2], count=[12, 12])
        else:
            m = trimesh.creation.icosphere(subdivisions=2)
            m.apply_scale(a)
        m = m.subdivide() if len(m.faces) < 200 else m
        d = float(diameter_range[0] + (diameter_range[1] - diameter_range[0]) * torch.rand(1, generator=g))
        out.append(normalize_mesh(m.vertices, m.faces, None, diameter_mm=d, name=f"proc{i:03d}", g=g))
    return out


def load_mesh_folder(
    folder, limit: Optional[int] = None, seed: int = 0, diameter_range=(80.0, 250.0), keep_scale: Optional[bool] = None
) -> list[Mesh]:
    """Meshes below ``folder`` (sorted paths). Units: kept when the mesh looks like mm (diameter
    10..1000) or ``keep_scale``; otherwise rescaled to a random diameter in ``diameter_range`` mm.
    Raises BopInputError when the folder holds no readable mesh."""
    import trimesh  # lazy: a slow import, needed only to build or read meshes

    folder = Path(folder)
    if not folder.is_dir():
        raise BopInputError("mesh folder does not exist", path=folder)
    paths = sorted(p for p in folder.rglob("*") if p.suffix.lower() in MESH_SUFFIXES)
    g = torch.Generator().manual_seed(seed)
    out = []
    for p in paths:
        if limit is not None and len(out) >= limit:
            break
        try:
            m = trimesh.load(p, force="mesh", process=False)
        except Exception as e:  # noqa: BLE001 - any loader error: skip with the reason kept
            raise BopInputError(f"cannot read mesh ({e})", path=p) from e
        if not hasattr(m, "faces") or len(m.faces) == 0:
            continue
        colors = None
        vc = getattr(getattr(m, "visual", None), "vertex_colors", None)
        if vc is not None and len(vc) == len(m.vertices) and np.ptp(np.asarray(vc)[:, :3]) > 0:
            colors = np.asarray(vc)[:, :3] / 255.0
        v = np.asarray(m.vertices, dtype=np.float32)
        d0 = float(np.linalg.norm(v.max(0) - v.min(0)))
        mm_like = 10.0 <= d0 <= 1000.0 if keep_scale is None else keep_scale
        d = (
            None
            if mm_like
            else float(diameter_range[0] + (diameter_range[1] - diameter_range[0]) * torch.rand(1, generator=g))
        )
        out.append(normalize_mesh(v, np.asarray(m.faces), colors, diameter_mm=d, name=p.stem, g=g))
    if not out:
        raise BopInputError(f"no readable mesh ({', '.join(MESH_SUFFIXES)}) below the folder", path=folder)
    return out


def random_rotations(n: int, g: torch.Generator) -> torch.Tensor:
    """n uniformly random rotations (n,3,3) (unit quaternions)."""
    q = torch.randn(n, 4, generator=g)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        1,
    ).reshape(n, 3, 3)


def perturb(
    R: torch.Tensor, t: torch.Tensor, n: int, g: torch.Generator, rot_deg: float, trans_frac: float, diameter_mm: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """n hypotheses around (R (3,3), t (3,)): rotation about a random axis by an angle uniform in
    [0, rot_deg] (applied on the left, camera frame), translation offset of norm uniform in
    [0, trans_frac * D] mm in a random direction."""
    axis = torch.randn(n, 3, generator=g)
    axis = axis / axis.norm(dim=1, keepdim=True)
    ang = torch.rand(n, 1, generator=g) * math.radians(rot_deg)
    dR = so3_exp(axis * ang)
    d = torch.randn(n, 3, generator=g)
    d = d / d.norm(dim=1, keepdim=True) * (torch.rand(n, 1, generator=g) * trans_frac * diameter_mm)
    return dR @ R, t[None] + d


@dataclass
class SynthConfig:
    """Image and sampling parameters (mm, px, degrees)."""

    height: int = 240
    width: int = 320
    focal_px: float = 380.0
    dist_range: tuple = (450.0, 900.0)  # object centre distance, mm
    rot_deg: float = 20.0  # max rotation perturbation of the hypotheses
    trans_frac: float = 0.10  # max translation perturbation, fraction of D
    background: bool = True
    n_reference_points: int = 2500
    mirror_fusion: str = "auto"


@dataclass
class Sample:
    """One object in one query: reference (points_obj (P,3) mm, colors (P,3), center_obj (3,), size_mm
    = D estimated from the reference as the pipeline does), query rgb (H,W,3) uint8, xyz (H,W,3) mm,
    K (3,3), GT (R_gt (3,3), t_gt (3,) mm), hypotheses R (L,3,3), t (L,3), the mesh diameter."""

    points_obj: torch.Tensor
    colors: torch.Tensor
    center_obj: torch.Tensor
    size_mm: float
    rgb: torch.Tensor
    xyz: torch.Tensor
    K: torch.Tensor
    R_gt: torch.Tensor
    t_gt: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    mesh_diameter_mm: float
    mask: Optional[torch.Tensor] = None  # (H,W) bool query object mask
    depth_mm: Optional[torch.Tensor] = None  # (H,W) query depth
    reference: object = None  # the Reference built from the reference view


def _pose_in_view(g, cfg: SynthConfig, diameter: float, K: torch.Tensor):
    R = random_rotations(1, g)[0]
    z = cfg.dist_range[0] + (cfg.dist_range[1] - cfg.dist_range[0]) * float(torch.rand(1, generator=g))
    # keep the centre well inside the image: +/- 25 % of the half-size
    u = (float(torch.rand(1, generator=g)) - 0.5) * 0.5 * cfg.width
    v = (float(torch.rand(1, generator=g)) - 0.5) * 0.5 * cfg.height
    t = torch.tensor([u * z / K[0, 0], v * z / K[1, 1], z], dtype=torch.float32)
    return R, t


def make_sample(
    mesh: Mesh,
    n_hyp: int,
    seed: int,
    cfg: SynthConfig = SynthConfig(),
    rot_deg: Optional[float] = None,
    trans_frac: Optional[float] = None,
) -> Sample:
    """Render reference + query of ``mesh`` and draw ``n_hyp`` hypotheses (deterministic in ``seed``)."""
    g = torch.Generator().manual_seed(int(seed))
    H, W = cfg.height, cfg.width
    K = torch.tensor([[cfg.focal_px, 0, (W - 1) / 2], [0, cfg.focal_px, (H - 1) / 2], [0, 0, 1]], dtype=torch.float32)
    Rr, tr = _pose_in_view(g, cfg, mesh.diameter_mm, K)
    Rq, tq = _pose_in_view(g, cfg, mesh.diameter_mm, K)
    out = render_mesh(
        mesh.vertices,
        mesh.faces,
        K,
        torch.stack([Rr, Rq]),
        torch.stack([tr, tq]),
        H,
        W,
        vertex_colors=mesh.colors,
        pixel_offset=0.0,
    )
    if int(out.mask[0].sum()) < 50 or int(out.mask[1].sum()) < 50:
        # degenerate view (object nearly out of the image): retry with another seed
        return make_sample(mesh, n_hyp, seed + 7919, cfg, rot_deg, trans_frac)
    rgb_r = (out.rgb[0] * 255).round().to(torch.uint8)
    ref = Reference.from_rgbd(rgb_r, out.depth[0], out.mask[0], K, Rr, tr)
    pts, col, _ = ref.fused(cfg.mirror_fusion)
    if pts.shape[0] > cfg.n_reference_points:
        sel = torch.randperm(pts.shape[0], generator=g)[: cfg.n_reference_points].sort().values
        pts, col = pts[sel], col[sel]
    depth_q = out.depth[1].clone()
    rgb_q = out.rgb[1].clone()
    if cfg.background:
        # textured plane behind the object (random colour blobs), filling the empty pixels
        zb = float(tq[2]) + mesh.diameter_mm * (0.6 + 2 * float(torch.rand(1, generator=g)))
        bg = torch.rand(3, H // 16 + 1, W // 16 + 1, generator=g)
        bg = torch.nn.functional.interpolate(bg[None], size=(H, W), mode="bilinear", align_corners=False)[0]
        bg = bg.permute(1, 2, 0)
        empty = ~out.mask[1]
        depth_q = torch.where(empty, torch.full_like(depth_q, zb), depth_q)
        rgb_q = torch.where(empty[..., None], bg, rgb_q)
    rgb_q = (rgb_q.clamp(0, 1) * 255).round().to(torch.uint8)
    xyz = backproject(depth_q, K)
    rd = cfg.rot_deg if rot_deg is None else rot_deg
    tf = cfg.trans_frac if trans_frac is None else trans_frac
    R, t = perturb(Rq, tq, n_hyp, g, rd, tf, mesh.diameter_mm)
    return Sample(
        pts,
        col,
        ref.center_obj,
        float(ref.size_mm),
        rgb_q,
        xyz,
        K,
        Rq,
        tq,
        R,
        t,
        mesh.diameter_mm,
        mask=out.mask[1].clone(),
        depth_mm=depth_q,
        reference=ref,
    )


def pose_errors(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor):
    """(rotation error deg (N,), translation error mm (N,)) of poses (N,3,3)/(N,3) against one GT."""
    return rotation_angle_deg(R_gt[None].expand_as(R).transpose(-1, -2) @ R), (t - t_gt[None]).norm(dim=-1)
