"""Visible Surface Discrepancy (VSD), the BOP toolkit's ``pose_error.vsd`` in bop19 mode, batched.

Definitions (all lengths mm):

- distance maps: ``dist = depth * sqrt(((x - cx)/fx)^2 + ((y - cy)/fy)^2 + 1)`` with the pixel at
  u = x (the toolkit's ``depth_im_to_dist_im_fast``), for the test depth and the two renders;
- renders sample pixel x at u = x + 0.5 (the toolkit's OpenGL renderer): ``render_mesh(...,
  pixel_offset=0.5)``, in float64, with the vertices snapped to 1/256 pixel (``subpixel_bits=8``, Mesa
  llvmpipe's fixed-point rasteriser) and the depth passed through vispy's 16-bit depth buffer between
  the model box's near and far planes (:func:`depth_buffer_16`, :func:`clip_planes`);
- visibility (bop19): visible where d_model > 0 and (d_model - d_test <= delta or d_test == 0),
  the difference taken in float32 as the toolkit does; the estimate's mask is OR-ed with
  (GT-visible and d_est > 0);
- error for tau: (#(intersection with |d_est - d_gt| / diameter >= tau) + #union - #intersection)
  / #union, 1 when the union is empty.

Only the union of the two poses' projected bounding boxes matters (outside it both renders are
empty), so every pair is evaluated on that window, windows padded to a common size per batch.

Papers: VSD, T. Hodaň, J. Matas, Š. Obdržálek, "On Evaluation of 6D Object Pose Estimation", ECCV
Workshops 2016 (its first form), and T. Hodaň, F. Michel et al., "BOP: Benchmark for 6D Object Pose
Estimation", ECCV 2018 (the form with the visibility and tau used here, bop19 mode as in T. Hodaň,
M. Sundermeyer et al., "BOP Challenge 2020 on 6D Object Localization", ECCV Workshops 2020).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError


def distance_factor(K, height: int, width: int, device=None) -> torch.Tensor:
    """(H, W) float64 factor f with dist = depth * f; pixel x at u = x (the toolkit's
    ``misc.depth_im_to_dist_im_fast``)."""
    K = torch.as_tensor(np.asarray(K), dtype=torch.float64, device=device)
    xs = torch.arange(width, dtype=torch.float64, device=device)
    ys = torch.arange(height, dtype=torch.float64, device=device)
    px = (xs - K[0, 2]) / K[0, 0]
    py = (ys - K[1, 2]) / K[1, 1]
    return torch.sqrt(py[:, None] ** 2 + px[None, :] ** 2 + 1.0)


def depth_to_dist(depth, factor: torch.Tensor) -> torch.Tensor:
    """Depth (..., H, W) mm -> distance to the camera centre (float64), 0 stays 0."""
    d = torch.as_tensor(depth).to(device=factor.device, dtype=torch.float64)
    return d * factor


def hull_points(pts) -> np.ndarray:
    """Vertices of the convex hull of ``pts`` (V, 3): their projections have the same bounding box
    as all points' (perspective projection keeps convexity in front of the camera)."""
    p = np.asarray(pts, dtype=np.float64)
    if len(p) < 8:
        return p
    try:
        return p[np.unique(ConvexHull(p).vertices)]
    except QhullError:  # degenerate (flat) point sets: keep them all
        return p


def projected_bboxes(pts, R, t, K, height: int, width: int, margin: int = 2) -> torch.Tensor:
    """(B, 4) int64 half-open pixel windows (x0, y0, x1, y1) that contain every pixel the model can
    cover under each pose (bounding box of the projected vertices, widened by ``margin``, clipped to
    the image). A pose with a vertex at z <= 0 gets the whole image."""
    dev = R.device
    pts = torch.as_tensor(pts) if not isinstance(pts, torch.Tensor) else pts
    P = pts.to(dev, torch.float64) @ R.to(torch.float64).transpose(1, 2) + t.to(torch.float64)[:, None]
    K = torch.as_tensor(np.asarray(K) if not isinstance(K, torch.Tensor) else K, dtype=torch.float64, device=dev)
    K = K.reshape(-1, 3, 3).expand(P.shape[0], 3, 3)
    z = P[..., 2]
    zs = torch.where(z > 0, z, torch.ones_like(z))
    u = (K[:, 0, 0, None] * P[..., 0] + K[:, 0, 1, None] * P[..., 1]) / zs + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * P[..., 1] / zs + K[:, 1, 2, None]
    lo_u, hi_u = u.amin(-1), u.amax(-1)
    lo_v, hi_v = v.amin(-1), v.amax(-1)
    box = torch.stack(
        [
            torch.floor(lo_u) - margin,
            torch.floor(lo_v) - margin,
            torch.ceil(hi_u) + 1 + margin,
            torch.ceil(hi_v) + 1 + margin,
        ],
        -1,
    )
    box = box.clamp(-1e6, 1e6).to(torch.int64)
    full = torch.tensor([0, 0, width, height], dtype=torch.int64, device=dev).expand_as(box)
    box = torch.where((z <= 0).any(-1, keepdim=True), full, box)
    box[:, 0].clamp_(0, width)
    box[:, 2].clamp_(0, width)
    box[:, 1].clamp_(0, height)
    box[:, 3].clamp_(0, height)
    box[:, 2] = torch.maximum(box[:, 2], box[:, 0])
    box[:, 3] = torch.maximum(box[:, 3], box[:, 1])
    return box


def union_boxes(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Smallest half-open window containing both (B, 4) windows (an empty one is ignored)."""
    ea = (a[:, 2] <= a[:, 0]) | (a[:, 3] <= a[:, 1])
    eb = (b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1])
    u = torch.stack(
        [
            torch.minimum(a[:, 0], b[:, 0]),
            torch.minimum(a[:, 1], b[:, 1]),
            torch.maximum(a[:, 2], b[:, 2]),
            torch.maximum(a[:, 3], b[:, 3]),
        ],
        -1,
    )
    u = torch.where(ea[:, None], b, u)
    return torch.where((eb & ~ea)[:, None], a, u)


def crop_windows(
    images: torch.Tensor,
    index: torch.Tensor,
    win: torch.Tensor,
    origin: torch.Tensor | None = None,
    shape: tuple[int, int] | None = None,
) -> torch.Tensor:
    """Gather windows from a stack of images, padded with 0.

    :param images: (N, h, w) source images; pixel (y, x) of the source is image pixel
        (y + origin_y, x + origin_x) (origin (N, 2) = (x, y); default 0).
    :param index: (B,) which source each window reads.
    :param win: (B, 4) windows (x0, y0, x1, y1) in image pixels.
    :param shape: (Hc, Wc) of the output (default: the largest window).
    :return: (B, Hc, Wc); pixels outside the window or outside the source are 0.
    """
    dev = images.device
    hw = (win[:, 3] - win[:, 1], win[:, 2] - win[:, 0])
    Hc, Wc = shape if shape is not None else (int(hw[0].max()), int(hw[1].max()))
    Hc, Wc = max(Hc, 1), max(Wc, 1)
    yy = win[:, 1, None] + torch.arange(Hc, device=dev)[None]  # (B, Hc)
    xx = win[:, 0, None] + torch.arange(Wc, device=dev)[None]
    ok_y = yy < win[:, 3, None]
    ok_x = xx < win[:, 2, None]
    if origin is not None:
        yy = yy - origin[index, 1, None]
        xx = xx - origin[index, 0, None]
    h, w = images.shape[1], images.shape[2]
    ok_y = ok_y & (yy >= 0) & (yy < h)
    ok_x = ok_x & (xx >= 0) & (xx < w)
    vals = images[index[:, None, None], yy.clamp(0, h - 1)[:, :, None], xx.clamp(0, w - 1)[:, None, :]]
    ok = ok_y[:, :, None] & ok_x[:, None, :]
    return torch.where(ok, vals, torch.zeros((), dtype=vals.dtype, device=dev))


def vsd_from_distances(
    dist_test: torch.Tensor, dist_est: torch.Tensor, dist_gt: torch.Tensor, delta: float, taus, diameters
) -> torch.Tensor:
    """VSD for B pairs from windows of the three distance maps: the toolkit's ``pose_error.vsd`` with
    ``visibility.estimate_visib_mask_gt`` / ``estimate_visib_mask_est`` (bop19 mode) and the step cost.

    :param dist_test, dist_est, dist_gt: (B, h, w) distances in mm (0 = no data / not rendered).
    :param delta: visibility tolerance (mm). :param taus: (n_tau,) misalignment tolerances as a
        fraction of the diameter. :param diameters: (B,) mm.
    :return: (B, n_tau) float64 errors in [0, 1].
    """
    dev = dist_est.device
    taus = torch.as_tensor(np.asarray(taus, dtype=np.float64), device=dev)
    diam = torch.as_tensor(np.asarray(diameters, dtype=np.float64), device=dev).reshape(-1)
    t32 = dist_test.to(torch.float32)
    e32 = dist_est.to(torch.float32)
    g32 = dist_gt.to(torch.float32)
    no_test = dist_test == 0
    visib_gt = ((g32 - t32 <= delta) | no_test) & (dist_gt > 0)
    visib_est = (((e32 - t32 <= delta) | no_test) & (dist_est > 0)) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union = visib_gt | visib_est
    n_union = union.flatten(1).sum(-1).to(torch.float64)  # (B,)
    n_inter = inter.flatten(1).sum(-1).to(torch.float64)
    d = (dist_gt.to(torch.float64) - dist_est.to(torch.float64)).abs() / diam[:, None, None]
    # cost[b, i] = #(inter pixels with d >= tau_i): histogram of "how many taus are <= d"
    n_tau = taus.numel()
    k = torch.searchsorted(taus, d[inter], right=True)  # (#inter,) in 0..n_tau
    b_idx = inter.nonzero()[:, 0]
    hist = torch.zeros(d.shape[0] * (n_tau + 1), dtype=torch.int64, device=dev)
    hist.index_add_(0, b_idx * (n_tau + 1) + k, torch.ones_like(k))
    hist = hist.view(-1, n_tau + 1)
    # pixels with k > i satisfy d >= tau_i
    cost = hist.flip(1).cumsum(1).flip(1)[:, 1:].to(torch.float64)  # (B, n_tau)
    err = (cost + (n_union - n_inter)[:, None]) / n_union.clamp_min(1.0)[:, None]
    return torch.where((n_union > 0)[:, None], err, torch.ones_like(err))


def local_window(win: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """(B, 4) the part of window ``win`` inside ``box`` (both (B, 4) half-open, image pixels), in the
    box's own coordinates (origin at its corner): every coordinate clamped to 0..box width / height
    and x1 >= x0, y1 >= y0, so an empty or disjoint window gives an empty (never out-of-range) one."""
    w = (box[:, 2] - box[:, 0]).clamp_min(0)
    h = (box[:, 3] - box[:, 1]).clamp_min(0)
    x0 = torch.minimum((win[:, 0] - box[:, 0]).clamp_min(0), w)
    y0 = torch.minimum((win[:, 1] - box[:, 1]).clamp_min(0), h)
    x1 = torch.maximum(torch.minimum((win[:, 2] - box[:, 0]).clamp_min(0), w), x0)
    y1 = torch.maximum(torch.minimum((win[:, 3] - box[:, 1]).clamp_min(0), h), y0)
    return torch.stack([x0, y0, x1, y1], 1)


def back_face_signs(vertices, faces) -> np.ndarray | None:
    """(F,) +1 / -1 per face: the orientation that makes the mesh's faces wind counter-clockwise seen
    from outside, when the mesh is closed and orientable (every edge shared by exactly two faces,
    a consistent orientation per connected piece, non-zero volume per piece); None otherwise (then
    no face may be culled). Models with a few flipped faces (e.g. LM-O's obj 5 and 10) qualify:
    a render does not depend on the faces' winding. Seen from outside such a mesh the nearest face
    along every pixel ray is a front face, so back faces can be culled without changing a render."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    F = len(f)
    if F == 0:
        return None
    a, b = f.reshape(-1), f[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    _, inv, cnt = np.unique(lo * (int(f.max()) + 1) + hi, return_inverse=True, return_counts=True)
    if np.any(cnt != 2):
        return None
    order = np.argsort(inv, kind="stable")  # the two uses of each edge, side by side
    e1, e2 = order[0::2], order[1::2]
    f1, f2 = e1 // 3, e2 // 3
    flip = (a[e1] == a[e2]).astype(np.int64)  # same direction: the two faces' orientations disagree

    def graph(x, y, n):
        m = coo_matrix((np.ones(len(x)), (x, y)), shape=(n, n)).tocsr()
        return m + m.T

    # pieces of faces joined by agreeing edges, then a 2-colouring of the pieces along the flips
    n_same, same = connected_components(graph(f1[flip == 0], f2[flip == 0], F), directed=False)
    n_comp, comp = connected_components(graph(f1, f2, F), directed=False)
    parity = np.zeros(F, dtype=np.int64)
    if flip.any():
        s1, s2 = same[f1[flip == 1]], same[f2[flip == 1]]
        if np.any(s1 == s2):
            return None  # not orientable
        sg = graph(s1, s2, n_same)
        piece_parity = np.full(n_same, -1, dtype=np.int64)
        for root in range(n_same):
            if piece_parity[root] >= 0:
                continue
            bfs, pred = breadth_first_order(sg, root, directed=False, return_predecessors=True)
            piece_parity[root] = 0
            for node in bfs[1:].tolist():  # pieces, not faces: a handful
                piece_parity[node] = 1 - piece_parity[pred[node]]
        parity = piece_parity[same]
        if np.any((parity[f1] ^ parity[f2]) != flip):
            return None  # not orientable
    orient = 1 - 2 * parity
    det = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])) * orient
    vol = np.bincount(comp, weights=det, minlength=n_comp)
    if np.any(vol == 0):
        return None
    return orient * np.sign(vol)[comp].astype(np.int64)


def aabb_corners(vertices) -> np.ndarray:
    """(8, 3) corners of the model's axis-aligned bounding box in model space (mm)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    lo, hi = v.min(0), v.max(0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def renders_empty(corners, R, t) -> np.ndarray:
    """(N,) bool: poses the toolkit's OpenGL renderer draws nothing for.

    renderer_vispy.render_object sets the near / far clipping planes to the smallest / largest
    camera z of the model's bounding-box corners. When the nearest corner is at z <= 0 (the box
    touches or crosses the camera plane, or lies behind the camera) the clip volume keeps only
    depths >= the far plane, i.e. nothing of the model: the estimate's depth render is empty and
    its VSD is 1 (the union is the GT's visible mask, the intersection empty)."""
    c = np.asarray(corners, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    z = np.einsum("nj,cj->nc", R[:, 2, :], c) + t[:, 2:3]
    return z.min(1) <= 0


def clip_planes(corners, R, t) -> tuple[np.ndarray, np.ndarray]:
    """(N,) near and far clipping planes (mm) of the toolkit's renderer_vispy.render_object: the
    smallest / largest camera z of the model-box corners, with the pose rounded to float32 as its view
    matrix is (``np.eye(4, dtype=np.float32)`` filled with R, t), the product taken in float64."""
    c = np.asarray(corners, dtype=np.float64)
    R32 = np.asarray(R, dtype=np.float32).reshape(-1, 3, 3).astype(np.float64)
    t32 = np.asarray(t, dtype=np.float32).reshape(-1, 3).astype(np.float64)
    z = np.einsum("nj,cj->nc", R32[:, 2, :], c) + t32[:, 2:3]
    return z.min(1), z.max(1)


def depth_buffer_16(depth: torch.Tensor, near, far) -> torch.Tensor:
    """Depth (B, ...) mm as the toolkit's renderer_vispy returns it: through vispy's 16-bit depth
    renderbuffer (``GL_DEPTH_COMPONENT16``) and back.

    The window depth ``d = far / (far - near) * (1 - near / z)`` is stored as round(65535 d) and read
    back as float32 ``q / 65535``; ``_draw_depth`` turns it into ``mult / (d + addi)`` with
    ``mult = near far / (near - far)``, ``addi = far / (near - far)`` in float64 and sets the pixels
    with d == 1 (background, or a surface within half a step of the far plane) to 0. The step is
    about 1.5e-5 (far - near) z^2 / (near far) mm, ~4e-3 mm for a 270 mm deep box at 1 m.
    0 (nothing rendered) stays 0. :param near, far: (B,) clipping planes (:func:`clip_planes`)."""
    dev = depth.device
    shape = (-1,) + (1,) * (depth.dim() - 1)
    n = torch.as_tensor(np.asarray(near, dtype=np.float64), device=dev).reshape(shape)
    f = torch.as_tensor(np.asarray(far, dtype=np.float64), device=dev).reshape(shape)
    z = depth.to(torch.float64)
    d = f / (f - n) * (1.0 - n / torch.where(z > 0, z, n))
    q = torch.round(d.clamp(0.0, 1.0) * 65535.0)
    d32 = (q.to(torch.float32) / np.float32(65535.0)).to(torch.float64)
    out = ((n * f) / (n - f)) / (d32 + f / (n - f))
    return torch.where((z > 0) & (q < 65535), out, torch.zeros_like(out))
