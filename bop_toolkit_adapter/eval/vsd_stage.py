"""VSD of the pairs (the toolkit's ``pose_error.vsd``, bop19 visibility, step cost; the definitions
are in :mod:`..metrics.vsd`), rendered in blocks of images and per object.

Per block and object: the GT instances are rendered (or taken from :data:`GT_RENDER_CACHE`) and
the estimates are rendered, each only inside its projected box, in depth (mm) as the toolkit's
renderer gives it (pixel convention ``pixel_offset=0.5``, 1/256-px vertex snapping, 16-bit depth
buffer; see :func:`render_crops`); an estimate identical to its GT reuses the GT
render, and an estimate whose VSD provably exceeds every threshold is not rendered
(:func:`hopeless_pairs`, error 1). Every pair is then evaluated on the union of its two boxes.
Each pair's errors depend on that pair only (windows are cropped per pair, the renders are
bit-identical whatever the batch), which is what makes a split by image exact.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict, defaultdict
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from bop_oneviewall.render import DEFAULT_NEAR_MM, render_mesh
from bop_oneviewall.render.mesh import PreparedMesh, prepare_mesh
from bop_oneviewall.render.raster import face_planes

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..metrics.vsd import (
    aabb_corners,
    back_face_signs,
    clip_planes,
    crop_windows,
    depth_buffer_16,
    hull_points,
    local_window,
    projected_bboxes,
    union_boxes,
    vsd_from_distances,
)
from .constants import VSD_TAUS
from .selection import Pairs

RENDER_BBOX = True  # render only inside each pose's projected box (a speed hint: the result is the same)
SKIP_HOPELESS = True  # skip the renders of estimates whose VSD provably exceeds every threshold
# closed models: back faces are never the nearest surface, so they are dropped before rasterising
# (the same renders for about half the work; open models are rendered with all faces)
CULL_BACK_FACES = True
RENDER_CHUNK = 16  # poses per render call (bounds the (B, h, w) render buffer)
# face instances per rasteriser pass: 2-10 poses of the 12k-46k-face LM-O models (~8% faster than the
# renderer's default 65536 here; the renders are the same for any value)
RENDER_FACES_PER_PASS = 1 << 17
PAIR_BATCH_PIXELS = 1_000_000  # pixels of one batch of pair windows
PAIR_BATCH_PADDING = 1.5  # a batch's padded pixels at most this many times its windows' own pixels
# Renders are computed in float64. In float32 the z-test's 1/z plane of the near-edge-on faces next
# to a silhouette is off by enough that a farther face wins there (depth too large by up to several
# mm at ~1 m, on about 1 % of the object's pixels), while the toolkit's OpenGL render gives the
# nearest face at the pixel centre: that biased VSD upwards (AR_VSD -1.4e-4 on fuzz-dense).
RENDER_DTYPE = torch.float64
# the toolkit's OpenGL (Mesa llvmpipe) rasteriser snaps vertices to 1/256 pixel before deciding
# coverage, and its depth goes through vispy's 16-bit depth buffer: both are reproduced
SUBPIXEL_BITS = 8
TOOLKIT_DEPTH_BUFFER = True


class RenderCache:
    """LRU cache of GT depth renders, cropped to their projected box, keyed by content (model file,
    pose, K, image size), so repeated evaluations in one process (several CSVs, the regression
    check) render each GT instance once. Bounded in bytes."""

    def __init__(self, max_bytes: int = 512 << 20):
        self.max_bytes = max_bytes
        self.bytes = 0
        self.items: "OrderedDict[tuple, tuple[torch.Tensor, torch.Tensor]]" = OrderedDict()

    @staticmethod
    def key(model_path, R, t, K, H, W) -> tuple:
        return (
            str(model_path),
            np.asarray(R, np.float64).tobytes(),
            np.asarray(t, np.float64).tobytes(),
            np.asarray(K, np.float64).tobytes(),
            int(H),
            int(W),
        )

    def get(self, key):
        v = self.items.get(key)
        if v is not None:
            self.items.move_to_end(key)
        return v

    def put(self, key, box: torch.Tensor, crop: torch.Tensor) -> None:
        if key in self.items:
            return
        self.items[key] = (box.cpu(), crop.cpu())
        self.bytes += crop.numel() * crop.element_size()
        while self.bytes > self.max_bytes and len(self.items) > 1:
            _, (_, c) = self.items.popitem(last=False)
            self.bytes -= c.numel() * c.element_size()

    def clear(self) -> None:
        self.items.clear()
        self.bytes = 0


GT_RENDER_CACHE = RenderCache()
_HULLS: dict[str, np.ndarray] = {}
_CULL_SIGNS: dict[str, np.ndarray | None] = {}


@dataclass
class _Object:
    """One object's model on the device, for rendering."""

    path: str
    verts: torch.Tensor
    faces: torch.Tensor
    hull: torch.Tensor
    corners: np.ndarray
    diameter: float
    planes: tuple | None = None  # face planes for back-face culling (closed models), or None
    mesh: PreparedMesh | None = None  # verts and faces prepared for render_mesh once


# the _Object of each model file (as it is on disk: path, mtime, size), device and render setting, kept
# for the life of the process: an eval worker scores several parts of the images, each needs every object
_OBJECTS: dict[tuple, _Object] = {}


def _object(dataset: BopDataset, obj_id: int, device) -> _Object:
    path = str(dataset.models_dir(True) / f"obj_{obj_id:06d}.ply")
    try:
        st = os.stat(path)
    except OSError:  # no such file (the dataset's reader says so): nothing cached
        return _build_object(dataset, obj_id, path, device)
    dev = str(torch.device(device) if device is not None else torch.device("cpu"))
    key = (path, st.st_mtime_ns, st.st_size, dev, CULL_BACK_FACES, RENDER_DTYPE)
    obj = _OBJECTS.get(key)
    if obj is None or obj.diameter != float(dataset.models_info[obj_id].diameter):
        obj = _OBJECTS[key] = _build_object(dataset, obj_id, path, device)
    return obj


def warm_objects(dataset: BopDataset, obj_ids, device) -> None:
    """Build the render data of the objects ``obj_ids`` now, e.g. in the eval's parent process before it
    forks its workers, which then share it instead of each building it (hulls, back-face signs, face
    planes: ~0.1 s per LM-O model). An object that cannot be built is skipped: the scorer meets the
    same problem in its own order and reports it as it always did."""
    for obj_id in obj_ids:
        try:
            _object(dataset, int(obj_id), device)
        except Exception:  # noqa: BLE001 - reported by the scorer itself, in its order
            continue


def _build_object(dataset: BopDataset, obj_id: int, path: str, device) -> _Object:
    model = dataset.model(obj_id, eval_models=True)
    if path not in _HULLS:
        _HULLS[path] = hull_points(model.vertices)
        _CULL_SIGNS[path] = back_face_signs(model.vertices, model.faces)
    verts = torch.as_tensor(model.vertices, dtype=RENDER_DTYPE, device=device)
    faces = torch.as_tensor(model.faces, device=device)
    sign = _CULL_SIGNS[path] if CULL_BACK_FACES else None
    return _Object(
        path,
        verts,
        faces,
        torch.as_tensor(_HULLS[path], device=device),
        aabb_corners(model.vertices),
        float(dataset.models_info[obj_id].diameter),
        None if sign is None else face_planes(verts.t(), faces.t().contiguous(), torch.as_tensor(sign)),
        prepare_mesh(verts, faces, device=verts.device, dtype=RENDER_DTYPE),
    )


@dataclass
class _Block:
    """Test depth (n, H, W) mm and intrinsics of a block of images."""

    depth: torch.Tensor
    K: torch.Tensor  # (n, 3, 3) float64
    K_np: np.ndarray
    index: dict


def _load_block(dataset: BopDataset, block: list[tuple[int, int]], device) -> _Block:
    W, H = dataset.params.im_size
    depth, Ks = [], []
    for s, i in block:
        sc = dataset.scene(s)
        d = sc.depth_mm(i)
        if d.shape != (H, W):
            raise BopInputError(
                f"depth image {i} is {d.shape[1]}x{d.shape[0]}, dataset image size {W}x{H}", sc.dir / "depth"
            )
        depth.append(d)
        Ks.append(sc.K(i))
    K_np = np.stack(Ks)
    return _Block(
        torch.as_tensor(np.stack(depth), device=device),
        torch.as_tensor(K_np, dtype=torch.float64, device=device),
        K_np,
        {key: n for n, key in enumerate(block)},
    )


def render_crops(obj: _Object, Rs, ts, K: torch.Tensor, H: int, W: int):
    """Depth renders (mm) of poses inside their projected boxes -> (crops (B, h, w) float64, boxes (B, 4)),
    rasterised in :data:`RENDER_DTYPE` (float64: the nearest face wins at every pixel centre), with the
    vertices snapped to the toolkit rasteriser's 1/256-pixel grid and the depth passed through its
    16-bit depth buffer (:func:`~..metrics.vsd.depth_buffer_16`), so that masks and depths are the
    toolkit's (renderer_vispy with Mesa llvmpipe).

    The near plane is put below the nearest vertex (the toolkit's clip volume starts at the model box),
    so nothing of a pose in front of the camera is clipped however close it is."""
    dev = obj.verts.device
    R_t = torch.as_tensor(np.asarray(Rs), dtype=torch.float64, device=dev).reshape(-1, 3, 3)
    t_t = torch.as_tensor(np.asarray(ts), dtype=torch.float64, device=dev).reshape(-1, 3)
    boxes = projected_bboxes(obj.hull, R_t, t_t, K, H, W)
    zmin = (np.einsum("nj,cj->nc", R_t[:, 2].cpu().numpy(), obj.corners) + t_t[:, 2:3].cpu().numpy()).min(1)
    crops = []
    for s in range(0, len(R_t), RENDER_CHUNK):
        sl = slice(s, s + RENDER_CHUNK)
        near = float(min(DEFAULT_NEAR_MM, 0.5 * zmin[sl].min())) if zmin[sl].min() > 0 else DEFAULT_NEAR_MM
        rend = render_mesh(
            obj.mesh if obj.mesh is not None else obj.verts,
            obj.faces,
            K[sl],
            R_t[sl].to(RENDER_DTYPE),
            t_t[sl].to(RENDER_DTYPE),
            H,
            W,
            pixel_offset=0.5,
            bbox=boxes[sl] if RENDER_BBOX else None,
            near=near,
            dtype=RENDER_DTYPE,
            subpixel_bits=SUBPIXEL_BITS,
            cull_planes=obj.planes,
            crop_to_bbox=RENDER_BBOX,
            max_faces_per_chunk=RENDER_FACES_PER_PASS,
        ).depth
        crop = rend.to(torch.float64)
        if not RENDER_BBOX:
            crop = crop_windows(crop, torch.arange(rend.shape[0], device=dev), boxes[sl])
        if TOOLKIT_DEPTH_BUFFER:  # on the crops only (0 stays 0): the full images cost 10x more
            crop = depth_buffer_16(crop, *clip_planes(obj.corners, R_t[sl].cpu().numpy(), t_t[sl].cpu().numpy()))
        crops.append(crop)
    return _stack_crops(crops, dev), boxes


def _stack_crops(crops: list[torch.Tensor], device) -> torch.Tensor:
    """Stack (b_i, h_i, w_i) or (h, w) crops into (B, hmax, wmax), zero-padded."""
    crops = [c[None] if c.dim() == 2 else c for c in crops]
    h = max([c.shape[1] for c in crops] + [1])
    w = max([c.shape[2] for c in crops] + [1])
    out = torch.zeros((sum(c.shape[0] for c in crops), h, w), dtype=torch.float64, device=device)
    n = 0
    for c in crops:
        out[n : n + c.shape[0], : c.shape[1], : c.shape[2]] = c.to(device)
        n += c.shape[0]
    return out


def _gt_sources(obj: _Object, pairs: Pairs, po: np.ndarray, im_of: np.ndarray, blk: _Block, H: int, W: int):
    """GT renders of the pairs ``po`` (unique instances; cached or rendered now) ->
    (crops (U, h, w), boxes (U, 4), first pair of each instance (U,), instance of each pair (len(po),))."""
    keys = [(int(pairs.scene[p]), int(pairs.im[p]), int(pairs.gt_id[p])) for p in po]
    uniq = {k: n for n, k in enumerate(dict.fromkeys(keys))}
    gt_inv = np.array([uniq[k] for k in keys], dtype=np.int64)
    first = np.zeros(len(uniq), dtype=np.int64)
    first[gt_inv[::-1]] = np.arange(len(po))[::-1]
    ckeys = [GT_RENDER_CACHE.key(obj.path, pairs.R_g[po[f]], pairs.t_g[po[f]], blk.K_np[im_of[f]], H, W) for f in first]
    cached = [GT_RENDER_CACHE.get(k) for k in ckeys]
    todo = [n for n, c in enumerate(cached) if c is None]
    if todo:
        fg = first[todo]
        crops, boxes = render_crops(obj, pairs.R_g[po[fg]], pairs.t_g[po[fg]], blk.K[_idx(im_of[fg], blk)], H, W)
        for j, n in enumerate(todo):
            bx = boxes[j]
            c = crops[j, : int(bx[3] - bx[1]), : int(bx[2] - bx[0])].clone()
            GT_RENDER_CACHE.put(ckeys[n], bx, c)
            cached[n] = (bx.cpu(), c.cpu())
    dev = obj.verts.device
    return _stack_crops([c for _, c in cached], dev), torch.stack([b for b, _ in cached]).to(dev), first, gt_inv


def _idx(a: np.ndarray, blk: _Block) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.int64), device=blk.K.device)


def hopeless_pairs(
    gt_crops, gt_boxes, first_gt, gt_inv, blk: _Block, im_of, obj: _Object, R_e, t_e, delta: float, H: int, W: int
) -> np.ndarray:
    """(P,) bool: pairs whose VSD exceeds 0.55 for every tau, proven without rendering the estimate.

    The intersection of the two visible masks lies inside the GT's visible mask and inside the
    estimate's projected box, and the union contains the GT's visible mask, so
    VSD >= 1 - |visib_gt in box_est| / |visib_gt| (and VSD = 1 when visib_gt is empty). Such a pair
    is incorrect at every threshold (<= 0.5), exactly as if it were evaluated. The estimate's box is
    taken into the GT box's coordinates by :func:`~..metrics.vsd.local_window`, so boxes anywhere
    (outside the image, disjoint, empty) give valid, possibly empty, windows."""
    dev = gt_crops.device
    ug = _idx(im_of[first_gt], blk)
    d_test = crop_windows(blk.depth, ug, gt_boxes, shape=tuple(gt_crops.shape[1:]))
    fx, fy = pixel_rays(blk.K[ug], gt_boxes, gt_crops.shape[1], gt_crops.shape[2])
    t32 = dist(d_test, fx, fy).to(torch.float32)
    g64 = dist(gt_crops, fx, fy)
    visib = (((g64.to(torch.float32) - t32) <= delta) | (d_test == 0)) & (g64 > 0)  # (U, h, w)
    S = torch.zeros((visib.shape[0], visib.shape[1] + 1, visib.shape[2] + 1), dtype=torch.int64, device=dev)
    S[:, 1:, 1:] = visib.to(torch.int64).cumsum(1).cumsum(2)
    R = torch.as_tensor(R_e, dtype=torch.float64, device=dev)
    t = torch.as_tensor(t_e, dtype=torch.float64, device=dev)
    be = projected_bboxes(obj.hull, R, t, blk.K[_idx(im_of, blk)], H, W)
    u = torch.as_tensor(gt_inv, device=dev)
    x0, y0, x1, y1 = local_window(be, gt_boxes[u]).unbind(1)
    inside = S[u, y1, x1] - S[u, y0, x1] - S[u, y1, x0] + S[u, y0, x0]
    total = S[u, -1, -1]
    return ((total == 0) | (inside.to(torch.float64) < 0.45 * total.to(torch.float64))).cpu().numpy()


def pixel_rays(K: torch.Tensor, win: torch.Tensor, Hc: int, Wc: int):
    """Per-window (x - cx)/fx (B,1,Wc) and (y - cy)/fy (B,Hc,1), pixel x at u = x (the toolkit's
    ``misc.depth_im_to_dist_im_fast``)."""
    dev = win.device
    xs = (win[:, 0, None] + torch.arange(Wc, device=dev)[None]).to(torch.float64)
    ys = (win[:, 1, None] + torch.arange(Hc, device=dev)[None]).to(torch.float64)
    fx = (xs - K[:, 0, 2, None]) / K[:, 0, 0, None]
    fy = (ys - K[:, 1, 2, None]) / K[:, 1, 1, None]
    return fx[:, None, :], fy[:, :, None]


def dist(depth: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor) -> torch.Tensor:
    """The toolkit's depth_im_to_dist_im_fast: sqrt((fx d)^2 + (fy d)^2 + d^2) in float64 (mm)."""
    d = depth.to(torch.float64)
    return torch.sqrt((fx * d) ** 2 + (fy * d) ** 2 + d**2)


def padded_batches(win: torch.Tensor):
    """Batches of the (B, 4) windows ``win``, in order of area: yields (rows (n,) int64 numpy, h, w), h and
    w the batch's largest window height and width (>= 1), with n h w <= PAIR_BATCH_PIXELS (or n = 1)
    and n h w <= PAIR_BATCH_PADDING times the batch's own pixels (windows padded to h x w)."""
    hw = torch.stack([win[:, 3] - win[:, 1], win[:, 2] - win[:, 0]], 1).clamp_min(1).cpu().numpy()
    area = (hw[:, 0] * hw[:, 1]).tolist()
    order = np.argsort(hw[:, 0] * hw[:, 1], kind="stable")
    start = 0
    while start < len(order):
        stop = start + 1
        h, w = (int(x) for x in hw[order[start]])
        own = area[order[start]]
        while stop < len(order):
            nh, nw = max(h, int(hw[order[stop], 0])), max(w, int(hw[order[stop], 1]))
            padded = (stop - start + 1) * nh * nw
            if padded > PAIR_BATCH_PIXELS or padded > PAIR_BATCH_PADDING * (own + area[order[stop]]):
                break
            h, w, own = nh, nw, own + area[order[stop]]
            stop += 1
        yield order[start:stop], h, w
        start = stop


def _pair_errors(src, src_box, ie, ig, im, blk: _Block, delta: float, diameter: float) -> np.ndarray:
    """VSD (len(ie), n_tau) of pairs (estimate source ie, GT source ig, image im) on the union of
    their boxes, in batches (sorted by window area) bounded in padded pixels: at most
    PAIR_BATCH_PIXELS, and at most PAIR_BATCH_PADDING times the batch's own pixels (windows are padded
    to the batch's largest height and width; the padding is empty and changes no value)."""
    out = np.ones((len(ie), len(VSD_TAUS)))
    dev = src.device
    ie, ig, im_t = (torch.as_tensor(a, device=dev) for a in (ie, ig, im))
    win = union_boxes(src_box[ie], src_box[ig])
    origin = src_box[:, :2]
    for rows, _, _ in padded_batches(win):
        b = torch.as_tensor(rows, device=dev)
        wb = win[b]
        d_est = crop_windows(src, ie[b], wb, origin)
        d_gt = crop_windows(src, ig[b], wb, origin)
        d_test = crop_windows(blk.depth, im_t[b], wb)
        fx, fy = pixel_rays(blk.K[im_t[b]], wb, d_est.shape[1], d_est.shape[2])
        e = vsd_from_distances(
            dist(d_test, fx, fy), dist(d_est, fx, fy), dist(d_gt, fx, fy), delta, VSD_TAUS, np.full(len(b), diameter)
        )
        out[rows] = e.cpu().numpy()
    return out


def _object_block(
    obj: _Object, pairs: Pairs, po: np.ndarray, blk: _Block, delta: float, H: int, W: int, timings
) -> np.ndarray:
    """VSD (len(po), n_tau) of the pairs ``po`` (one object, images of one block)."""
    t1 = time.perf_counter()
    im_of = np.array([blk.index[(int(pairs.scene[p]), int(pairs.im[p]))] for p in po], dtype=np.int64)
    gt_crops, gt_boxes, first_gt, gt_inv = _gt_sources(obj, pairs, po, im_of, blk, H, W)
    out = np.ones((len(po), len(VSD_TAUS)))
    # estimates identical to their pair's GT reuse that GT render
    same = np.array(
        [np.array_equal(pairs.R_e[p], pairs.R_g[p]) and np.array_equal(pairs.t_e[p], pairs.t_g[p]) for p in po],
        dtype=bool,
    )
    need = ~same
    if need.any() and SKIP_HOPELESS:  # cannot be correct at any threshold: not rendered, error 1
        need &= ~hopeless_pairs(
            gt_crops, gt_boxes, first_gt, gt_inv, blk, im_of, obj, pairs.R_e[po], pairs.t_e[po], delta, H, W
        )
        timings["vsd_skipped_pairs"] += int((~same & ~need).sum())
    est_ids = np.unique(pairs.est[po[need]]) if need.any() else np.zeros(0, np.int64)
    est_pos = {int(e): n for n, e in enumerate(est_ids)}
    first_est = np.array([np.nonzero((pairs.est[po] == e) & need)[0][0] for e in est_ids], dtype=np.int64)
    if len(first_est):
        est_crops, est_boxes = render_crops(
            obj, pairs.R_e[po[first_est]], pairs.t_e[po[first_est]], blk.K[_idx(im_of[first_est], blk)], H, W
        )
    else:
        est_crops = torch.zeros((0, 1, 1), dtype=torch.float64, device=gt_crops.device)
        est_boxes = torch.zeros((0, 4), dtype=torch.int64, device=gt_crops.device)
    nq = est_crops.shape[0]
    src = _stack_crops([est_crops, gt_crops], gt_crops.device) if nq else gt_crops
    src_box = torch.cat([est_boxes, gt_boxes])
    ig = gt_inv + nq
    ie = np.where(need, np.array([est_pos.get(int(pairs.est[p]), 0) for p in po], dtype=np.int64), ig)
    active = np.nonzero(same | need)[0]
    timings["vsd_renders"] += time.perf_counter() - t1
    t2 = time.perf_counter()
    if len(active):
        out[active] = _pair_errors(src, src_box, ie[active], ig[active], im_of[active], blk, delta, obj.diameter)
    timings["vsd_pixels"] += time.perf_counter() - t2
    return out


def vsd_errors(
    dataset: BopDataset,
    pairs: Pairs,
    sel: np.ndarray,
    device,
    timings,
    progress: bool = False,
    images_per_block: int = 32,
) -> np.ndarray:
    """VSD errors (len(sel), n_tau) of the pairs ``sel`` (bounding-sphere projections overlap and the
    estimate is drawable), in blocks of at most ``images_per_block`` images (as many as needed, of equal
    sizes), per object. Bigger blocks give bigger render batches (32: ~6% faster than 8 on LM-O)."""
    out = np.ones((len(sel), len(VSD_TAUS)))
    if len(sel) == 0:
        return out
    W, H = dataset.params.im_size
    delta = float(dataset.params.vsd_delta_mm)
    pos_of = defaultdict(list)
    for j, p in enumerate(sel):
        pos_of[(int(pairs.scene[p]), int(pairs.im[p]))].append(j)
    images = sorted(pos_of)
    n_blocks = -(-len(images) // max(1, int(images_per_block)))
    bounds = np.linspace(0, len(images), n_blocks + 1).round().astype(int)
    blocks = [images[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    objects: dict[int, _Object] = {}
    for block in tqdm(blocks, desc="VSD", unit="block", disable=not progress, leave=False):
        t0 = time.perf_counter()
        blk = _load_block(dataset, block, device)
        js = np.concatenate([pos_of[key] for key in block])
        timings["vsd_loading"] += time.perf_counter() - t0
        for obj_id in np.unique(pairs.obj[sel[js]]):
            jo = js[pairs.obj[sel[js]] == obj_id]
            if int(obj_id) not in objects:
                objects[int(obj_id)] = _object(dataset, int(obj_id), device)
            out[jo] = _object_block(objects[int(obj_id)], pairs, sel[jo], blk, delta, H, W, timings)
    return out
