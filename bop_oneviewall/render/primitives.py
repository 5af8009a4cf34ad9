"""Small vectorised building blocks of the rasteriser (:mod:`bop_oneviewall.render.raster`):
near-plane clipping, culling, chunked enumeration of candidates, bilinear texture lookup."""

from __future__ import annotations

import numpy as np
import torch


def min3(a, b, c):
    return torch.minimum(torch.minimum(a, b), c)


def max3(a, b, c):
    return torch.maximum(torch.maximum(a, b), c)


def clip_near(P0, P1, P2, n_in, near: float):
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


def take(x: torch.Tensor, dim: int, index: torch.Tensor) -> torch.Tensor:
    """``x.index_select(dim, index)``; on the CPU through numpy's ``take`` (the same values, 2-4x
    faster for the rasteriser's large gathers), else torch's (and whenever autograd tracks ``x``)."""
    if x.device.type == "cpu" and not x.requires_grad:
        return torch.from_numpy(np.take(x.numpy(), index.numpy(), axis=dim))
    return x.index_select(dim, index)


def nonzero_1d(mask: torch.Tensor) -> torch.Tensor:
    """Indices of the True entries of a 1-D bool tensor (numpy's flatnonzero on CPU: much faster)."""
    if mask.device.type == "cpu":
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return mask.nonzero().squeeze(1)


def cull(X3, Y3, win_lo, win_hi):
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


_ROT_CACHE = {}
TILE = 8  # big triangles are rasterised in tiles of TILE x TILE samples
TILE_MIN = 48  # ... from this many candidate samples on


def enumerate_candidates(counts: torch.Tensor, max_items: int):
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
        k = torch.arange(before, before + P, device=counts.device) - take(excl, 0, ti)
        yield ti, k


def rot_index(dev):
    """Index tensors [1, 2, 0] and [2, 0, 1] on ``dev`` (the edge opposite vertex i runs i+1 -> i+2),
    cached (normal tensors, also when first made in inference mode)."""
    if dev not in _ROT_CACHE:
        with torch.inference_mode(False):
            _ROT_CACHE[dev] = (torch.tensor([1, 2, 0], device=dev), torch.tensor([2, 0, 1], device=dev))
    return _ROT_CACHE[dev]


def sample_texture(tex: torch.Tensor, tc: torch.Tensor) -> torch.Tensor:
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
    return (tex[y0, x0] * (1 - ax) + tex[y0, x1] * ax) * (1 - ay) + (tex[y1, x0] * (1 - ax) + tex[y1, x1] * ax) * ay
