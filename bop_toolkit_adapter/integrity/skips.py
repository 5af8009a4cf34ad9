"""Typed skips: why an image, a detection or an entry of the detections file was not estimated.

A :class:`Skip` carries its class (:class:`SkipReason`, an enum) beside its one-line message, so the
counts of ``_skips.md`` / ``_skips.json`` and of the run's closing line come from the class, never
from the wording of the message. In the run's records (the worker's record, the ``.jsonl`` cache,
``_skips.json``) a skip is the dict ``{obj_id, [rank, score,] reason: message, class: enum value}``;
a record of an older cache has no ``class`` and is classified from the start of its message
(:func:`legacy_reason`, the messages that code wrote)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum


class SkipReason(str, Enum):
    """The class of a skip (its value is what the counts print)."""

    BAD_DETECTION_ENTRY = "bad detection entry"  # an entry of the detections file fails its checks
    UNKNOWN_OBJECT = "unknown object"  # an entry's category_id is no object of the dataset
    IMAGE_UNUSABLE = "image unusable"  # unreadable image file, bad scene_camera entry, ...
    BAD_INTRINSICS = "bad intrinsics"  # cam_K without meaning (focal length <= 0, principal point far out)
    IMAGE_SIZE_MISMATCH = "image size mismatch"  # rgb and depth of one image differ in size
    NO_REFERENCE = "no reference"
    REFERENCE_UNUSABLE = "reference unusable"
    BAD_MASK = "bad mask"  # the detection's RLE cannot be decoded
    NO_MASK = "no mask"  # a box-only detection
    MASK_SIZE_MISMATCH = "mask size mismatch"  # the detection's mask is not the image's size
    EMPTY_MASK = "empty mask"
    NO_VALID_DEPTH = "no valid depth"  # no depth measurement inside the mask
    ESTIMATION_REFUSED = "estimation refused"  # the method raised BopInputError on the input
    ESTIMATION_FAILED = "estimation failed"  # the method raised another error
    NON_FINITE_POSE = "non-finite pose"
    WORKER_FAILURE = "worker failure"  # the image failed on every try (its worker died or raised)
    NO_DETECTION = "no detection"  # a target object without any detection (listed, not a skip)
    OTHER = "other"  # a record of an older cache whose message matches no known class


def one_line(text: str, limit: int = 500) -> str:
    """``text`` on one line (runs of whitespace, newlines included, become one space), at most
    ``limit`` characters (cut with '...')."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


@dataclass
class Skip:
    """One skipped input. ``message``: one line naming the file (and line, entry or field) where that
    applies; ``scene_id`` / ``im_id`` / ``obj_id`` None where they do not apply or are unreadable;
    ``rank``: the detection's rank among its object's in the image; ``score``: its detector score."""

    reason: SkipReason
    message: str
    scene_id: int | None = None
    im_id: int | None = None
    obj_id: int | None = None
    rank: int | None = None
    score: float | None = None

    def __post_init__(self):
        self.reason = SkipReason(self.reason)
        self.message = one_line(self.message)

    def record(self, with_image: bool = False) -> dict:
        """The dict of the records and the cache (``with_image``: also scene_id and im_id, as in
        ``_skips.json``; an image record holds them once for all its skips)."""
        out = {"scene_id": self.scene_id, "im_id": self.im_id} if with_image else {}
        out["obj_id"] = self.obj_id
        if self.rank is not None:
            out["rank"] = self.rank
        if self.score is not None:
            out["score"] = self.score
        out["reason"] = self.message
        out["class"] = self.reason.value
        return out

    @classmethod
    def from_record(cls, d: dict, scene_id: int | None = None, im_id: int | None = None) -> "Skip":
        """A skip dict of a record (new or from an older cache without ``class``)."""
        return cls(
            reason_of(d),
            d.get("reason", ""),
            d.get("scene_id", scene_id),
            d.get("im_id", im_id),
            d.get("obj_id"),
            d.get("rank"),
            d.get("score"),
        )


#: the messages older code wrote, by the start of the message (anchored: "no mask" inside another
#: message does not count as a missing mask)
_LEGACY = [
    (r"bad detection entry", SkipReason.BAD_DETECTION_ENTRY),
    (r"image unusable", SkipReason.IMAGE_UNUSABLE),
    (r"rgb \(.*\) and depth \(.*\) differ in size", SkipReason.IMAGE_SIZE_MISMATCH),
    (r"no reference for object", SkipReason.NO_REFERENCE),
    (r"reference unusable", SkipReason.REFERENCE_UNUSABLE),
    (r"bad mask", SkipReason.BAD_MASK),
    (r"detection has no mask", SkipReason.NO_MASK),
    (r"mask is \d+x\d+, image is \d+x\d+", SkipReason.MASK_SIZE_MISMATCH),
    (r"empty mask", SkipReason.EMPTY_MASK),
    (r"no valid depth in the mask", SkipReason.NO_VALID_DEPTH),
    (r"estimation refused", SkipReason.ESTIMATION_REFUSED),
    (r"estimation failed", SkipReason.ESTIMATION_FAILED),
    (r"estimation returned a non-finite pose", SkipReason.NON_FINITE_POSE),
    (r"worker failure", SkipReason.WORKER_FAILURE),
    (r"no detection$", SkipReason.NO_DETECTION),
]


def legacy_reason(message: str) -> SkipReason:
    """The class of a message written by older code (no ``class`` field): matched at its start."""
    for pattern, reason in _LEGACY:
        if re.match(pattern, message or ""):
            return reason
    return SkipReason.OTHER


def reason_of(d: dict) -> SkipReason:
    """The class of a skip dict: its ``class`` field, else (an older cache) from its message."""
    cls = d.get("class")
    if cls is not None:
        try:
            return SkipReason(cls)
        except ValueError:
            pass
    return legacy_reason(d.get("reason", ""))
