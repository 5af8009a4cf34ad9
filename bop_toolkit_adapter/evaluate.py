"""BOP19 scoring of a results CSV with the bundled scorers, and the ``bop-oneviewall eval`` command.

Reproduces the official toolkit (eval_bop19_pose.py with n_top = -1, visib_gt_min = -1):

- targets: ``test_targets_bop19.json``; per target (scene, image, object) the ``inst_count``
  best-scored estimates (stable sort: ties in file order); estimates of other images / objects
  are ignored; valid GTs: the ``inst_count`` most visible instances (visib_fract) of the object;
- errors (metrics.errors / metrics.vsd): VSD (delta from DatasetParams.vsd_delta_mm, taus
  0.05:0.05:0.5), MSSD (/ diameter, thresholds 0.05:0.05:0.5), MSPD (x 640 / width, thresholds
  5:5:50 px), ADD(-S) = the toolkit's ``ad`` (ADI for DatasetParams.symmetric_obj_ids, else ADD,
  threshold 0.1 x diameter); MSSD / ADD / ADI are infinite when ||te - tg|| >= diameter and VSD
  is 1 when the projected bounding spheres do not overlap;
- greedy matching by score, correct = error strictly below the threshold; recall pooled over all
  targets; AR_e = mean recall over that error's thresholds (and taus); AR = mean of the three.

Also reported: ADD(-S) AUC over 0-10 cm, per-object and per-scene breakdowns, timings.
Outputs (``out_dir``): ``scores_bop19.json``, ``summary.md``, ``per_object_recall.png``.
"""
from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .dataset import BopDataset
from .errors import BopInputError
from .metrics import errors as perr
from .metrics.matching import greedy_match, top_estimates, valid_gt_ids
from .metrics.recall import auc_recall_curve, recalls
from .metrics.symmetries import symmetry_transformations
from .metrics.vsd import aabb_corners, renders_empty, crop_windows, hull_points, local_window, projected_bboxes, union_boxes, vsd_from_distances
from bop_oneviewall.io import atomic_path, atomic_write_text

from .submission import Estimate, average_time_per_image, read_csv

# thresholds exactly as the toolkit builds them (np.arange floats, e.g. 0.15000000000000002)
VSD_TAUS = np.arange(0.05, 0.51, 0.05)
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSPD_THRESHOLDS = np.arange(5, 51, 5).astype(np.float64)
AD_THRESHOLD = 0.1
MAX_SYM_DISC_STEP = 0.01
AUC_MAX_MM = 100.0
# render only inside each pose's projected box (a speed hint: the result is the same)
_RENDER_BBOX = True
# skip the renders of estimates whose VSD provably exceeds every threshold (scores unchanged)
_SKIP_HOPELESS = True

OBJECT_NAMES = {
    "lm": {1: "ape", 2: "benchvise", 3: "bowl", 4: "camera", 5: "can", 6: "cat", 7: "cup", 8: "driller",
           9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone"},
}
OBJECT_NAMES["lmo"] = {k: v for k, v in OBJECT_NAMES["lm"].items() if k in (1, 5, 6, 8, 9, 10, 11, 12)}

ALL_ERRORS = ("vsd", "mssd", "mspd", "ad", "add", "adi")
DEFAULT_ERRORS = ("vsd", "mssd", "mspd", "ad")


@dataclass
class _Pairs:
    """All (kept estimate, valid GT) pairs, as parallel arrays (P,)."""

    group: np.ndarray  # group (target) index
    k: np.ndarray  # rank of the estimate in its group
    m: np.ndarray  # column of the GT in its group
    est: np.ndarray  # index into the estimates
    obj: np.ndarray
    scene: np.ndarray
    im: np.ndarray
    gt_id: np.ndarray
    R_e: np.ndarray  # (P,3,3)
    t_e: np.ndarray  # (P,3)
    R_g: np.ndarray
    t_g: np.ndarray


def _load_estimates(estimates_or_csv):
    if isinstance(estimates_or_csv, (str, Path)):
        return read_csv(estimates_or_csv), Path(estimates_or_csv)
    ests = [e if isinstance(e, Estimate) else Estimate(**e) for e in estimates_or_csv]
    return ests, None


def _build_groups(dataset: BopDataset, ests: list[Estimate], targets):
    """Targets -> groups with kept estimates and valid GTs; all pairs."""
    by_key: dict[tuple[int, int, int], list[int]] = defaultdict(list)
    for i, e in enumerate(ests):
        by_key[(e.scene_id, e.im_id, e.obj_id)].append(i)
    by_image: dict[tuple[int, int], dict[int, int]] = {}
    for tg in targets:
        by_image.setdefault((tg.scene_id, tg.im_id), {})[tg.obj_id] = tg.inst_count

    groups = []  # (scene, im, obj, [est idx], [gt ids], n_valid)
    pair_rows = []
    for (scene_id, im_id), inst in by_image.items():
        scene = dataset.scene(scene_id)
        gts = scene.gt.get(im_id)
        if gts is None:
            raise BopInputError(f"image {im_id} is a target but has no ground truth", scene.dir / "scene_gt.json")
        vis = []
        for g in gts:
            if g.visib_fract is None:
                raise BopInputError(f"image {im_id}, instance {g.gt_id}: missing 'visib_fract'",
                                    scene.dir / "scene_gt_info.json")
            vis.append(g.visib_fract)
        valid = valid_gt_ids([g.obj_id for g in gts], vis, inst)
        for obj_id, count in inst.items():
            gt_ids = [g for g in valid if gts[g].obj_id == obj_id]
            cand = by_key.get((scene_id, im_id, obj_id), [])
            kept = [cand[j] for j in top_estimates([ests[c].score for c in cand], count)]
            gi = len(groups)
            groups.append((scene_id, im_id, obj_id, kept, gt_ids))
            for k, ei in enumerate(kept):
                for m, g in enumerate(gt_ids):
                    pair_rows.append((gi, k, m, ei, obj_id, scene_id, im_id, g))
    P = len(pair_rows)
    a = np.array(pair_rows, dtype=np.int64).reshape(P, 8)
    R_e = np.stack([ests[i].R for i in a[:, 3]]) if P else np.zeros((0, 3, 3))
    t_e = np.stack([ests[i].t for i in a[:, 3]]) if P else np.zeros((0, 3))
    R_g = np.stack([dataset.scene(s).gt[i][g].R for s, i, g in a[:, 5:8]]) if P else np.zeros((0, 3, 3))
    t_g = np.stack([dataset.scene(s).gt[i][g].t for s, i, g in a[:, 5:8]]) if P else np.zeros((0, 3))
    pairs = _Pairs(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], a[:, 6], a[:, 7], R_e, t_e, R_g, t_g)
    return groups, pairs


class _RenderCache:
    """LRU cache of GT depth renders, cropped to their projected box, keyed by content (model file,
    pose, K, image size), so repeated evaluations (several CSVs, the regression check) render each
    GT instance once. Bounded in bytes."""

    def __init__(self, max_bytes: int = 512 << 20):
        from collections import OrderedDict

        self.max_bytes = max_bytes
        self.bytes = 0
        self.items: "OrderedDict[tuple, tuple[torch.Tensor, torch.Tensor]]" = OrderedDict()

    @staticmethod
    def key(model_path, R, t, K, H, W):
        return (str(model_path), np.asarray(R, np.float64).tobytes(), np.asarray(t, np.float64).tobytes(),
                np.asarray(K, np.float64).tobytes(), int(H), int(W))

    def get(self, key):
        v = self.items.get(key)
        if v is not None:
            self.items.move_to_end(key)
        return v

    def put(self, key, box: torch.Tensor, crop: torch.Tensor):
        if key in self.items:
            return
        self.items[key] = (box.cpu(), crop.cpu())
        self.bytes += crop.numel() * crop.element_size()
        while self.bytes > self.max_bytes and len(self.items) > 1:
            _, (_, c) = self.items.popitem(last=False)
            self.bytes -= c.numel() * c.element_size()

    def clear(self):
        self.items.clear()
        self.bytes = 0


GT_RENDER_CACHE = _RenderCache()


_HULLS: dict[str, np.ndarray] = {}


def _hull(key: str, vertices: np.ndarray) -> torch.Tensor:
    if key not in _HULLS:
        _HULLS[key] = hull_points(vertices)
    return torch.as_tensor(_HULLS[key])


def _own_crops(rend: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Crop each render (B, H, W) to its own box (B, 4) -> (B, hmax, wmax), origin = box[:, :2]."""
    return crop_windows(rend, torch.arange(rend.shape[0], device=rend.device), boxes)


def _stack_crops(crops: list[torch.Tensor], device) -> torch.Tensor:
    h = max([c.shape[0] for c in crops] + [1])
    w = max([c.shape[1] for c in crops] + [1])
    out = torch.zeros((len(crops), h, w), dtype=torch.float32, device=device)
    for i, c in enumerate(crops):
        out[i, : c.shape[0], : c.shape[1]] = c.to(device)
    return out


def _vsd_errors(dataset: BopDataset, pairs: _Pairs, sel: np.ndarray, device, timings, progress: bool,
                images_per_block: int = 8) -> np.ndarray:
    """VSD errors (len(sel), n_tau) of the pairs ``sel`` (whose bounding-sphere projections overlap).

    Per block of images and per object: render the estimates (an estimate identical to its GT
    reuses the GT render) and the GT instances not in :data:`GT_RENDER_CACHE`, each only inside
    its projected box; then evaluate every pair on the union of its two boxes, batched."""
    from bop_oneviewall.render import render_mesh

    out = np.ones((len(sel), len(VSD_TAUS)))
    if len(sel) == 0:
        return out
    W, H = dataset.params.im_size
    delta = float(dataset.params.vsd_delta_mm)
    images = sorted({(int(pairs.scene[p]), int(pairs.im[p])) for p in sel})
    pos_of = defaultdict(list)
    for j, p in enumerate(sel):
        pos_of[(int(pairs.scene[p]), int(pairs.im[p]))].append(j)
    blocks = [images[i:i + images_per_block] for i in range(0, len(images), images_per_block)]
    try:
        from tqdm import tqdm

        it = tqdm(blocks, desc="VSD", unit="block", disable=not progress, leave=False)
    except ImportError:  # pragma: no cover
        it = blocks
    for block in it:
        t0 = time.perf_counter()
        depth, Ks = [], []
        for s, i in block:
            sc = dataset.scene(s)
            d = sc.depth_mm(i)
            if d.shape != (H, W):
                raise BopInputError(f"depth image {i} is {d.shape[1]}x{d.shape[0]}, dataset image size {W}x{H}",
                                    sc.dir / "depth")
            depth.append(d)
            Ks.append(sc.K(i))
        depth_t = torch.as_tensor(np.stack(depth), device=device)  # (n, H, W) float32 mm
        K_np = np.stack(Ks)
        K_t = torch.as_tensor(K_np, dtype=torch.float64, device=device)
        img_index = {key: n for n, key in enumerate(block)}
        js = np.concatenate([pos_of[key] for key in block])
        timings["vsd_loading"] += time.perf_counter() - t0
        pj = sel[js]
        for obj_id in np.unique(pairs.obj[pj]):
            t1 = time.perf_counter()
            jo = js[pairs.obj[pj] == obj_id]
            po = sel[jo]
            model = dataset.model(int(obj_id), eval_models=True)
            model_path = dataset.models_dir(True) / f"obj_{int(obj_id):06d}.ply"
            diameter = dataset.models_info[int(obj_id)].diameter
            verts = torch.as_tensor(model.vertices, device=device)
            faces = torch.as_tensor(model.faces, device=device)
            im_of = np.array([img_index[(int(pairs.scene[p]), int(pairs.im[p]))] for p in po])
            # GT instances: from the cache or rendered now
            gt_keys = [(int(pairs.scene[p]), int(pairs.im[p]), int(pairs.gt_id[p])) for p in po]
            uniq = {k: n for n, k in enumerate(dict.fromkeys(gt_keys))}
            gt_inv = np.array([uniq[k] for k in gt_keys], dtype=np.int64)
            first_gt = np.zeros(len(uniq), dtype=np.int64)
            first_gt[gt_inv[::-1]] = np.arange(len(po))[::-1]
            ckeys = [GT_RENDER_CACHE.key(model_path, pairs.R_g[po[f]], pairs.t_g[po[f]], K_np[im_of[f]], H, W)
                     for f in first_gt]
            cached = [GT_RENDER_CACHE.get(k) for k in ckeys]
            hull = _hull(str(model_path), model.vertices)

            def render_crops(Rs, ts, ims):
                """Render poses inside their projected boxes -> (crops (B, h, w) float32, boxes (B, 4))."""
                R_t = torch.as_tensor(Rs, dtype=torch.float64, device=device).reshape(-1, 3, 3)
                t_t = torch.as_tensor(ts, dtype=torch.float64, device=device).reshape(-1, 3)
                Kp = K_t[torch.as_tensor(np.asarray(ims, dtype=np.int64), device=device)]
                boxes = projected_bboxes(hull, R_t, t_t, Kp, H, W)
                rend = render_mesh(verts, faces, Kp, R_t.to(verts.dtype), t_t.to(verts.dtype), H, W,
                                   pixel_offset=0.5, bbox=boxes if _RENDER_BBOX else None).depth
                return _own_crops(rend.to(torch.float32), boxes), boxes

            todo_gt = [n for n, c in enumerate(cached) if c is None]
            if todo_gt:
                fg = first_gt[todo_gt]
                crops, boxes = render_crops(pairs.R_g[po[fg]], pairs.t_g[po[fg]], im_of[fg])
                for n_local, n in enumerate(todo_gt):
                    bx = boxes[n_local]
                    c = crops[n_local, : int(bx[3] - bx[1]), : int(bx[2] - bx[0])].clone()
                    GT_RENDER_CACHE.put(ckeys[n], bx, c)
                    cached[n] = (bx.cpu(), c.cpu())
            gt_crops = _stack_crops([c for _, c in cached], device)
            gt_boxes = torch.stack([b for b, _ in cached]).to(device)
            # estimates identical to their pair's GT reuse that GT render
            same = np.array([np.array_equal(pairs.R_e[p], pairs.R_g[p]) and np.array_equal(pairs.t_e[p], pairs.t_g[p])
                             for p in po], dtype=bool)
            need = ~same
            if need.any() and _SKIP_HOPELESS:  # estimates that cannot be correct at any threshold: not rendered
                hopeless = _hopeless_pairs(gt_crops, gt_boxes, first_gt, gt_inv, depth_t, K_t, im_of, hull,
                                           pairs.R_e[po], pairs.t_e[po], delta, H, W, device)
                need &= ~hopeless
                skipped = ~same & ~need
                out[jo[skipped]] = 1.0
                timings["vsd_skipped_pairs"] += int(skipped.sum())
            active = np.nonzero(same | need)[0]
            est_ids = np.unique(pairs.est[po[need]]) if need.any() else np.zeros(0, np.int64)
            est_pos = {int(e): n for n, e in enumerate(est_ids)}
            first_est = np.array([np.nonzero((pairs.est[po] == e) & need)[0][0] for e in est_ids], dtype=np.int64)
            if len(first_est):
                est_crops, est_boxes = render_crops(pairs.R_e[po[first_est]], pairs.t_e[po[first_est]], im_of[first_est])
            else:
                est_crops = torch.zeros((0, 1, 1), dtype=torch.float32, device=device)
                est_boxes = torch.zeros((0, 4), dtype=torch.int64, device=device)
            # one stack of sources: estimates then GTs
            nq = est_crops.shape[0]
            hh = max(est_crops.shape[1], gt_crops.shape[1])
            ww = max(est_crops.shape[2], gt_crops.shape[2])
            src = torch.zeros((nq + gt_crops.shape[0], hh, ww), dtype=torch.float32, device=device)
            src[:nq, : est_crops.shape[1], : est_crops.shape[2]] = est_crops
            src[nq:, : gt_crops.shape[1], : gt_crops.shape[2]] = gt_crops
            src_box = torch.cat([est_boxes, gt_boxes])
            ig_np = gt_inv + nq
            ie_np = np.array([est_pos[int(pairs.est[p])] if n else 0 for p, n in zip(po, need)], dtype=np.int64)
            ie_np = np.where(need, ie_np, ig_np)
            ie_np, ig_np, im_act, jo_act = ie_np[active], ig_np[active], im_of[active], jo[active]
            timings["vsd_renders"] += time.perf_counter() - t1
            t2 = time.perf_counter()
            ie = torch.as_tensor(ie_np, device=device)
            ig = torch.as_tensor(ig_np, device=device)
            win = union_boxes(src_box[ie], src_box[ig])  # (Po, 4)
            im_t = torch.as_tensor(im_act, device=device)
            origin = src_box[:, :2]
            area = ((win[:, 2] - win[:, 0]) * (win[:, 3] - win[:, 1])).cpu().numpy()
            order = np.argsort(area, kind="stable")
            start = 0
            while start < len(order):  # batches of pairs bounded in pixels
                stop = start + 1
                while stop < len(order) and (stop - start + 1) * max(int(area[order[stop]]), 1) <= 2_000_000:
                    stop += 1
                b = torch.as_tensor(order[start:stop], device=device)
                wb = win[b]
                d_est = crop_windows(src, ie[b], wb, origin)
                d_gt = crop_windows(src, ig[b], wb, origin)
                d_test = crop_windows(depth_t, im_t[b], wb)
                fx, fy = _pixel_rays(K_t[im_t[b]], wb, d_est.shape[1], d_est.shape[2])
                e = vsd_from_distances(_dist(d_test, fx, fy), _dist(d_est, fx, fy), _dist(d_gt, fx, fy), delta,
                                       VSD_TAUS, np.full(len(b), diameter))
                out[jo_act[order[start:stop]]] = e.cpu().numpy()
                start = stop
            timings["vsd_pixels"] += time.perf_counter() - t2
    return out


def _hopeless_pairs(gt_crops, gt_boxes, first_gt, gt_inv, depth_t, K_t, im_of, hull, R_e, t_e, delta, H, W,
                   device) -> np.ndarray:
    """(P,) bool: pairs whose VSD exceeds 0.55 for every tau, proven without rendering the estimate.

    The intersection of the two visible masks lies inside the GT's visible mask and inside the
    estimate's projected box, and the union contains the GT's visible mask, so
    VSD >= 1 - |visib_gt in box_est| / |visib_gt| (and VSD = 1 when visib_gt is empty). Such a pair
    is incorrect at every threshold (<= 0.5), exactly as if it were evaluated."""
    ug = torch.as_tensor(im_of[first_gt], device=device)
    d_test = crop_windows(depth_t, ug, gt_boxes, shape=tuple(gt_crops.shape[1:]))
    fx, fy = _pixel_rays(K_t[ug], gt_boxes, gt_crops.shape[1], gt_crops.shape[2])
    t32 = _dist(d_test, fx, fy).to(torch.float32)
    g64 = _dist(gt_crops, fx, fy)
    visib = (((g64.to(torch.float32) - t32) <= delta) | (d_test == 0)) & (g64 > 0)  # (U, h, w)
    S = torch.zeros((visib.shape[0], visib.shape[1] + 1, visib.shape[2] + 1), dtype=torch.int64, device=device)
    S[:, 1:, 1:] = visib.to(torch.int64).cumsum(1).cumsum(2)
    R = torch.as_tensor(R_e, dtype=torch.float64, device=device)
    t = torch.as_tensor(t_e, dtype=torch.float64, device=device)
    be = projected_bboxes(hull, R, t, K_t[torch.as_tensor(im_of, device=device)], H, W)
    u = torch.as_tensor(gt_inv, device=device)
    bg = gt_boxes[u]
    x0, y0, x1, y1 = local_window(be, bg).unbind(1)
    inside = S[u, y1, x1] - S[u, y0, x1] - S[u, y1, x0] + S[u, y0, x0]
    total = S[u, -1, -1]
    return ((total == 0) | (inside.to(torch.float64) < 0.45 * total.to(torch.float64))).cpu().numpy()


def _pixel_rays(K: torch.Tensor, win: torch.Tensor, Hc: int, Wc: int):
    """Per-window (x - cx)/fx (B,1,Wc) and (y - cy)/fy (B,Hc,1), pixel x at u = x (toolkit)."""
    dev = win.device
    xs = (win[:, 0, None] + torch.arange(Wc, device=dev)[None]).to(torch.float64)
    ys = (win[:, 1, None] + torch.arange(Hc, device=dev)[None]).to(torch.float64)
    fx = (xs - K[:, 0, 2, None]) / K[:, 0, 0, None]
    fy = (ys - K[:, 1, 2, None]) / K[:, 1, 1, None]
    return fx[:, None, :], fy[:, :, None]


def _dist(depth: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor) -> torch.Tensor:
    """The toolkit's depth_im_to_dist_im_fast: sqrt((fx d)^2 + (fy d)^2 + d^2) in float64."""
    d = depth.to(torch.float64)
    return torch.sqrt((fx * d) ** 2 + (fy * d) ** 2 + d ** 2)


def _to_group_array(groups, pairs: _Pairs, values: np.ndarray) -> np.ndarray:
    """Scatter per-pair values (P,) or (P, C) into (G, E, M[, C]) padded with +inf."""
    G = len(groups)
    E = max([len(g[3]) for g in groups] + [1])
    M = max([len(g[4]) for g in groups] + [1])
    shape = (G, E, M) + values.shape[1:]
    arr = np.full(shape, np.inf)
    if len(pairs.group):
        arr[pairs.group, pairs.k, pairs.m] = values
    return arr


def evaluate(dataset: BopDataset, estimates_or_csv, out_dir=None, *, targets_filename: str = "test_targets_bop19.json",
             errors: Sequence[str] = DEFAULT_ERRORS, device=None, progress: bool = True,
             method: str | None = None) -> dict:
    """Score estimates (a CSV path or a list of :class:`~.submission.Estimate`) with the BOP19
    protocol; returns the scores dict (toolkit keys ``bop19_average_recall[_vsd|_mssd|_mspd]``,
    ``bop19_average_time_per_image``, plus ``add_s_0.1d``, ``add_s_auc``, ``per_object``,
    ``per_scene``, ``recalls``, counts and ``timings``) and writes the outputs to ``out_dir``."""
    unknown = set(errors) - set(ALL_ERRORS)
    if unknown:
        raise BopInputError(f"unknown error type(s) {sorted(unknown)} (known: {', '.join(ALL_ERRORS)})")
    dev = torch.device(device) if device is not None else torch.device("cpu")
    timings = defaultdict(float)
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    ests, csv_path = _load_estimates(estimates_or_csv)
    targets = dataset.targets(targets_filename)
    groups, pairs = _build_groups(dataset, ests, targets)
    W, H = dataset.params.im_size
    timings["loading"] += time.perf_counter() - t0

    n_valid = np.array([len(g[4]) for g in groups], dtype=np.int64)
    g_obj = np.array([g[2] for g in groups], dtype=np.int64)
    g_scene = np.array([g[0] for g in groups], dtype=np.int64)
    P = len(pairs.group)
    err = {}  # error type -> (P,) or (P, n_tau) raw errors (mm / px / VSD)
    objs = np.unique(pairs.obj) if P else np.array([], dtype=np.int64)
    for obj_id in objs:
        t0 = time.perf_counter()
        sel = np.nonzero(pairs.obj == obj_id)[0]
        info = dataset.models_info.get(int(obj_id))
        if info is None:
            raise BopInputError(f"object {obj_id} has no entry", dataset.models_dir(True) / "models_info.json")
        model = dataset.model(int(obj_id), eval_models=True)
        pts = torch.as_tensor(model.vertices, dtype=torch.float64, device=dev)
        sR, st = symmetry_transformations(info, MAX_SYM_DISC_STEP)
        Re = torch.as_tensor(pairs.R_e[sel], device=dev)
        te = torch.as_tensor(pairs.t_e[sel], device=dev)
        Rg = torch.as_tensor(pairs.R_g[sel], device=dev)
        tg = torch.as_tensor(pairs.t_g[sel], device=dev)
        overlap = perr.spheres_overlap(te, tg, info.diameter)
        ov = overlap.nonzero().squeeze(1)
        timings["loading"] += time.perf_counter() - t0

        def with_inf(fn, name):
            t1 = time.perf_counter()
            v = torch.full((len(sel),), math.inf, dtype=torch.float64, device=dev)
            if ov.numel():
                v[ov] = fn(Re[ov], te[ov], Rg[ov], tg[ov])
            err.setdefault(name, np.full(P, np.inf))[sel] = v.cpu().numpy()
            timings[name] += time.perf_counter() - t1

        if "mssd" in errors:
            with_inf(lambda a, b, c, d: perr.mssd(a, b, c, d, pts, sR, st), "mssd")
        if "mspd" in errors:
            t1 = time.perf_counter()
            Kp = torch.as_tensor(np.stack([dataset.scene(s).K(i) for s, i in zip(pairs.scene[sel], pairs.im[sel])]),
                                 device=dev)
            err.setdefault("mspd", np.full(P, np.inf))[sel] = perr.mspd(Re, te, Rg, tg, Kp, pts, sR, st).cpu().numpy()
            timings["mspd"] += time.perf_counter() - t1
        symmetric = int(obj_id) in dataset.params.symmetric_obj_ids
        if "ad" in errors:
            with_inf((lambda a, b, c, d: perr.adi(a, b, c, d, pts)) if symmetric else
                     (lambda a, b, c, d: perr.add(a, b, c, d, pts)), "ad")
        if "add" in errors:
            with_inf(lambda a, b, c, d: perr.add(a, b, c, d, pts), "add")
        if "adi" in errors:
            with_inf(lambda a, b, c, d: perr.adi(a, b, c, d, pts), "adi")
    if "vsd" in errors:
        # the toolkit's early-out: projected bounding spheres (radius = diameter / 2) must overlap
        radius = np.array([0.5 * dataset.models_info[int(o)].diameter for o in pairs.obj])
        ov = perr.sphere_projections_overlap(pairs.t_e, pairs.t_g, radius).numpy() if P else np.zeros(0, bool)
        for obj_id in objs:  # estimates the toolkit's renderer cannot draw: VSD 1
            so = np.nonzero(pairs.obj == obj_id)[0]
            corners = aabb_corners(dataset.model(int(obj_id), eval_models=True).vertices)
            ov[so] &= ~renders_empty(corners, pairs.R_e[so], pairs.t_e[so])
        v = np.ones((P, len(VSD_TAUS)))
        sel = np.nonzero(ov)[0]
        v[sel] = _vsd_errors(dataset, pairs, sel, dev, timings, progress)
        err["vsd"] = v

    # ---- normalisation (as eval_calc_scores) and matching
    t0 = time.perf_counter()
    diam = np.array([dataset.models_info[int(o)].diameter for o in pairs.obj], dtype=np.float64)
    result_recalls = {}
    per_obj_recall = defaultdict(dict)
    per_scene_recall = defaultdict(dict)

    def score(name, values, thresholds):
        matched = greedy_match(_to_group_array(groups, pairs, values), thresholds)
        pooled, per_o = recalls(matched, n_valid, g_obj)
        _, per_s = recalls(matched, n_valid, g_scene)
        return pooled, per_o, per_s

    ar = {}
    if "vsd" in errors:
        pooled_all, po_all, ps_all = [], defaultdict(list), defaultdict(list)
        for ti in range(len(VSD_TAUS)):
            pooled, per_o, per_s = score("vsd", err["vsd"][:, ti], VSD_THRESHOLDS)
            pooled_all.append(pooled)
            for k, v in per_o.items():
                po_all[k].append(v)
            for k, v in per_s.items():
                ps_all[k].append(v)
        rv = np.concatenate(pooled_all)
        result_recalls["vsd"] = rv
        ar["vsd"] = float(np.mean(rv))
        for k, v in po_all.items():
            per_obj_recall[k]["AR_VSD"] = float(np.mean(np.concatenate(v)))
        for k, v in ps_all.items():
            per_scene_recall[k]["AR_VSD"] = float(np.mean(np.concatenate(v)))
    for name, key, vals, th in (("mssd", "AR_MSSD", lambda: err["mssd"] / diam, MSSD_THRESHOLDS),
                                ("mspd", "AR_MSPD", lambda: (640.0 / W) * err["mspd"], MSPD_THRESHOLDS)):
        if name in errors:
            pooled, per_o, per_s = score(name, vals(), th)
            result_recalls[name] = pooled
            ar[name] = float(np.mean(pooled))
            for k, v in per_o.items():
                per_obj_recall[k][key] = float(np.mean(v))
            for k, v in per_s.items():
                per_scene_recall[k][key] = float(np.mean(v))
    extra = {}
    for name, key in (("ad", "add_s_0.1d"), ("add", "add_0.1d"), ("adi", "adi_0.1d")):
        if name in errors:
            pooled, per_o, per_s = score(name, err[name] / diam, np.array([AD_THRESHOLD]))
            extra[key] = float(pooled[0])
            for k, v in per_o.items():
                per_obj_recall[k][key] = float(v[0])
            for k, v in per_s.items():
                per_scene_recall[k][key] = float(v[0])
    if "ad" in errors:
        auc, auc_o = auc_recall_curve(_to_group_array(groups, pairs, err["ad"]), n_valid, AUC_MAX_MM, keys=g_obj)
        extra["add_s_auc"] = auc
        for k, v in auc_o.items():
            per_obj_recall[k]["add_s_auc"] = v
    timings["matching"] += time.perf_counter() - t0

    def mean3(d):
        if all(k in d for k in ("AR_VSD", "AR_MSSD", "AR_MSPD")):
            d["AR"] = float(np.mean([d["AR_VSD"], d["AR_MSSD"], d["AR_MSPD"]]))
        return d

    names = OBJECT_NAMES.get(dataset.name, {})
    n_t_obj = defaultdict(int)
    for g, n in zip(g_obj, n_valid):
        n_t_obj[int(g)] += int(n)
    per_object = {}
    for o in sorted(per_obj_recall):
        d = {"name": names.get(int(o)), "n_targets": n_t_obj[int(o)]}
        d.update(mean3(per_obj_recall[o]))
        per_object[str(o)] = d
    per_scene = {str(s): mean3(per_scene_recall[s]) for s in sorted(per_scene_recall)}

    scores = {}
    if "vsd" in ar:
        scores["bop19_average_recall_vsd"] = ar["vsd"]
    if "mssd" in ar:
        scores["bop19_average_recall_mssd"] = ar["mssd"]
    if "mspd" in ar:
        scores["bop19_average_recall_mspd"] = ar["mspd"]
    if all(k in ar for k in ("vsd", "mssd", "mspd")):
        scores["bop19_average_recall"] = float(np.mean([ar["vsd"], ar["mssd"], ar["mspd"]]))
    scores["bop19_average_time_per_image"] = average_time_per_image(ests)
    scores.update(extra)
    timings["total"] = time.perf_counter() - t_all
    n_skipped = int(timings.pop("vsd_skipped_pairs", 0))
    scores.update({
        "dataset": dataset.name,
        "split": dataset.split_name,
        "method": method or (csv_path.stem.split("_")[0] if csv_path is not None else None),
        "results_file": str(csv_path) if csv_path is not None else None,
        "n_targets": int(n_valid.sum()),
        "n_estimates": len(ests),
        "n_estimates_scored": int(sum(len(g[3]) for g in groups)),
        "n_vsd_pairs_not_rendered": n_skipped,
        "per_object": per_object,
        "per_scene": per_scene,
        "recalls": {k: [float(x) for x in v] for k, v in result_recalls.items()},
        "timings_s": {k: round(float(v), 4) for k, v in timings.items()},
    })
    if out_dir is not None:
        write_outputs(scores, out_dir)
    return scores


# ---------------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------------


def _f(x, digits=4):
    return "-" if x is None else f"{x:.{digits}f}"


def summary_markdown(scores: dict) -> str:
    """A readable Markdown summary: headline scores, then one row per object."""
    lines = [f"# BOP19 scores: {scores.get('method') or 'results'} on {scores.get('dataset')} ({scores.get('split')})",
             "", f"Results file: `{scores.get('results_file')}`; {scores.get('n_estimates')} estimates, "
                 f"{scores.get('n_estimates_scored')} scored against {scores.get('n_targets')} targets.", "",
             "| AR_VSD | AR_MSSD | AR_MSPD | AR | ADD(-S)-0.1d | ADD(-S) AUC 0-10 cm | time / image (s) |",
             "|---|---|---|---|---|---|---|",
             "| " + " | ".join(_f(scores.get(k)) for k in (
                 "bop19_average_recall_vsd", "bop19_average_recall_mssd", "bop19_average_recall_mspd",
                 "bop19_average_recall", "add_s_0.1d", "add_s_auc")) +
             f" | {_f(scores.get('bop19_average_time_per_image'), 3)} |", "",
             "## Per object", "",
             "| obj_id | name | targets | AR_VSD | AR_MSSD | AR_MSPD | AR | ADD(-S)-0.1d | ADD(-S) AUC |",
             "|---|---|---|---|---|---|---|---|---|"]
    for o, d in scores.get("per_object", {}).items():
        lines.append(f"| {o} | {d.get('name') or ''} | {d.get('n_targets')} | " + " | ".join(
            _f(d.get(k)) for k in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "add_s_0.1d", "add_s_auc")) + " |")
    if len(scores.get("per_scene", {})) > 1:
        lines += ["", "## Per scene", "", "| scene | AR_VSD | AR_MSSD | AR_MSPD | AR | ADD(-S)-0.1d |",
                  "|---|---|---|---|---|---|"]
        for s, d in scores["per_scene"].items():
            lines.append(f"| {s} | " + " | ".join(_f(d.get(k)) for k in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR",
                                                                            "add_s_0.1d")) + " |")
    t = scores.get("timings_s", {})
    if t:
        lines += ["", "Scoring time (s): " + ", ".join(f"{k} {v:.2f}" for k, v in t.items())]
    return "\n".join(lines) + "\n"


def plot_per_object(scores: dict, path) -> None:
    """Grouped bar chart of the per-object recalls (PNG, matplotlib Agg), written atomically."""
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = scores.get("per_object", {})
    keys = [k for k in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "add_s_0.1d") if any(k in d for d in per.values())]
    labels = [f"{o}\n{d.get('name') or ''}" for o, d in per.items()]
    x = np.arange(len(per))
    w = 0.8 / max(len(keys), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(per) + 2), 4.0), dpi=100)
    for j, k in enumerate(keys):
        ax.bar(x + (j - (len(keys) - 1) / 2) * w, [d.get(k, 0.0) or 0.0 for d in per.values()], w,
               label=k.replace("add_s_0.1d", "ADD(-S)-0.1d"))
    ax.set_xticks(x)
    ax.set_xticklabels(labels, fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("recall")
    ax.set_title(f"{scores.get('method') or 'results'} on {scores.get('dataset')}: AR "
                 f"{_f(scores.get('bop19_average_recall'), 3)}")
    ax.legend(fontsize=7, ncol=len(keys), loc="upper center", bbox_to_anchor=(0.5, -0.15))
    fig.tight_layout()
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)


def write_outputs(scores: dict, out_dir) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"scores": out / "scores_bop19.json", "summary": out / "summary.md",
             "plot": out / "per_object_recall.png"}
    atomic_write_text(paths["scores"], json.dumps(scores, indent=2) + "\n")
    atomic_write_text(paths["summary"], summary_markdown(scores))
    plot_per_object(scores, paths["plot"])
    return paths


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def add_parser(subparsers):
    p = subparsers.add_parser("eval", help="score a BOP19 results CSV with the bundled scorers",
                              description="BOP19 scoring (VSD, MSSD, MSPD, AR) plus ADD(-S)-0.1d and AUC.")
    p.add_argument("--dataset", required=True)
    p.add_argument("--bop-path", default=None, help="folder holding <dataset>/ (default: $BOP_PATH)")
    p.add_argument("--results", required=True, metavar="FILE.csv")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--split", default="test")
    p.add_argument("--targets", default="test_targets_bop19.json", metavar="FILE",
                   help="targets file name inside the dataset folder")
    p.add_argument("--errors", default=",".join(DEFAULT_ERRORS),
                   help=f"comma-separated error types (of {','.join(ALL_ERRORS)})")
    p.add_argument("--device", default=None, help="torch device (default cpu)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's; 1 is faster on a busy shared machine)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(args) -> int:
    from .submission import validate_csv

    if getattr(args, "threads", None):
        torch.set_num_threads(int(args.threads))
    ds = BopDataset(args.dataset, args.bop_path, split=args.split)
    problems = [p for p in validate_csv(args.results, obj_ids=ds.params.obj_ids, check_name=False)
                if p.severity == "error"]
    if problems:
        for p in problems[:20]:
            print(p.format(args.results))
        raise BopInputError(f"{len(problems)} problem(s) in the results file; run 'bop-oneviewall check'",
                            args.results)
    errors = tuple(e.strip() for e in args.errors.split(",") if e.strip())
    scores = evaluate(ds, args.results, args.out, targets_filename=args.targets, errors=errors,
                      device=args.device, progress=not args.no_progress)
    for k in ("bop19_average_recall_vsd", "bop19_average_recall_mssd", "bop19_average_recall_mspd",
              "bop19_average_recall", "add_s_0.1d", "add_s_auc", "bop19_average_time_per_image"):
        if k in scores:
            print(f"{k}: {scores[k]:.4f}")
    print(f"wrote {Path(args.out) / 'scores_bop19.json'}, summary.md, per_object_recall.png")
    return 0
