"""What a run estimates: the images (``--images`` / ``--max-images`` over the targets), the
detections of each image (per target object its best-scored ones, or the GT oracle), and the
``--detections`` argument."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import BopInputError
from ..formats.dataset import BopDataset, read_image_targets
from ..formats.detections import read_detections_file

#: the image list of the 6D detection task (BOP 2024)
BOP24_TARGETS = "test_targets_bop24.json"
#: tasks of ``run --task``
TASKS = ("target", "detection")


@dataclass
class GtDetection:
    """An oracle detection: the visible GT mask of one instance (``--detections gt``)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    bbox: tuple
    time: float
    gt_id: int
    _scene: object = field(repr=False, default=None)

    @property
    def mask(self):
        return self._scene.mask_visib(self.im_id, self.gt_id)


def parse_images(text: str | None) -> list[tuple[int | None, int]] | None:
    """``--images`` "3,5,2/7" -> [(None, 3), (None, 5), (2, 7)] (scene_id None = any scene)."""
    if not text:
        return None
    out = []
    for item in str(text).replace(" ", "").split(","):
        if not item:
            continue
        try:
            if "/" in item:
                s, i = item.split("/", 1)
                out.append((int(s), int(i)))
            else:
                out.append((None, int(item)))
        except ValueError:
            raise BopInputError(f"--images: '{item}' is not an image id or scene/image") from None
    return out


def select_images(targets_by_image: dict, images=None, max_images: int | None = None) -> list[tuple[int, int]]:
    """The (scene_id, im_id) to process, sorted; ``images`` from :func:`parse_images`."""
    keys = sorted(targets_by_image)
    if images is not None:
        want = set(images)
        keys = [k for k in keys if k in want or (None, k[1]) in want]
        found = {k[1] for k in keys} | set(keys)
        lost = [w for w in images if (w[1] if w[0] is None else w) not in found]
        if lost:
            names = ", ".join(f"{s}/{i}" if s is not None else str(i) for s, i in lost)
            raise BopInputError(f"--images: no BOP19 target in image(s) {names}")
    if max_images is not None:
        keys = keys[: max(0, int(max_images))]
    return keys


def select_detections(dets, targets: dict[int, int], per_object: int | None = None) -> tuple[list, list[int]]:
    """For one image: per target object (``targets`` = {obj_id: inst_count}) its
    max(inst_count, ``per_object``) top-scored detections (ties: file order; ``per_object`` None =
    inst_count). Returns (selected detections in (obj_id, rank) order, target objects without any
    detection)."""
    by_obj = defaultdict(list)
    for i, d in enumerate(dets):
        if int(d.obj_id) in targets:
            by_obj[int(d.obj_id)].append((-float(d.score), i, d))
    selected, missing = [], []
    for obj_id in sorted(targets):
        lst = sorted(by_obj.get(obj_id, []), key=lambda x: (x[0], x[1]))
        if not lst:
            missing.append(obj_id)
        selected.extend(d for _, _, d in lst[: max(targets[obj_id], int(per_object or 0))])
    return selected, missing


def select_all_detections(dets, score_floor: float = 0.0) -> list:
    """For one image of the 6D detection task: every detection with score >= ``score_floor``, in
    (obj_id, rank) order (rank: by score, ties in file order)."""
    keep = [(int(d.obj_id), -float(d.score), i, d) for i, d in enumerate(dets) if float(d.score) >= score_floor]
    return [d for *_, d in sorted(keep, key=lambda x: x[:3])]


def image_keys(dataset: BopDataset, task: str = "target") -> dict[tuple[int, int], dict[int, int]]:
    """The images of a run, {(scene_id, im_id): {obj_id: inst_count}}: ``target`` = the BOP19
    targets; ``detection`` = the images of ``test_targets_bop24.json`` when the dataset has it, else
    every image of the split (no objects: every detection is estimated)."""
    out: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    if task == "target":
        for tg in dataset.targets():
            out[(tg.scene_id, tg.im_id)][tg.obj_id] = tg.inst_count
    elif (dataset.root / BOP24_TARGETS).is_file():
        for scene_id, im_ids in read_image_targets(dataset, BOP24_TARGETS).items():
            for im_id in im_ids:
                out[(int(scene_id), int(im_id))] = {}
    else:
        for scene_id in dataset.scene_ids:
            for im_id in dataset.scene(scene_id).im_ids:
                out[(int(scene_id), int(im_id))] = {}
    return out


def gt_detections(dataset: BopDataset, scene_id: int, im_id: int, targets: dict[int, int] | None) -> list[GtDetection]:
    """Oracle detections of one image: every GT instance of the target objects (``targets`` None:
    of every object), score = its visible fraction (select_detections keeps the most visible)."""
    scene = dataset.scene(scene_id)
    out = []
    for g in scene.gt.get(im_id, []):
        if targets is None or g.obj_id in targets:
            vf = float(g.visib_fract) if g.visib_fract is not None else 1.0
            out.append(
                GtDetection(scene_id, im_id, g.obj_id, vf, tuple(g.bbox_visib or (0, 0, 0, 0)), 0.0, g.gt_id, scene)
            )
    return out


def load_detections_arg(spec: str):
    """``--detections FILE|gt``. A file is read entry by entry (detections.read_detections_file): a
    bad entry is dropped and reported (``.rejected``, listed in ``_skips.md``), not the whole file."""
    if spec == "gt":
        return "gt"
    p = Path(spec)
    if p.is_dir():
        raise BopInputError("--detections names a folder; pass the detection JSON file in it (or 'gt')", p)
    if not p.is_file():
        raise BopInputError("detections file not found (pass --detections FILE, or 'gt' for GT masks)", p)
    return read_detections_file(p)


def bbox_sizes_by_object(detections, dataset: BopDataset, keys=None) -> dict[int, list[float]]:
    """Bounding-box diagonals (px) of the detections per object (for the rendered-reference distance)."""
    keyset = set(keys) if keys is not None else None
    out = defaultdict(list)
    if detections == "gt":
        return out
    for d in detections:
        if keyset is not None and (int(d.scene_id), int(d.im_id)) not in keyset:
            continue
        if d.bbox is not None:
            out[int(d.obj_id)].append(float(np.hypot(d.bbox[2], d.bbox[3])))
    return out
