"""The record of one image of a run (:class:`ImageRecord`): what a worker returns for an image, what
the engines hand the driver, what the ``.jsonl`` cache holds (one line each) and what the outputs
(CSV, ``_skips.json`` / ``_skips.md``, ``_run.json``) are written from.

On disk (the cache) a record is the JSON object of :meth:`ImageRecord.to_json`, in this key order
(the layout every cache of version 2 has; an older record lacks what came later)::

    {"scene_id": int, "im_id": int, "time": float s,
     "estimates": [{"obj_id", "rank", "score", "det_score", "pose_score", "R": 9 floats (row-major),
                    "t": 3 floats mm, "wall_s": s, "timings": {stage: s}, "n_hypotheses",
                    ["gate", "evidence"]}],
     "skips": [{"obj_id", ["rank", "score",] "reason": one-line message, "class": SkipReason value}],
     "pruned": [{"obj_id", "rank", "score", "bound", "kept_min"}],
     "inputs": {file: sha256}}

:meth:`ImageRecord.from_json` reads it back and :meth:`ImageRecord.to_json` gives the same object
again (same keys, same order, same values), for the records of today and of older caches alike
(written before ``pruned`` or a skip's ``class`` existed, or with keys this code does not know:
they are kept in ``extra``), so that a resumed run from an old cache writes what it wrote before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .skips import Skip

#: the keys of a record this code knows, in the order they are written
KNOWN_KEYS = ("scene_id", "im_id", "time", "estimates", "skips", "pruned", "inputs", "failed")
#: the fields every estimate of a cache record has (older records lack det_score / pose_score / ...)
ESTIMATE_KEYS = ("obj_id", "rank", "score", "R", "t", "wall_s")


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def record_problem(rec) -> str | None:
    """Why the JSON object ``rec`` is not a valid image record (None when it is)."""
    if not isinstance(rec, dict):
        return "not a JSON object"
    for k in ("scene_id", "im_id"):
        if not isinstance(rec.get(k), int) or isinstance(rec.get(k), bool) or rec[k] < 0:
            return f"'{k}' is not an image id"
    if not _finite(rec.get("time")):
        return "'time' is not a number"
    if not isinstance(rec.get("estimates"), list) or not isinstance(rec.get("skips"), list):
        return "'estimates' / 'skips' missing"
    for e in rec["estimates"]:
        if not isinstance(e, dict) or not all(k in e for k in ESTIMATE_KEYS):
            return "an estimate lacks fields"
        R, t = e["R"], e["t"]
        if (
            not isinstance(R, list)
            or len(R) != 9
            or not isinstance(t, list)
            or len(t) != 3
            or not all(_finite(v) for v in R + t)
            or not _finite(e["score"])
        ):
            return "an estimate has a bad pose or score"
    for s in rec["skips"]:
        if not isinstance(s, dict) or not isinstance(s.get("reason"), str):
            return "a skip lacks its reason"
    if "pruned" in rec and not isinstance(rec["pruned"], list):
        return "'pruned' is not a list"
    return None


@dataclass(frozen=True)
class ImageRecord:
    """One image of a run, estimated (or skipped, or failed on every try). Frozen: its fields are
    not reassigned once built (``run.process_image`` builds it when the image is done; the lists
    are stored as tuples); the entries are the cache's JSON objects (the module docstring gives
    their keys and units) and, like ``inputs`` and ``extra``, plain dicts (picklable: records cross
    process pipes and Ray), not to be changed.

    ``scene_id``, ``im_id``: the image. ``time_s``: the CSV's time column for every row of the
    image (s): the estimates' wall times plus the detector's time (JSON ``time``). ``estimates``:
    one per estimated detection, in the detector's order (``R`` row-major 3x3, ``t`` in mm, ``score``
    the CSV score, ``wall_s`` s). ``skips``: the image's skips (an image-level skip has no
    ``rank``), each a :meth:`skips.Skip.record` dict whose ``class`` is a ``SkipReason`` value.
    ``pruned``: the detections not estimated because they could not be kept (target task), None for
    a record of a cache written before pruning existed (no ``pruned`` key). ``inputs``: sha256 of the
    image's files (a resume recomputes an image whose files changed), None when they could not be
    read. ``failed``: the image failed on every try (``engine.worker.WorkerFailure.record``): it is
    reported but never cached. ``extra``: keys of a cache record this code does not know, kept so
    that the record is written back as it was read."""

    scene_id: int
    im_id: int
    time_s: float = 0.0
    estimates: tuple[dict, ...] = ()
    skips: tuple[dict, ...] = ()
    pruned: tuple[dict, ...] | None = ()
    inputs: dict | None = None
    failed: bool = False
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "estimates", tuple(self.estimates))
        object.__setattr__(self, "skips", tuple(self.skips))
        if self.pruned is not None:
            object.__setattr__(self, "pruned", tuple(self.pruned))
        object.__setattr__(self, "extra", dict(self.extra))

    @property
    def key(self) -> tuple[int, int]:
        """(scene_id, im_id)."""
        return (self.scene_id, self.im_id)

    def image_skips(self) -> list[dict]:
        """The skips with the image's ids first (the dicts of ``_skips.json``)."""
        return [{"scene_id": self.scene_id, "im_id": self.im_id, **s} for s in self.skips]

    def typed_skips(self) -> list[Skip]:
        """The skips as :class:`skips.Skip` (class from the record's ``class``, or for an older
        cache's record from its message)."""
        return [Skip.from_record(s, self.scene_id, self.im_id) for s in self.skips]

    def to_json(self) -> dict:
        """The cache's JSON object (the module docstring's layout and key order)."""
        out = {
            "scene_id": self.scene_id,
            "im_id": self.im_id,
            "time": self.time_s,
            "estimates": list(self.estimates),
            "skips": list(self.skips),
        }
        if self.pruned is not None:
            out["pruned"] = list(self.pruned)
        if self.inputs is not None:
            out["inputs"] = self.inputs
        if self.failed:
            out["failed"] = True
        out.update(self.extra)
        return out

    @classmethod
    def from_json(cls, d: dict) -> ImageRecord:
        """A record from the cache's JSON object (today's layout or an older one); ValueError naming
        what is wrong when it is not a valid record (:func:`record_problem`)."""
        why = record_problem(d)
        if why is not None:
            raise ValueError(f"not an image record: {why}")
        return cls(
            scene_id=d["scene_id"],
            im_id=d["im_id"],
            time_s=d["time"],
            estimates=d["estimates"],
            skips=d["skips"],
            pruned=d.get("pruned"),
            inputs=d.get("inputs"),
            failed=bool(d.get("failed", False)),
            extra={k: v for k, v in d.items() if k not in KNOWN_KEYS},
        )

    @classmethod
    def coerce(cls, rec) -> ImageRecord:
        """``rec`` itself, or the record of a JSON-layout dict (what a ``WorkerSpec.process`` of
        older code returns)."""
        return rec if isinstance(rec, cls) else cls.from_json(rec)
