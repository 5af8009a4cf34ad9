"""Per-estimate pose errors with the BOP toolkit's definitions (pose_error.py), batched.

Every function takes N (estimate, GT) pose pairs of ONE object: ``R_e``, ``R_g`` (N, 3, 3),
``t_e``, ``t_g`` (N, 3) in mm, the model vertices ``pts`` (V, 3) mm, and returns (N,) errors.
Inputs may be numpy or torch; computation is float64 on the device of the inputs (or ``device``).
Symmetries are ``sym_R`` (S, 3, 3), ``sym_t`` (S, 3) mm from :mod:`.symmetries`.

- MSSD (mm): min over symmetries of max over vertices of ||(Re p + te) - (Rg (Rs p + ts) + tg)||.
- MSPD (px): the same on the 2-D projections through K (the 640/width factor is applied by the scorer).
- ADD (mm): mean ||(Re p + te) - (Rg p + tg)||;  ADI / ADD-S (mm): mean over GT-posed vertices of
  the distance to the nearest estimate-posed vertex.
- re (deg): arccos((tr(Re Rg^-1) - 1) / 2);  te (mm): ||tg - te||.
The toolkit sets MSSD / ADD / ADI to infinity when ||te - tg|| >= diameter: see :func:`spheres_overlap`.

Papers: MSSD and MSPD, T. Hodaň, M. Sundermeyer et al., "BOP Challenge 2020 on 6D Object
Localization", ECCV Workshops 2020; ADD and ADI (ADD-S), S. Hinterstoisser, V. Lepetit,
S. Ilic, S. Holzer, G. Bradski, K. Konolige, N. Navab, "Model Based Training, Detection and Pose
Estimation of Texture-Less 3D Objects in Heavily Cluttered Scenes", ACCV 2012; re / te, T. Hodaň, J.
Matas, Š. Obdržálek, "On Evaluation of 6D Object Pose Estimation", ECCV Workshops 2016.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree

from bop_oneviewall.geometry import rotation_angle_deg

# number of float64 3-vectors one chunk may hold (bounds the memory of vertices x symmetries x pairs)
CHUNK_ELEMS = 1_000_000
ADI_LEAFSIZE = 32  # k-d tree leaf size: queries ~1.2x faster than scipy's 16 on 7k-18k-vertex models (same results)


def _t(x, device=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device or x.device, dtype=torch.float64)
    return torch.as_tensor(np.asarray(x), dtype=torch.float64, device=device)


def _device(*xs, device=None):
    if device is not None:
        return torch.device(device)
    for x in xs:
        if isinstance(x, torch.Tensor):
            return x.device
    return torch.device("cpu")


def _prep(R_e, t_e, R_g, t_g, pts, device=None):
    dev = _device(R_e, t_e, R_g, t_g, pts, device=device)
    R_e, t_e, R_g, t_g, pts = (_t(v, dev) for v in (R_e, t_e, R_g, t_g, pts))
    return R_e.reshape(-1, 3, 3), t_e.reshape(-1, 3), R_g.reshape(-1, 3, 3), t_g.reshape(-1, 3), pts.reshape(-1, 3)


def _chunks(n: int, per_item: int):
    step = max(1, CHUNK_ELEMS // max(per_item, 1))
    for s in range(0, n, step):
        yield slice(s, min(n, s + step))


def spheres_overlap(t_e, t_g, diameter: float) -> torch.Tensor:
    """(N,) bool: ||te - tg|| < diameter (``spheres_overlap`` in the toolkit's scripts/eval_calc_errors.py);
    False means MSSD, ADD and ADI are infinite."""
    dev = _device(t_e, t_g)
    d = torch.linalg.norm(_t(t_e, dev).reshape(-1, 3) - _t(t_g, dev).reshape(-1, 3), dim=-1)
    return d < float(diameter)


def sphere_projections_overlap(t_e, t_g, radius) -> torch.Tensor:
    """(N,) bool, the toolkit's ``misc.overlapping_sphere_projections`` (VSD early-out): the normalised
    image-plane distance of the two centres is below radius (1/ze + 1/zg); False when a z is 0.
    ``radius`` (mm): a float or (N,)."""
    dev = _device(t_e, t_g)
    a, b = _t(t_e, dev).reshape(-1, 3), _t(t_g, dev).reshape(-1, 3)
    ok = (a[:, 2] != 0) & (b[:, 2] != 0)
    za = torch.where(ok, a[:, 2], torch.ones_like(a[:, 2]))
    zb = torch.where(ok, b[:, 2], torch.ones_like(b[:, 2]))
    pa, pb = a[:, :2] / za[:, None], b[:, :2] / zb[:, None]
    dist = torch.linalg.norm(pa - pb, dim=-1)
    r = _t(radius, dev).reshape(-1)
    return ok & (dist < r * (1.0 / za + 1.0 / zb))


def _sym_poses(Rg, tg, sR, st):
    """GT poses composed with the symmetries: (n, S, 3, 3), (n, S, 3) mm."""
    Rgs = Rg[:, None] @ sR[None]
    tgs = (Rg[:, None] @ st[None, :, :, None]).squeeze(-1) + tg[:, None, :]
    return Rgs, tgs


def mssd(R_e, t_e, R_g, t_g, pts, sym_R, sym_t, device=None) -> torch.Tensor:
    """(N,) Maximum Symmetry-aware Surface Distance in mm (no infinity rule applied here); the toolkit's
    ``pose_error.mssd`` (bop_toolkit_lib/pose_error.py).

    Computed as max_p ||(Re - Rg Rs) p + (te - Rg ts - tg)|| (one matmul per pair and symmetry)."""
    R_e, t_e, R_g, t_g, pts = _prep(R_e, t_e, R_g, t_g, pts, device)
    dev = pts.device
    sR, st = _t(sym_R, dev).reshape(-1, 3, 3), _t(sym_t, dev).reshape(-1, 3)
    n, S, V = R_e.shape[0], sR.shape[0], pts.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=dev)
    for sl in _chunks(n, S * V):
        Rgs, tgs = _sym_poses(R_g[sl], t_g[sl], sR, st)
        A = R_e[sl][:, None] - Rgs  # (n, S, 3, 3)
        b = t_e[sl][:, None] - tgs  # (n, S, 3)
        diff = pts @ A.transpose(-1, -2) + b[:, :, None, :]  # (n, S, V, 3)
        d2 = diff.square().sum(-1).amax(dim=-1)  # (n, S)
        out[sl] = d2.amin(dim=-1).sqrt()
    return out


def _project_h(pts, P, q):
    """pts (V, 3) through P (..., 3, 3) = K R and q (..., 3) = K t -> (..., V, 2) px, as the toolkit's
    ``project_pts`` (P [p; 1], divided by the third row)."""
    h = pts @ P.transpose(-1, -2) + q[..., None, :]
    return h[..., :2] / h[..., 2:3]


def mspd(R_e, t_e, R_g, t_g, K, pts, sym_R, sym_t, device=None) -> torch.Tensor:
    """(N,) Maximum Symmetry-aware Projection Distance in px (before the 640/width factor), the
    toolkit's ``pose_error.mspd`` with ``misc.project_pts`` (bop_toolkit_lib/pose_error.py, misc.py);
    ``K`` (3, 3) or (N, 3, 3)."""
    R_e, t_e, R_g, t_g, pts = _prep(R_e, t_e, R_g, t_g, pts, device)
    dev = pts.device
    K = _t(K, dev)
    K = K.reshape(1, 3, 3).expand(R_e.shape[0], 3, 3) if K.numel() == 9 else K.reshape(-1, 3, 3)
    sR, st = _t(sym_R, dev).reshape(-1, 3, 3), _t(sym_t, dev).reshape(-1, 3)
    n, S, V = R_e.shape[0], sR.shape[0], pts.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=dev)
    for sl in _chunks(n, (S + 1) * V):
        Kc = K[sl]
        pe = _project_h(pts, Kc @ R_e[sl], (Kc @ t_e[sl][..., None]).squeeze(-1))  # (n, V, 2)
        Rgs, tgs = _sym_poses(R_g[sl], t_g[sl], sR, st)
        pg = _project_h(pts, Kc[:, None] @ Rgs, (Kc[:, None] @ tgs[..., None]).squeeze(-1))  # (n, S, V, 2)
        d2 = (pe[:, None] - pg).square().sum(-1).amax(dim=-1)
        out[sl] = d2.amin(dim=-1).sqrt()
    return out


def add(R_e, t_e, R_g, t_g, pts, device=None) -> torch.Tensor:
    """(N,) ADD in mm: mean distance of corresponding vertices (the toolkit's ``pose_error.add``)."""
    R_e, t_e, R_g, t_g, pts = _prep(R_e, t_e, R_g, t_g, pts, device)
    n, V = R_e.shape[0], pts.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=pts.device)
    for sl in _chunks(n, 2 * V):
        e = pts @ R_e[sl].transpose(1, 2) + t_e[sl][:, None]
        g = pts @ R_g[sl].transpose(1, 2) + t_g[sl][:, None]
        out[sl] = torch.linalg.norm(e - g, dim=-1).mean(dim=-1)
    return out


def adi(R_e, t_e, R_g, t_g, pts, device=None, max_error_mm: float | None = None) -> torch.Tensor:
    """(N,) ADI / ADD-S in mm: mean over GT-posed vertices of the nearest estimate-posed vertex
    (the toolkit's ``pose_error.adi``).

    CPU: one exact k-d tree of the model per call, queried with the GT-posed vertices taken into each
    estimate's model frame (q = Re^T (Rg p + tg - te): the same distances, the tree built once
    instead of once per pair; the search is bounded by each point's distance to its own vertex).
    CUDA: chunked exact brute force. With ``max_error_mm``, errors proven
    to be >= it (by a bounding-sphere lower bound) are returned as +inf:
    every threshold below ``max_error_mm`` classifies them as the exact value would."""
    R_e, t_e, R_g, t_g, pts = _prep(R_e, t_e, R_g, t_g, pts, device)
    n, V = R_e.shape[0], pts.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=pts.device)
    if n == 0:
        return out
    if pts.device.type == "cpu":
        out[:] = torch.as_tensor(
            _adi_tree(R_e.numpy(), t_e.numpy(), R_g.numpy(), t_g.numpy(), pts.numpy(), max_error_mm)
        )
        return out
    est = pts @ R_e.transpose(1, 2) + t_e[:, None]  # (n, V, 3)
    gt = pts @ R_g.transpose(1, 2) + t_g[:, None]
    block = max(1, CHUNK_ELEMS // V)
    for i in range(n):  # per pair: a (block x V) distance tile at a time
        mins = torch.cat([torch.cdist(gt[i, s : s + block], est[i]).amin(dim=-1) for s in range(0, V, block)])
        out[i] = mins.mean()
    return out


def _adi_tree(R_e, t_e, R_g, t_g, pts, cap) -> np.ndarray:
    """ADI of n pairs on the CPU with one k-d tree of ``pts`` (model frame); see :func:`adi`."""
    # median splits and no node shrinking: a faster tree to query here (the same nearest distances)
    tree = cKDTree(pts, leafsize=ADI_LEAFSIZE, balanced_tree=False, compact_nodes=False)
    order = tree.indices  # the vertices in the tree's leaf order: neighbouring queries walk the same nodes
    center = pts.mean(0)
    radius = float(np.linalg.norm(pts - center, axis=1).max())
    vals = np.empty(len(R_e))
    for i in range(len(R_e)):
        q = (pts @ R_g[i].T + (t_g[i] - t_e[i])) @ R_e[i]  # GT-posed vertices in the estimate's model frame
        if cap is not None:
            lower = np.maximum(np.linalg.norm(q - center, axis=1) - radius, 0.0).mean()
            if lower >= cap:
                vals[i] = math.inf
                continue
        # each query's own vertex bounds its nearest distance: a bounded search, exact and much faster
        # for estimates near the GT
        ub = float(np.sqrt(((q - pts) ** 2).sum(1)).max()) * (1.0 + 1e-9) + 1e-9
        d = np.empty(len(q))
        d[order] = tree.query(q[order], k=1, distance_upper_bound=ub)[0]  # queried in leaf order, kept in q's
        far = ~np.isfinite(d)
        if far.any():  # only through rounding at the bound
            d[far] = tree.query(q[far], k=1)[0]
        vals[i] = d.mean()  # summed in vertex order, as before
    return vals


def re(R_e, R_g) -> torch.Tensor:
    """(N,) rotation error in degrees, arccos((tr(Re Rg^-1) - 1) / 2) clipped to [-1, 1] (the toolkit's
    ``pose_error.re``)."""
    dev = _device(R_e, R_g)
    R_e, R_g = _t(R_e, dev).reshape(-1, 3, 3), _t(R_g, dev).reshape(-1, 3, 3)
    # the toolkit inverts R_g (not a transpose: CSV rotations are orthonormal only to ~1e-2)
    return rotation_angle_deg(R_e @ torch.linalg.inv(R_g))


def te(t_e, t_g) -> torch.Tensor:
    """(N,) translation error in mm, ||tg - te|| (the toolkit's ``pose_error.te``)."""
    dev = _device(t_e, t_g)
    return torch.linalg.norm(_t(t_g, dev).reshape(-1, 3) - _t(t_e, dev).reshape(-1, 3), dim=-1)


def with_infinity(err: torch.Tensor, overlap: torch.Tensor) -> torch.Tensor:
    """``err`` where ``overlap`` else +inf (the toolkit's rule for MSSD / ADD / ADI)."""
    return torch.where(overlap, err, torch.full_like(err, math.inf))
