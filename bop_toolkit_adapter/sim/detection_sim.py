"""A harder, CNOS-like detection simulation from GT visible masks ("hard-cnos").

Real default detections of the BOP 2023/2024 challenges (CNOS: Nguyen et al., "CNOS: A Strong
Baseline for CAD-based Novel Object Segmentation", ICCVW 2023; SAM / FastSAM proposals scored by
DINOv2 descriptor similarity, about 40 AP on LM-O) are far from GT masks: many proposals per
image on other objects and on the background, fragments of the object, masks that leak or are
cut, missed occluded instances, and false positives that outscore the true instance. The one real
sample in ../shared (``detections/sam6d-ism_lmo-test_im3.json``, the SAM-6D ISM output for LM-O
image 3, object 5) shows the shapes: the true mask at IoU 0.83 scored 0.744, and 10 false
positives scored 0.21-0.47 (5 on other objects, 4 on the background, 1 fragment of the object).
This model reproduces those kinds with documented rates, and adds confusers that outscore the
truth, as measured on other LM-O images with harder CNOS-like detections (same method and
references: AR 0.751 -> 0.562 with the official toolkit).

Per GT instance with visible fraction v (:class:`HardCnosParams`, all rates per instance):

- missed with probability ``miss_prob(v)`` (steps at v = 0.1 / 0.3 / 0.5);
- otherwise a true detection whose mask has a designed IoU q with the visible mask: with
  probability ``p_partial`` a *partial* mask (a half-plane cut of the visible mask keeping the
  fraction q ~ U(partial_iou)), else a *boundary error* (erosion or dilation, 50/50, to IoU
  q ~ U(boundary_iou); the last ring of pixels is taken in the order of a random direction so that
  q is met to a pixel); score 0.3 + 0.55 clip(0.3 + 0.6 v + N(0, 0.15), 0, 1), x 0.9 when partial;
- with probability ``p_confuser`` a *confuser* with the same label scored above the truth
  (truth + U(confuser_margin), at most 0.99): another instance's visible mask (when the image has
  one), a background blob, or a fragment of the instance (IoU U(fragment_iou)), with
  probabilities ``confuser_kinds``.

Per image and object of the dataset: Poisson(``fp_rate``) low-score false positives (score
U(fp_score)), on another instance's mask, on the background, or a fragment of an instance of that
object, with probabilities ``fp_kinds``. Background blobs are ellipses of about the size of the
object's masks that overlap the GT objects by at most 10 %. One time per image, U(0.15, 0.45) s.

Calibration (LM-O dev, the 20 images of results/lmo-dev's "-on20" configs, standard mode, LINEMOD
real references, one detection per target as the run of today): AR 0.701 with the mild
sim-cnos detections, 0.547 with hard-cnos at p_confuser 0.2 (the default; 0.468 at 0.3); the
harder CNOS-like detections measured on other LM-O images took it from 0.751 to 0.562. Measured
on all 100 dev images (:func:`measure`, seed 0): 7.4 % of the instances with visib >= 0.1 missed
(sim-cnos 2.9 %), 18.7 % of the found ones outscored by a false positive (sim-cnos 0), median mask
IoU 0.78 (0.88), 6.2 false positives per image (1.1).

Every image draws from ``numpy.random.default_rng([seed, scene_id, im_id])``: the output is a
function of the seed and the image only (byte-identical per seed, in any order).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..formats.detections import Detection, write_detections

KINDS = ("true", "confuser_other", "confuser_blob", "confuser_fragment", "fp_other", "fp_blob", "fp_fragment")
_K3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))


@dataclass(frozen=True)
class HardCnosParams:
    """Rates of the hard-cnos model (see the module docstring). Probabilities in [0, 1], IoUs and
    scores as (low, high) of a uniform draw."""

    miss_by_visib: tuple[float, float, float, float] = (0.6, 0.35, 0.15, 0.05)  # v<0.1, <0.3, <0.5, >=0.5
    p_partial: float = 0.25
    partial_iou: tuple[float, float] = (0.5, 0.75)
    boundary_iou: tuple[float, float] = (0.7, 0.95)
    p_confuser: float = 0.2
    confuser_margin: tuple[float, float] = (0.02, 0.25)
    confuser_kinds: tuple[float, float, float] = (0.4, 0.3, 0.3)  # other instance, blob, fragment
    fragment_iou: tuple[float, float] = (0.1, 0.4)
    fp_rate: float = 0.6  # per image and object of the dataset
    fp_score: tuple[float, float] = (0.2, 0.5)
    fp_kinds: tuple[float, float, float] = (0.5, 0.4, 0.1)  # other instance, blob, fragment
    time_s: tuple[float, float] = (0.15, 0.45)

    def miss_prob(self, visib: float) -> float:
        """Probability that an instance with visible fraction ``visib`` is not detected."""
        for edge, p in zip((0.1, 0.3, 0.5), self.miss_by_visib):
            if visib < edge:
                return p
        return self.miss_by_visib[3]


@dataclass
class SimDetection:
    """A simulated detection and what it is: ``kind`` (one of :data:`KINDS`), ``gt_id`` of the
    instance it was made from (-1 for a blob), the designed mask IoU ``iou`` with that instance's
    visible mask (true detections and fragments)."""

    detection: Detection
    kind: str
    gt_id: int = -1
    iou: float | None = None


@dataclass
class GtMask:
    """One GT instance of an image: object, gt_id, visible fraction and (H, W) bool visible mask."""

    obj_id: int
    gt_id: int
    visib_fract: float
    mask: np.ndarray = field(repr=False)


# ---------------------------------------------------------------------------------------------
# mask operations
# ---------------------------------------------------------------------------------------------


def _ordered(pixels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Pixel indices (N, 2) ordered along a random direction (ties by index: deterministic)."""
    a = rng.uniform(0.0, 2.0 * math.pi)
    proj = pixels[:, 0] * math.sin(a) + pixels[:, 1] * math.cos(a)
    return pixels[np.lexsort((np.arange(len(pixels)), proj))]


def mask_with_iou(mask: np.ndarray, iou: float, grow: bool, rng: np.random.Generator) -> np.ndarray:
    """A boundary error of ``mask`` with IoU ``iou`` (to one pixel): dilated (``grow``) or eroded
    in 1-px steps, the last partial ring taken along a random direction."""
    m = mask.astype(np.uint8)
    area = int(m.sum())
    target = int(round(area / iou)) if grow else int(round(area * iou))
    cur = m
    for _ in range(200):
        nxt = cv2.dilate(cur, _K3) if grow else cv2.erode(cur, _K3)
        n = int(nxt.sum())
        if (grow and n >= target) or (not grow and n <= target) or n == int(cur.sum()):
            ring = np.argwhere(nxt != cur)
            need = abs(target - int(cur.sum()))
            out = cur.copy()
            sel = _ordered(ring, rng)[: min(need, len(ring))]
            out[sel[:, 0], sel[:, 1]] = 1 if grow else 0
            return out.astype(bool)
        cur = nxt
    return cur.astype(bool)


def half_plane_part(mask: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """The ``fraction`` of the mask's pixels on one side of a random line (IoU = fraction)."""
    px = np.argwhere(mask)
    keep = _ordered(px, rng)[: max(1, int(round(fraction * len(px))))]
    out = np.zeros(mask.shape, dtype=bool)
    out[keep[:, 0], keep[:, 1]] = True
    return out


def background_blob(
    shape: tuple[int, int], area_px: float, occupied: np.ndarray, rng: np.random.Generator, tries: int = 20
) -> np.ndarray:
    """An ellipse of about ``area_px`` pixels that covers ``occupied`` (the GT objects) by at most
    10 % of its area (the best of ``tries`` draws otherwise)."""
    H, W = shape
    best, best_overlap = None, 2.0
    for _ in range(tries):
        ratio = rng.uniform(0.5, 1.0)
        a = math.sqrt(max(area_px, 30.0) * rng.uniform(0.6, 1.4) / (math.pi * ratio))
        axes = (max(3, int(a)), max(3, int(a * ratio)))
        c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        m = np.zeros((H, W), np.uint8)
        cv2.ellipse(m, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        m = m.astype(bool)
        n = int(m.sum())
        if n < 10:
            continue
        overlap = float((m & occupied).sum()) / n
        if overlap < best_overlap:
            best, best_overlap = m, overlap
        if overlap <= 0.1:
            break
    if best is None:
        best = np.zeros((H, W), bool)
        best[H // 2 - 2 : H // 2 + 3, W // 2 - 2 : W // 2 + 3] = True
    return best


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two bool masks (0 when both are empty)."""
    u = int((a | b).sum())
    return float((a & b).sum()) / u if u else 0.0


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------


def _pick(rng: np.random.Generator, probs: Sequence[float]) -> int:
    p = np.asarray(probs, dtype=np.float64)
    return int(rng.choice(len(p), p=p / p.sum()))


def _fp_mask(kind: int, gts: list[GtMask], obj_id: int, area_px: float, occupied, shape, rng, frag_iou):
    """(mask, kind name suffix, gt_id, iou) of a false positive labelled ``obj_id``: another
    instance's mask (0), a background blob (1), a fragment of an instance of ``obj_id`` (2).
    Falls back to a blob when the image has no suitable instance."""
    if kind == 0:
        others = [g for g in gts if g.obj_id != obj_id and g.mask.sum() >= 10]
        if others:
            g = others[int(rng.integers(len(others)))]
            return g.mask.copy(), "other", g.gt_id, None
    if kind == 2:
        own = [g for g in gts if g.obj_id == obj_id and g.mask.sum() >= 10]
        if own:
            g = own[int(rng.integers(len(own)))]
            q = float(rng.uniform(*frag_iou))
            return half_plane_part(g.mask, q, rng), "fragment", g.gt_id, q
    return background_blob(shape, area_px, occupied, rng), "blob", -1, None


def _true_detection(g: GtMask, p: HardCnosParams, rng: np.random.Generator):
    """(mask, score, designed IoU) of the true detection of ``g``."""
    partial = rng.uniform() < p.p_partial
    if partial:
        q = float(rng.uniform(*p.partial_iou))
        m = half_plane_part(g.mask, q, rng)
    else:
        q = float(rng.uniform(*p.boundary_iou))
        m = mask_with_iou(g.mask, q, bool(rng.uniform() < 0.5), rng)
    s = 0.3 + 0.55 * float(np.clip(0.3 + 0.6 * g.visib_fract + rng.normal(0.0, 0.15), 0.0, 1.0))
    return m, s * (0.9 if partial else 1.0), q


def simulate_image(
    scene_id: int,
    im_id: int,
    gts: Sequence[GtMask],
    obj_ids: Sequence[int],
    seed: int = 0,
    params: HardCnosParams | None = None,
) -> list[SimDetection]:
    """hard-cnos detections of one image from its GT visible masks (see the module docstring).

    >>> m = np.zeros((60, 80), bool); m[20:40, 20:50] = True
    >>> dets = simulate_image(1, 0, [GtMask(1, 0, 1.0, m)], [1, 2], seed=0)
    >>> len({d.detection.time for d in dets}) == 1 and all(d.kind in KINDS for d in dets)
    True
    """
    p = params or HardCnosParams()
    rng = np.random.default_rng([int(seed), int(scene_id), int(im_id)])
    gts = list(gts)
    if not gts:
        return []
    shape = gts[0].mask.shape
    occupied = np.zeros(shape, bool)
    for g in gts:
        occupied |= g.mask
    areas = {g.obj_id: float(g.mask.sum()) for g in gts}
    mean_area = float(np.mean([a for a in areas.values() if a > 0] or [400.0]))
    t_img = round(float(rng.uniform(*p.time_s)), 6)
    out: list[SimDetection] = []

    def add(obj_id, score, mask, kind, gt_id, iou):
        if mask.sum() >= 10:
            det = Detection.from_mask(scene_id, im_id, obj_id, round(float(score), 6), mask, t_img)
            out.append(SimDetection(det, kind, gt_id, iou))

    for g in gts:
        u_miss = rng.uniform()
        if u_miss < p.miss_prob(g.visib_fract) or g.mask.sum() < 10:
            continue
        m, s, q = _true_detection(g, p, rng)
        add(g.obj_id, s, m, "true", g.gt_id, q)
        if rng.uniform() < p.p_confuser:
            fm, kind, gid, fq = _fp_mask(
                _pick(rng, p.confuser_kinds), gts, g.obj_id, areas[g.obj_id], occupied, shape, rng, p.fragment_iou
            )
            add(g.obj_id, min(0.99, s + float(rng.uniform(*p.confuser_margin))), fm, "confuser_" + kind, gid, fq)
    for obj_id in obj_ids:
        for _ in range(int(rng.poisson(p.fp_rate))):
            fm, kind, gid, fq = _fp_mask(
                _pick(rng, p.fp_kinds),
                gts,
                int(obj_id),
                areas.get(int(obj_id), mean_area),
                occupied,
                shape,
                rng,
                p.fragment_iou,
            )
            add(int(obj_id), rng.uniform(*p.fp_score), fm, "fp_" + kind, gid, fq)
    return out


def simulate_dataset(
    dataset: BopDataset,
    seed: int = 0,
    params: HardCnosParams | None = None,
    images: Sequence[tuple[int, int]] | None = None,
    progress: bool = False,
) -> list[SimDetection]:
    """hard-cnos detections of every image with GT of ``dataset`` (or of ``images``: (scene_id, im_id)),
    from its ``mask_visib`` PNGs and ``scene_gt_info`` visib_fract. Labels: the dataset's obj_ids."""
    if images is None:
        images = gt_images(dataset)
    out: list[SimDetection] = []
    for n, (scene_id, im_id) in enumerate(images):
        sc = dataset.scene(scene_id)
        gts = []
        for g in sc.gt.get(int(im_id), []):
            if g.visib_fract is None:
                raise BopInputError(
                    f"image {im_id}, instance {g.gt_id}: missing 'visib_fract'", sc.dir / "scene_gt_info.json"
                )
            gts.append(GtMask(g.obj_id, g.gt_id, g.visib_fract, sc.mask_visib(im_id, g.gt_id)))
        out += simulate_image(scene_id, im_id, gts, dataset.params.obj_ids, seed, params)
        if progress and (n + 1) % 20 == 0:
            print(f"  {n + 1}/{len(images)} images", file=sys.stderr)
    return out


def write_sim(path, sims: Sequence[SimDetection]) -> Path:
    """Write the detections (BOP / CNOS detection JSON, uncompressed RLE) atomically."""
    write_detections(path, [s.detection for s in sims])
    return Path(path)


def measure(
    gts_by_image: dict[tuple[int, int], Sequence[GtMask]],
    detections: Sequence[Detection],
    visib_min: float = 0.1,
    iou_min: float = 0.5,
) -> dict:
    """Statistics of detections measured from masks alone (no simulation labels), per GT instance
    with visib_fract >= ``visib_min``: a detection *finds* it when it has its label and mask IoU
    >= ``iou_min`` with its visible mask. Returns ``miss_rate`` (instances not found),
    ``outscored`` (found instances where a non-finding detection of the same label in the image
    scores higher than the best finding one), ``ious`` (IoU of each found instance's best
    detection), ``fp_per_image`` (detections finding no instance)."""
    by_image: dict[tuple[int, int], list[Detection]] = {}
    for d in detections:
        by_image.setdefault((d.scene_id, d.im_id), []).append(d)
    n_inst = n_missed = n_out = n_fp = 0
    ious: list[float] = []
    for key, gts in gts_by_image.items():
        dets = by_image.get(key, [])
        iou = np.array(
            [[mask_iou(d.mask, g.mask) if d.obj_id == g.obj_id else 0.0 for g in gts] for d in dets]
        ).reshape(len(dets), len(gts))
        finds = iou >= iou_min
        n_fp += int((~finds.any(axis=1)).sum())
        for j, g in enumerate(gts):
            if g.visib_fract < visib_min:
                continue
            n_inst += 1
            hit = np.nonzero(finds[:, j])[0]
            if not len(hit):
                n_missed += 1
                continue
            best = max(hit, key=lambda i: dets[i].score)
            ious.append(float(iou[best, j]))
            rivals = [d.score for i, d in enumerate(dets) if d.obj_id == g.obj_id and not finds[i].any()]
            n_out += int(bool(rivals) and max(rivals) > dets[best].score)
    n_found = n_inst - n_missed
    return {
        "n_instances": n_inst,
        "miss_rate": n_missed / max(n_inst, 1),
        "outscored": n_out / max(n_found, 1),
        "ious": np.array(ious),
        "fp_per_image": n_fp / max(len(gts_by_image), 1),
    }


def gt_images(dataset: BopDataset) -> list[tuple[int, int]]:
    """(scene_id, im_id) of every image of ``dataset`` with GT, in order."""
    return [(s, i) for s in dataset.scene_ids for i in sorted(dataset.scene(s).gt)]


def image_gt_masks(scene, im_id: int) -> list[GtMask]:
    """The GT instances of one image as GtMask (visible mask; a missing visib_fract counts as 0)."""
    return [
        GtMask(
            g.obj_id,
            g.gt_id,
            float(g.visib_fract if g.visib_fract is not None else 0.0),
            scene.mask_visib(im_id, g.gt_id),
        )
        for g in scene.gt.get(int(im_id), [])
    ]


def dataset_gt_masks(
    dataset: BopDataset, images: Sequence[tuple[int, int]] | None = None
) -> dict[tuple[int, int], list[GtMask]]:
    """{(scene_id, im_id): [GtMask]} of every image with GT (or of ``images``)."""
    return {(s, i): image_gt_masks(dataset.scene(s), i) for s, i in (gt_images(dataset) if images is None else images)}


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------


def _parse_set(items: Sequence[str]) -> HardCnosParams:
    p = HardCnosParams()
    known = {f.name: f for f in fields(HardCnosParams)}
    for item in items:
        key, _, val = item.partition("=")
        if key not in known or not val:
            raise BopInputError(f"--set {item!r}: expected NAME=VALUE with NAME one of {', '.join(known)}")
        try:
            vals = tuple(float(v) for v in val.split(","))
        except ValueError:
            raise BopInputError(f"--set {item!r}: VALUE must be numbers separated by ','") from None
        cur = getattr(p, key)
        if isinstance(cur, tuple) != (len(vals) > 1) or (isinstance(cur, tuple) and len(cur) != len(vals)):
            raise BopInputError(f"--set {item!r}: {key} takes {len(cur) if isinstance(cur, tuple) else 1} number(s)")
        p = replace(p, **{key: vals if isinstance(cur, tuple) else vals[0]})
    return p


def add_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--bop-path", default=None, help="folder holding <dataset>/ (default: $BOP_PATH)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", required=True, metavar="FILE.json", help="e.g. work_dirs/hard-cnos_lmo-test.json")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a HardCnosParams field (tuples: comma-separated), e.g. --set p_confuser=0.4",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """``python -m bop_toolkit_adapter.sim.detection_sim --dataset lmo --bop-path ../shared/data/bop
    --out work_dirs/hard-cnos_lmo-test.json --seed 0``; bad input exits 2 with the message."""
    args = add_arguments(argparse.ArgumentParser(prog="detection_sim", description=__doc__.split("\n")[0])).parse_args(
        argv
    )
    try:
        ds = BopDataset(args.dataset, args.bop_path, split=args.split)
        sims = simulate_dataset(ds, args.seed, _parse_set(args.set), progress=True)
    except BopInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_sim(args.out, sims)
    n = {k: sum(s.kind == k for s in sims) for k in KINDS}
    print(f"wrote {args.out}: {len(sims)} detections (" + ", ".join(f"{k} {v}" for k, v in n.items()) + ")")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
