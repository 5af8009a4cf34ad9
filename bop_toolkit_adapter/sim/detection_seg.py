"""Detections made by a classical seeded segmentation of the real RGB ("seg-grabcut").

Neither detection simulator here follows the image: sim-cnos and hard-cnos (detection_sim.py) cut
and grow the GT visible masks by a noise model. This source segments the image itself, so its mask
errors follow colour edges, shadows, texture and the clutter the GT does not annotate (the LM-O
bench vise): OpenCV GrabCut (Rother et al. 2004, a Gaussian-mixture colour model and a graph cut)
on the **RGB only**, initialised from a noisy box (a GT visible box jittered and enlarged, the way a
box proposal would be), its result reduced to the largest connected component inside the box.

Per GT instance with visible fraction v (:class:`SegParams`):

- missed with probability ``miss_by_visib`` (steps at v = 0.1 / 0.3 / 0.5), or when GrabCut
  returns nothing;
- otherwise the *true* proposal: GrabCut from the GT visible box with each side moved by
  N(0, ``box_jitter`` x box side) after enlarging the box by U(``box_grow``);
- score (CNOS-like, noisy and correlated with the true mask IoU q, not known to the runner):
  0.25 + 0.6 clip(0.15 + 0.55 q + 0.25 v + N(0, ``score_sigma``), 0, 1);
- with probability ``p_duplicate`` a *duplicate*: a second GrabCut from another jittered box of the
  same instance, scored like the first times U(0.8, 1.0);
- with probability ``p_confuser`` a *confuser* with the same label scored above the truth (by
  U(``confuser_margin``)): GrabCut seeded on another instance's box (when the image has one) or on
  a random background box of about the object's size.

Per image and object: Poisson(``fp_rate``) low-score false positives (score U(``fp_score``)):
GrabCut on another instance's box (``fp_other``) or on a background box.

Deterministic: every image draws from ``numpy.random.default_rng([seed, scene_id, im_id, 17])``
and GrabCut itself is seeded (cv2.setRNGSeed) before each call.

CLI: ``python -m bop_toolkit_adapter.sim.detection_seg --dataset lmo --bop-path ../shared/data/bop
--out work_dirs/seg-grabcut_lmo-test.json --seed 0 [--images 3,61,...]``.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..formats.detections import Detection
from .detection_sim import GtMask, SimDetection, gt_images, image_gt_masks, mask_iou, write_sim

SEG_NAME = "seg-grabcut"
KINDS = ("true", "duplicate", "confuser_other", "confuser_bg", "fp_other", "fp_bg")


@dataclass(frozen=True)
class SegParams:
    """Rates of the seg-grabcut source (module docstring). Probabilities in [0, 1]; (low, high) are
    uniform draws; ``box_jitter`` is a fraction of the box side; ``iterations`` GrabCut iterations."""

    miss_by_visib: tuple[float, float, float, float] = (0.6, 0.3, 0.1, 0.03)
    box_grow: tuple[float, float] = (1.1, 1.4)
    box_jitter: float = 0.06
    score_sigma: float = 0.12
    p_duplicate: float = 0.25
    p_confuser: float = 0.2
    confuser_margin: tuple[float, float] = (0.02, 0.2)
    p_confuser_other: float = 0.5
    fp_rate: float = 0.5
    fp_score: tuple[float, float] = (0.2, 0.5)
    p_fp_other: float = 0.5
    iterations: int = 3
    time_s: tuple[float, float] = (0.15, 0.45)

    def miss_prob(self, visib: float) -> float:
        m = self.miss_by_visib
        return m[0] if visib < 0.1 else m[1] if visib < 0.3 else m[2] if visib < 0.5 else m[3]


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) px of a bool mask (None when empty)."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return None
    return int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)


def noisy_box(box, shape, grow: float, jitter: float, rng: np.random.Generator) -> tuple[int, int, int, int]:
    """``box`` (x, y, w, h) enlarged by ``grow`` about its centre, each side moved by N(0, jitter x
    side), clipped to the image; at least 4 px a side."""
    H, W = shape
    x, y, w, h = (float(v) for v in box)
    cx, cy = x + w / 2, y + h / 2
    w, h = w * grow, h * grow
    x0 = cx - w / 2 + rng.normal(0, jitter * w)
    x1 = cx + w / 2 + rng.normal(0, jitter * w)
    y0 = cy - h / 2 + rng.normal(0, jitter * h)
    y1 = cy + h / 2 + rng.normal(0, jitter * h)
    x0, x1 = int(np.clip(round(min(x0, x1)), 0, W - 4)), int(np.clip(round(max(x0, x1)), 0, W))
    y0, y1 = int(np.clip(round(min(y0, y1)), 0, H - 4)), int(np.clip(round(max(y0, y1)), 0, H))
    return x0, y0, max(4, x1 - x0), max(4, y1 - y0)


def grabcut_mask(rgb: np.ndarray, box, iterations: int = 3, seed: int = 0) -> np.ndarray:
    """(H, W) bool: GrabCut of ``rgb`` (H, W, 3) uint8 RGB initialised with the rectangle ``box``
    (x, y, w, h) px, on a window of twice the box around it (speed), reduced to the largest
    8-connected component. Deterministic for a ``seed``.

    >>> img = np.full((60, 80, 3), 30, np.uint8); img[20:40, 30:55] = (200, 60, 60)
    >>> m = grabcut_mask(img, (26, 16, 34, 30), seed=0)
    >>> bool(mask_iou(m, img[..., 0] > 100) > 0.9)
    True
    """
    H, W = rgb.shape[:2]
    x, y, w, h = (int(v) for v in box)
    wx0, wy0 = max(0, x - w // 2), max(0, y - h // 2)
    wx1, wy1 = min(W, x + w + w // 2), min(H, y + h + h // 2)
    win = np.ascontiguousarray(rgb[wy0:wy1, wx0:wx1, ::-1])  # BGR for OpenCV
    rect = (x - wx0, y - wy0, max(1, min(w, wx1 - x)), max(1, min(h, wy1 - y)))
    if rect[2] < 2 or rect[3] < 2 or win.shape[0] < 4 or win.shape[1] < 4:
        return np.zeros((H, W), bool)
    m = np.zeros(win.shape[:2], np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(int(seed) % (2**31))
    try:
        cv2.grabCut(win, m, rect, bgd, fgd, int(iterations), cv2.GC_INIT_WITH_RECT)
    except cv2.error:
        return np.zeros((H, W), bool)
    fg = ((m == cv2.GC_FGD) | (m == cv2.GC_PR_FGD)).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    out = np.zeros((H, W), bool)
    if n > 1:
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        out[wy0:wy1, wx0:wx1] = lab == k
    return out


def _score(q: float, v: float, p: SegParams, rng: np.random.Generator) -> float:
    return 0.25 + 0.6 * float(np.clip(0.15 + 0.55 * q + 0.25 * v + rng.normal(0.0, p.score_sigma), 0.0, 1.0))


def _background_box(shape, size_wh, occupied: np.ndarray, rng: np.random.Generator, tries: int = 20):
    """A box of about ``size_wh`` px whose area covers the GT objects by at most 20 % (best of tries)."""
    H, W = shape
    w, h = max(8, int(size_wh[0])), max(8, int(size_wh[1]))
    best, best_ov = None, 2.0
    for _ in range(tries):
        x, y = int(rng.integers(0, max(1, W - w))), int(rng.integers(0, max(1, H - h)))
        ov = float(occupied[y : y + h, x : x + w].mean())
        if ov < best_ov:
            best, best_ov = (x, y, w, h), ov
        if ov <= 0.2:
            break
    return best


def segment_image(
    scene_id: int,
    im_id: int,
    rgb: np.ndarray,
    gts: Sequence[GtMask],
    obj_ids: Sequence[int],
    seed: int = 0,
    params: SegParams | None = None,
) -> list[SimDetection]:
    """seg-grabcut detections of one image (module docstring). ``rgb`` (H, W, 3) uint8; the GT
    visible masks give only the seed boxes (and the IoU that the score is noisily correlated with).

    >>> img = np.random.default_rng(0).integers(20, 60, (60, 80, 3)).astype(np.uint8)
    >>> img[20:40, 20:50] = (60, 200, 60)
    >>> g = GtMask(1, 0, 1.0, img[..., 1] > 100)
    >>> a = segment_image(1, 0, img, [g], [1, 2], seed=3); b = segment_image(1, 0, img, [g], [1, 2], seed=3)
    >>> [d.detection.to_json() for d in a] == [d.detection.to_json() for d in b] and a[0].kind == "true"
    True
    """
    p = params or SegParams()
    rng = np.random.default_rng([int(seed), int(scene_id), int(im_id), 17])
    gts = [g for g in gts if g.mask.sum() >= 10]
    if not gts:
        return []
    shape = gts[0].mask.shape
    occupied = np.zeros(shape, bool)
    for g in gts:
        occupied |= g.mask
    boxes = {g.gt_id: mask_box(g.mask) for g in gts}
    sizes = {g.obj_id: boxes[g.gt_id][2:] for g in gts}
    mean_size = tuple(np.mean([b[2:] for b in boxes.values()], axis=0))
    t_img = round(float(rng.uniform(*p.time_s)), 6)
    out: list[SimDetection] = []
    calls = [0]

    def seg(box, grow_jitter=True):
        calls[0] += 1
        b = noisy_box(box, shape, float(rng.uniform(*p.box_grow)), p.box_jitter, rng) if grow_jitter else box
        return grabcut_mask(rgb, b, p.iterations, seed=seed * 100_003 + scene_id * 7_919 + im_id * 101 + calls[0])

    def add(obj_id, score, mask, kind, gt_id):
        if mask.sum() >= 10:
            q = mask_iou(mask, next(g.mask for g in gts if g.gt_id == gt_id)) if gt_id >= 0 else 0.0
            det = Detection.from_mask(scene_id, im_id, obj_id, round(float(min(score, 0.99)), 6), mask, t_img)
            out.append(SimDetection(det, kind, gt_id, q))

    def other_or_bg(obj_id, p_other):
        others = [g for g in gts if g.obj_id != obj_id]
        if others and rng.uniform() < p_other:
            g = others[int(rng.integers(len(others)))]
            return seg(boxes[g.gt_id]), "other", g.gt_id
        return seg(_background_box(shape, sizes.get(obj_id, mean_size), occupied, rng), False), "bg", -1

    for g in gts:
        if rng.uniform() < p.miss_prob(g.visib_fract):
            continue
        m = seg(boxes[g.gt_id])
        if m.sum() < 10:
            continue
        s = _score(mask_iou(m, g.mask), g.visib_fract, p, rng)
        add(g.obj_id, s, m, "true", g.gt_id)
        if rng.uniform() < p.p_duplicate:
            add(g.obj_id, s * float(rng.uniform(0.8, 1.0)), seg(boxes[g.gt_id]), "duplicate", g.gt_id)
        if rng.uniform() < p.p_confuser:
            fm, kind, gid = other_or_bg(g.obj_id, p.p_confuser_other)
            add(g.obj_id, s + float(rng.uniform(*p.confuser_margin)), fm, "confuser_" + kind, gid)
    for obj_id in obj_ids:
        for _ in range(int(rng.poisson(p.fp_rate))):
            fm, kind, gid = other_or_bg(int(obj_id), p.p_fp_other)
            add(int(obj_id), float(rng.uniform(*p.fp_score)), fm, "fp_" + kind, gid)
    return out


def segment_dataset(
    dataset: BopDataset,
    seed: int = 0,
    params: SegParams | None = None,
    images: Sequence[tuple[int, int]] | None = None,
    progress: bool = False,
) -> list[SimDetection]:
    """seg-grabcut detections of every image with GT of ``dataset`` (or of ``images``)."""
    if images is None:
        images = gt_images(dataset)
    out: list[SimDetection] = []
    for n, (scene_id, im_id) in enumerate(images):
        sc = dataset.scene(scene_id)
        gts = image_gt_masks(sc, im_id)
        out += segment_image(scene_id, im_id, sc.rgb(im_id), gts, dataset.params.obj_ids, seed, params)
        if progress and (n + 1) % 10 == 0:
            print(f"  {n + 1}/{len(images)} images", file=sys.stderr)
    return out


def main(argv: list[str] | None = None) -> int:
    """The CLI (module docstring); bad input exits 2 with the message."""
    ap = argparse.ArgumentParser(prog="detection_seg", description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--bop-path", default=None, help="folder holding <dataset>/ (default: $BOP_PATH)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", required=True, metavar="FILE.json", help="e.g. work_dirs/seg-grabcut_lmo-test.json")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--images", default=None, help="comma-separated image ids (default: every image with GT)")
    args = ap.parse_args(argv)
    try:
        ds = BopDataset(args.dataset, args.bop_path, split=args.split)
        images = None
        if args.images:
            try:
                want = {int(i) for i in args.images.split(",") if i.strip()}
            except ValueError:
                raise BopInputError(f"--images: {args.images!r} is not a comma-separated list of image ids") from None
            images = [(s, i) for s in ds.scene_ids for i in sorted(ds.scene(s).gt) if i in want]
            if not images:
                raise BopInputError(f"--images: none of {sorted(want)} has GT")
        sims = segment_dataset(ds, args.seed, images=images, progress=True)
    except (BopInputError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_sim(args.out, sims)
    n = {k: sum(s.kind == k for s in sims) for k in KINDS}
    ious = [s.iou for s in sims if s.kind == "true"]
    print(
        f"wrote {args.out}: {len(sims)} detections ("
        + ", ".join(f"{k} {v}" for k, v in n.items())
        + f"); true masks: median IoU {np.median(ious) if ious else float('nan'):.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
