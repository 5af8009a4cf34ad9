"""2-D detections in the BOP default detection format (what CNOS, SAM-6D and the BOP 2D
detection challenge write); the masks' run-length encoding is in :mod:`bop_toolkit_adapter.formats.rle`.

File format: a JSON list, one entry per detection::

    {"scene_id": 2, "image_id": 3, "category_id": 5, "score": 0.74,
     "bbox": [x, y, w, h],                               # pixels
     "segmentation": {"counts": [...] | "<string>", "size": [h, w]},   # optional
     "time": 0.21}                                       # seconds, per image

``image_id``/``im_id`` and ``category_id``/``obj_id`` are both accepted; ``segmentation`` may be
absent (box-only detections) and ``time`` too (then -1, BOP's "unknown").

``segmentation.counts``: COCO RLE, plain or compressed (bop_toolkit_adapter.formats.rle).

Masks are decoded lazily (``Detection.mask`` is computed on first access and cached), because a
file holds thousands of detections; the counts are validated when the file is read, so a bad
entry is reported with the file, its index and its line at load time.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterable

import numpy as np

from bop_oneviewall.io import atomic_write

from ..errors import BopInputError
from .rle import (  # noqa: F401  (re-exported: the detection files' masks)
    _counts_array,
    _size,
    mask_bbox,
    rle_counts,
    rle_decode,
    rle_encode,
    rle_from_string,
    rle_to_string,
)

__all__ = [
    "Detection",
    "load_detections",
    "read_detections_file",
    "DetectionList",
    "parse_detections",
    "detections_by_image",
    "top_k_per_object",
    "write_detections",
    "rle_decode",
    "rle_encode",
    "rle_counts",
    "rle_to_string",
    "rle_from_string",
    "mask_bbox",
]

# ---------------------------------------------------------------------------------------------
# Detections
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Detection:
    """One 2-D detection of object ``obj_id`` in image (``scene_id``, ``im_id``).

    ``bbox`` is (x, y, w, h) in pixels as written in the file (floats; CNOS writes integers with
    w = x_max - x_min + 1). ``time`` is the detector's run time for the whole image in seconds
    (-1 = unknown). ``mask`` is the (H, W) bool segmentation, decoded on first access and
    cached, or None for a box-only detection. ``source`` says where the entry came from
    (file and index) for messages.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    bbox: tuple[float, float, float, float]
    time: float = -1.0
    segmentation: dict | None = field(default=None, repr=False, compare=False)
    source: str | None = field(default=None, repr=False, compare=False)

    @cached_property
    def mask(self) -> np.ndarray | None:
        """(H, W) bool mask, or None when the detection has no segmentation."""
        if self.segmentation is None:
            return None
        try:
            return rle_decode(self.segmentation)
        except ValueError as exc:
            raise BopInputError(f"{self.source or 'detection'}: field 'segmentation': {exc}") from None

    @property
    def has_mask(self) -> bool:
        return self.segmentation is not None

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(height, width) of the segmentation, or None for a box-only detection."""
        return None if self.segmentation is None else _size(self.segmentation)

    @property
    def bbox_xyxy(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) with x_max = x + w (exclusive end), pixels."""
        x, y, w, h = self.bbox
        return (x, y, x + w, y + h)

    @classmethod
    def from_mask(
        cls,
        scene_id: int,
        im_id: int,
        obj_id: int,
        score: float,
        mask: np.ndarray,
        time: float = -1.0,
        compressed: bool = False,
    ) -> "Detection":
        """A detection whose bbox (w = x_max - x_min + 1) and RLE come from a (H, W) bool mask."""
        bb = mask_bbox(mask)
        if bb is None:
            raise ValueError("cannot make a detection from an empty mask")
        return cls(
            int(scene_id),
            int(im_id),
            int(obj_id),
            float(score),
            tuple(float(v) for v in bb),
            float(time),
            rle_encode(mask, compressed),
        )

    def to_json(self) -> dict:
        """The entry as written in a BOP detection file (integral bbox values as ints)."""
        d = {
            "scene_id": self.scene_id,
            "image_id": self.im_id,
            "category_id": self.obj_id,
            "score": self.score,
            "bbox": [int(v) if float(v).is_integer() else v for v in self.bbox],
            "time": self.time,
        }
        if self.segmentation is not None:
            d["segmentation"] = self.segmentation
        return d


_ALIASES = {
    "scene_id": ("scene_id",),
    "im_id": ("image_id", "im_id"),
    "obj_id": ("category_id", "obj_id"),
    "score": ("score",),
    "bbox": ("bbox",),
}


def _get(entry: dict, name: str, where: str):
    for key in _ALIASES[name]:
        if key in entry:
            return key, entry[key]
    spelled = "' or '".join(_ALIASES[name])
    raise BopInputError(f"{where}: missing field '{spelled}'")


def _int_field(entry: dict, name: str, where: str) -> int:
    key, v = _get(entry, name, where)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer():
        raise BopInputError(f"{where}: field '{key}' must be an integer, got {v!r}")
    if v < 0:
        raise BopInputError(f"{where}: field '{key}' must be >= 0, got {v!r}")
    return int(v)


def _parse_entry(entry, where: str) -> Detection:
    if not isinstance(entry, dict):
        raise BopInputError(f"{where}: expected an object {{scene_id, image_id, category_id, score, bbox, ...}}")
    scene_id = _int_field(entry, "scene_id", where)
    im_id = _int_field(entry, "im_id", where)
    obj_id = _int_field(entry, "obj_id", where)
    _, score = _get(entry, "score", where)
    if isinstance(score, bool) or not isinstance(score, (int, float)) or not math.isfinite(score):
        raise BopInputError(f"{where}: field 'score' must be a finite number, got {score!r}")
    _, bbox = _get(entry, "bbox", where)
    if (
        not isinstance(bbox, (list, tuple))
        or len(bbox) != 4
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in bbox)
    ):
        raise BopInputError(f"{where}: field 'bbox' must be [x, y, w, h] (4 numbers), got {bbox!r}")
    x, y, w, h = (float(v) for v in bbox)
    if w < 0 or h < 0:
        raise BopInputError(f"{where}: field 'bbox' has a negative width or height: {bbox!r}")
    t = entry.get("time", -1.0)
    if t is None:
        t = -1.0
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise BopInputError(f"{where}: field 'time' must be a number (seconds), got {t!r}")
    seg = entry.get("segmentation")
    if seg is not None:
        if not isinstance(seg, dict) or "counts" not in seg:
            raise BopInputError(f"{where}: field 'segmentation' must be {{'counts': ..., 'size': [h, w]}}")
        try:
            hh, ww = _size(seg)
        except ValueError as exc:
            raise BopInputError(f"{where}: field 'segmentation.size': {exc}") from None
        try:
            counts = _counts_array(seg["counts"])
        except ValueError as exc:
            raise BopInputError(f"{where}: field 'segmentation.counts': {exc}") from None
        total = int(counts.sum())
        if total != hh * ww:
            raise BopInputError(
                f"{where}: field 'segmentation.counts': run lengths sum to {total}, "
                f"not height x width = {hh} x {ww} = {hh * ww}"
            )
        # the box must lie in the image (1 px of slack for float boxes / x_max + 1 conventions)
        if x < -1 or y < -1 or x + w > ww + 1 or y + h > hh + 1:
            raise BopInputError(f"{where}: field 'bbox' {list(bbox)!r} lies outside the {ww} x {hh} image")
    return Detection(scene_id, im_id, obj_id, float(score), (x, y, w, h), float(t), seg, where)


def _iter_list_entries(text: str, path) -> Iterable[tuple[int, int, object]]:
    """Yield (index, line, value) for each element of a top-level JSON list, so that errors can
    name the line of the entry. Raises BopInputError on invalid JSON."""
    dec = json.JSONDecoder()
    n = len(text)
    ws = " \t\n\r"

    def skip(i):
        while i < n and text[i] in ws:
            i += 1
        return i

    def err(msg, pos):
        line = text.count("\n", 0, pos) + 1
        col = pos - (text.rfind("\n", 0, pos) + 1) + 1
        raise BopInputError(f"invalid JSON ({msg} at line {line} column {col})", path, line)

    i = skip(0)
    if i >= n or text[i] != "[":
        # not a list: let json report the real problem, or say what is expected
        try:
            json.loads(text)
        except json.JSONDecodeError as exc:
            raise BopInputError(
                f"invalid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})", path, exc.lineno
            ) from None
        raise BopInputError(
            "expected a JSON list of detections [{scene_id, image_id, category_id, score, "
            "bbox, segmentation, time}, ...]",
            path,
        )
    i = skip(i + 1)
    line, last = 1, 0
    if i < n and text[i] == "]":
        j = skip(i + 1)
        if j != n:
            err("extra data", j)
        return
    index = 0
    while True:
        line += text.count("\n", last, i)
        last = i
        try:
            value, end = dec.raw_decode(text, i)
        except json.JSONDecodeError as exc:
            raise BopInputError(
                f"invalid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})", path, exc.lineno
            ) from None
        yield index, line, value
        index += 1
        i = skip(end)
        if i < n and text[i] == ",":
            i = skip(i + 1)
            continue
        if i < n and text[i] == "]":
            j = skip(i + 1)
            if j != n:
                err("extra data", j)
            return
        err("expecting ',' or ']'", i)


def parse_detections(text: str, path: str | os.PathLike | None = None) -> list[Detection]:
    """Parse the text of a BOP detection file (see the module docstring). Errors name
    ``path``, the entry index, its line and the field."""
    out = []
    entries = list(_iter_list_entries(text, path))  # syntax errors first, then the fields
    for index, line, entry in entries:
        where = f"{path}:{line}: entry {index}" if path is not None else f"line {line}: entry {index}"
        out.append(_parse_entry(entry, where))
    return out


def load_detections(path: str | os.PathLike) -> list[Detection]:
    """Read a BOP detection JSON file (CNOS / SAM-6D / BOP 2D challenge format) -> list of
    Detection in file order. Masks are validated now and decoded lazily."""
    path = Path(path)
    if not path.is_file():
        raise BopInputError("detection file not found", path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise BopInputError(f"cannot read detection file ({exc})", path) from None
    return parse_detections(text, path)


class DetectionList(list):
    """The usable detections of a file (a list of Detection, file order), with ``rejected``: one
    {index, line, scene_id, im_id, obj_id (each None when unreadable), reason} per refused entry,
    and ``sha256`` of the file's bytes that were parsed."""

    def __init__(self, items=(), rejected=(), sha256: str | None = None):
        super().__init__(items)
        self.rejected = list(rejected)
        self.sha256 = sha256


def _loose_id(entry, name: str):
    for key in _ALIASES[name]:
        v = entry.get(key) if isinstance(entry, dict) else None
        if isinstance(v, int) and not isinstance(v, bool) and v >= 0:
            return v
    return None


def read_detections_file(path: str | os.PathLike) -> DetectionList:
    """Read a BOP detection file entry by entry: an entry that fails the checks of
    :func:`parse_detections` (a box outside the image, a negative width, empty or inconsistent
    counts, a NaN score, a missing field, ...) costs that entry only; it is listed in
    ``.rejected`` with the file, its index and line, and the reason. A file that is not a JSON list
    still raises BopInputError."""
    path = Path(path)
    if not path.is_file():
        raise BopInputError("detection file not found", path)
    try:
        data = path.read_bytes()
        text = data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BopInputError(f"cannot read detection file ({exc})", path) from None
    good, rejected = [], []
    for index, line, entry in list(_iter_list_entries(text, path)):
        where = f"{path}:{line}: entry {index}"
        try:
            good.append(_parse_entry(entry, where))
        except BopInputError as exc:
            rejected.append(
                {
                    "index": index,
                    "line": line,
                    "scene_id": _loose_id(entry, "scene_id"),
                    "im_id": _loose_id(entry, "im_id"),
                    "obj_id": _loose_id(entry, "obj_id"),
                    "reason": str(exc),
                }
            )
    return DetectionList(good, rejected, hashlib.sha256(data).hexdigest())


def write_detections(path: str | os.PathLike, detections: Iterable[Detection]) -> None:
    """Write detections as a BOP detection JSON list (atomic: a temp file renamed at the end)."""
    items = [d.to_json() for d in detections]
    atomic_write(path, lambda f: json.dump(items, f, separators=(",", ":")))


def detections_by_image(detections: Iterable[Detection]) -> dict[tuple[int, int], list[Detection]]:
    """Group by (scene_id, im_id); inside an image, sorted by decreasing score (ties keep file order)."""
    out: dict[tuple[int, int], list[Detection]] = {}
    for d in detections:
        out.setdefault((d.scene_id, d.im_id), []).append(d)
    for key in out:
        out[key].sort(key=lambda d: -d.score)
    return out


def top_k_per_object(
    detections: Iterable[Detection], k: int = 1, min_score: float | None = None
) -> dict[tuple[int, int, int], list[Detection]]:
    """The ``k`` best-scored detections of each (scene_id, im_id, obj_id), decreasing score (ties
    keep file order); ``k`` <= 0 keeps all. Detections below ``min_score`` are dropped first."""
    out: dict[tuple[int, int, int], list[Detection]] = {}
    for d in detections:
        if min_score is not None and d.score < min_score:
            continue
        out.setdefault((d.scene_id, d.im_id, d.obj_id), []).append(d)
    for _key, lst in out.items():
        lst.sort(key=lambda d: -d.score)
        if k > 0:
            del lst[k:]
    return out
