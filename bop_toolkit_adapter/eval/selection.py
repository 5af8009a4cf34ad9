"""Which estimates and GTs count: the BOP19 selection (scripts/eval_calc_errors.py with n_top = -1,
scripts/eval_calc_scores.py with visib_gt_min = -1 of the toolkit).

Per target (scene, image, object) of the targets file: the ``inst_count`` best-scored estimates of
that object in that image (descending score, ties in file order: Python's stable sort, as the
toolkit's ``sorted(..., reverse=True)``); estimates of other images, objects or scenes are ignored.
Valid GTs: the ``inst_count`` most visible instances of the object (visib_fract). Each kept estimate
is paired with every valid GT of its object in the image; a group's GT columns follow the order in
which the toolkit's matching visits them (gt_id as JSON keys, sorted as strings), so that equal errors
resolve as they do there.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..formats.submission import Estimate, read_csv
from ..metrics.matching import top_estimates, valid_gt_ids


@dataclass
class Pairs:
    """All (kept estimate, valid GT) pairs as parallel arrays (P,); poses in mm."""

    group: np.ndarray  # group (target) index
    k: np.ndarray  # rank of the estimate in its group
    m: np.ndarray  # column of the GT in its group
    est: np.ndarray  # index into the estimates
    obj: np.ndarray
    scene: np.ndarray
    im: np.ndarray
    gt_id: np.ndarray
    R_e: np.ndarray  # (P, 3, 3)
    t_e: np.ndarray  # (P, 3)
    R_g: np.ndarray
    t_g: np.ndarray

    def __len__(self) -> int:
        return len(self.group)


@dataclass
class Group:
    """One target with its kept estimates (best first) and valid GT ids (matching order)."""

    scene_id: int
    im_id: int
    obj_id: int
    est_idx: list[int]
    gt_ids: list[int]


def load_estimates(estimates_or_csv) -> tuple[list[Estimate], Path | None]:
    """A CSV path or a list of :class:`Estimate` / dicts -> (estimates, path or None)."""
    if isinstance(estimates_or_csv, (str, Path)):
        return read_csv(estimates_or_csv), Path(estimates_or_csv)
    return [e if isinstance(e, Estimate) else Estimate(**e) for e in estimates_or_csv], None


def image_gts(dataset: BopDataset, scene_id: int, im_id: int):
    """The GT instances of a target image, each with its visib_fract (BopInputError naming the file)."""
    scene = dataset.scene(scene_id)
    gts = scene.gt.get(im_id)
    if gts is None:
        raise BopInputError(f"image {im_id} is a target but has no ground truth", scene.dir / "scene_gt.json")
    for g in gts:
        if g.visib_fract is None:
            raise BopInputError(
                f"image {im_id}, instance {g.gt_id}: missing 'visib_fract'", scene.dir / "scene_gt_info.json"
            )
    return gts


def build_groups(dataset: BopDataset, ests: list[Estimate], targets) -> tuple[list[Group], Pairs]:
    """Targets -> groups (kept estimates, valid GTs) and all their pairs."""
    by_key: dict[tuple[int, int, int], list[int]] = defaultdict(list)
    for i, e in enumerate(ests):
        by_key[(e.scene_id, e.im_id, e.obj_id)].append(i)
    by_image: dict[tuple[int, int], dict[int, int]] = {}
    for tg in targets:
        by_image.setdefault((tg.scene_id, tg.im_id), {})[tg.obj_id] = tg.inst_count
    groups: list[Group] = []
    rows = []
    for (scene_id, im_id), inst in by_image.items():
        gts = image_gts(dataset, scene_id, im_id)
        valid = valid_gt_ids([g.obj_id for g in gts], [g.visib_fract for g in gts], inst)
        for obj_id, count in inst.items():
            gt_ids = sorted((g for g in valid if gts[g].obj_id == obj_id), key=str)
            cand = by_key.get((scene_id, im_id, obj_id), [])
            kept = [cand[j] for j in top_estimates([ests[c].score for c in cand], count)]
            gi = len(groups)
            groups.append(Group(scene_id, im_id, obj_id, kept, gt_ids))
            rows += [
                (gi, k, m, ei, obj_id, scene_id, im_id, g) for k, ei in enumerate(kept) for m, g in enumerate(gt_ids)
            ]
    return groups, _pairs(dataset, ests, rows)


def _pairs(dataset: BopDataset, ests: list[Estimate], rows: list[tuple]) -> Pairs:
    P = len(rows)
    a = np.array(rows, dtype=np.int64).reshape(P, 8)
    if P == 0:
        z33, z3 = np.zeros((0, 3, 3)), np.zeros((0, 3))
        return Pairs(*(a[:, i] for i in range(8)), z33, z3, z33.copy(), z3.copy())
    gt = [dataset.scene(s).gt[i][g] for s, i, g in a[:, 5:8]]
    return Pairs(
        *(a[:, i] for i in range(8)),
        np.stack([ests[i].R for i in a[:, 3]]),
        np.stack([ests[i].t for i in a[:, 3]]),
        np.stack([g.R for g in gt]),
        np.stack([g.t for g in gt]),
    )


def subset(pairs: Pairs, idx: np.ndarray) -> Pairs:
    """The pairs ``idx`` (same fields, sliced)."""
    return Pairs(**{k: v[idx] for k, v in pairs.__dict__.items()})


def split_by_image(pairs: Pairs, n: int) -> list[np.ndarray]:
    """Pair indices in at most ``n`` parts, each a set of whole images (contiguous in (scene, image)
    order), balanced by pair count. Deterministic."""
    if len(pairs) == 0 or n <= 1:
        return [np.arange(len(pairs))]
    key = pairs.scene.astype(np.int64) * (1 << 32) + pairs.im.astype(np.int64)
    images, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    n = min(n, len(images))
    cum = np.cumsum(counts)
    bounds = np.searchsorted(cum, cum[-1] * np.arange(1, n) / n, side="left")
    part_of_image = np.searchsorted(bounds, np.arange(len(images)), side="right")
    parts = [np.nonzero(part_of_image[inverse] == p)[0] for p in range(n)]
    return [p for p in parts if len(p)]


def to_group_array(groups: list[Group], pairs: Pairs, values: np.ndarray) -> np.ndarray:
    """Scatter per-pair values (P,) or (P, C) into (G, E, M[, C]) padded with +inf."""
    E = max([len(g.est_idx) for g in groups] + [1])
    M = max([len(g.gt_ids) for g in groups] + [1])
    arr = np.full((len(groups), E, M) + values.shape[1:], np.inf)
    if len(pairs):
        arr[pairs.group, pairs.k, pairs.m] = values
    return arr


def foreign_obj_rows(dataset: BopDataset, ests, csv_path=None) -> dict[int, int]:
    """{obj_id: row count} of the estimates whose obj_id is not an object of the dataset, with one
    warning on stderr when there are any. The toolkit's check_results_bop19 accepts such rows and
    its evals never look at them (only objects with a GT in a target image are scored); they still
    count in the per-image time (and, BOP24, in the per-image cap), as in the toolkit."""
    known = set(dataset.params.obj_ids)
    out: dict[int, int] = {}
    for e in ests:
        if e.obj_id not in known:
            out[e.obj_id] = out.get(e.obj_id, 0) + 1
    if out:
        where = f"{csv_path}: " if csv_path is not None else ""
        print(
            f"warning: {where}{sum(out.values())} row(s) with obj_id {', '.join(map(str, sorted(out)))} "
            f"not an object of dataset '{dataset.name}': ignored, as the BOP toolkit's eval ignores them",
            file=sys.stderr,
        )
    return out
