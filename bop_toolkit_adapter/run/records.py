"""The records of a run and what is written from them: cache records -> CSV estimates, the
``_skips.json`` / ``_skips.md`` / ``_run.json`` files (each atomic, bop_oneviewall.io), the resumable
records of a cache, the refused detection entries as skips, and the final check of the CSV."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bop_oneviewall.io import atomic_write_text

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..formats.submission import Estimate, validate_csv, write_csv
from ..integrity.fingerprint import image_hashes
from ..integrity.image_record import ImageRecord
from ..integrity.runcache import cache_path, read_cache
from ..integrity.skips import Skip, SkipReason, one_line, reason_of


@dataclass
class RunResult:
    """What :func:`run.driver.run` did: the CSV written, its images and estimates, the skips
    (``_skips.json``'s dicts), the target objects without a detection, the records
    ({(scene_id, im_id): ImageRecord}) the outputs were written from."""

    out_csv: Path
    n_images: int
    n_estimates: int
    skips: list[dict]
    no_detection: list[dict]
    records: dict[tuple[int, int], ImageRecord]
    summary_path: Path | None = None
    problems: list = field(default_factory=list)  # validator errors of the written CSV
    elapsed_s: float = 0.0


def records_to_estimates(records: dict[tuple[int, int], ImageRecord], max_per_image: int | None = None) -> list:
    """Image records -> submission.Estimate list, sorted by (scene, image, object, rank);
    ``max_per_image``: only the best-scored estimates of each image (the 6D detection task's 100;
    ties: the (object, rank) order)."""
    out = []
    for key in sorted(records):
        rec = records[key]
        ests = sorted(rec.estimates, key=lambda e: (e["obj_id"], e["rank"]))
        if max_per_image is not None and len(ests) > max_per_image:
            kept = sorted(range(len(ests)), key=lambda i: (-ests[i]["score"], i))[:max_per_image]
            ests = [ests[i] for i in sorted(kept)]
        for e in ests:
            out.append(
                Estimate(
                    rec.scene_id,
                    rec.im_id,
                    e["obj_id"],
                    e["score"],
                    np.asarray(e["R"], np.float64).reshape(3, 3),
                    np.asarray(e["t"], np.float64),
                    float(rec.time_s),
                )
            )
    return out


def _write_outputs(
    out_csv: Path,
    records: dict,
    no_detection: list[dict],
    fingerprint: dict,
    extra: dict,
    rejected: list[dict] = (),
    max_per_image: int | None = None,
) -> Path:
    """The CSV, ``_skips.json``/``_skips.md`` (image and detection skips, then the detection-file
    entries that were refused, ``rejected``) and ``_run.json``, each atomic. A failed write is a
    BopInputError that says the finished images are kept in the cache."""
    try:
        return _write_outputs_unchecked(
            out_csv, records, no_detection, fingerprint, extra, list(rejected), max_per_image
        )
    except OSError as exc:
        raise BopInputError(
            f"cannot write the results ({exc.strerror or exc}); the finished images are kept in "
            f"{cache_path(out_csv)}: fix the output folder and run the same command again",
            getattr(exc, "filename", None) or out_csv,
        ) from None


def _write_outputs_unchecked(
    out_csv: Path,
    records: dict,
    no_detection: list[dict],
    fingerprint: dict,
    extra: dict,
    rejected: list[dict],
    max_per_image: int | None = None,
) -> Path:
    out_csv = Path(out_csv)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    write_csv(out_csv, records_to_estimates(records, max_per_image))
    skips = [s for k in sorted(records) for s in records[k].image_skips()] + rejected
    stem = out_csv.with_name(out_csv.stem)
    by_reason = skip_counts(skips)
    atomic_write_text(
        Path(f"{stem}_skips.json"),
        json.dumps({"skips": skips, "no_detection": no_detection, "counts": dict(by_reason)}, indent=1),
    )
    atomic_write_text(Path(f"{stem}_skips.md"), skips_markdown(out_csv.name, skips, no_detection, by_reason))
    timings = defaultdict(list)
    for r in records.values():
        for e in r.estimates:
            timings["total"].append(e["wall_s"])
            for k, v in e["timings"].items():
                timings[k].append(v)
    summary = {
        "run": fingerprint,
        "n_images": len(records),
        "n_estimates": sum(len(r.estimates) for r in records.values()),
        "n_skipped": len(skips),
        # detections not estimated because they could not be kept (run.process_image, target task)
        "n_pruned": sum(len(r.pruned or ()) for r in records.values()),
        "n_targets_without_detection": len(no_detection),
        "median_s_per_detection": {k: float(np.median(v)) for k, v in timings.items()},
        **extra,
    }
    path = Path(f"{stem}_run.json")
    atomic_write_text(path, json.dumps(summary, indent=1))
    return path


def skip_class(skip: dict) -> str:
    """The class of a skip dict (skips.SkipReason value: its ``class`` field; a record of an older
    cache without one is classified from the start of its message)."""
    return reason_of(skip).value


def skip_counts(skips: list[dict]) -> Counter:
    """{class: count} of skip dicts (the counts of ``_skips.json`` / ``_skips.md`` / the summary line)."""
    return Counter(skip_class(s) for s in skips)


#: targets without a detection: at most this many images are named per object in ``_skips.md``
NO_DETECTION_IMAGES_SHOWN = 10


def skips_markdown(csv_name: str, skips: list[dict], no_detection: list[dict], by_reason: Counter) -> str:
    """``_skips.md``: the counts by class, one row per skip (scene, image, object, class, one-line
    reason), then the target objects without a detection, per object (count and the first images)."""
    lines = [
        f"# Skipped inputs of {csv_name}",
        "",
        f"{len(skips)} detections/images skipped, {len(no_detection)} target objects without a detection.",
        "",
    ]
    if by_reason:
        lines += ["| reason | count |", "|---|---|"] + [f"| {r} | {c} |" for r, c in by_reason.most_common()] + [""]
    if skips:
        dash = lambda v: v if v is not None else "-"  # noqa: E731
        lines += ["| scene | image | object | reason |", "|---|---|---|---|"]
        lines += [
            f"| {dash(s['scene_id'])} | {dash(s['im_id'])} | {dash(s['obj_id'])} | "
            f"{one_line(s['reason']).replace('|', '/')} |"
            for s in skips
        ]
        lines.append("")
    if no_detection:
        per_obj = defaultdict(list)
        for n in no_detection:
            per_obj[n["obj_id"]].append(f"{n['scene_id']}/{n['im_id']}")
        n_show = NO_DETECTION_IMAGES_SHOWN
        lines += [
            "## Target objects without a detection",
            "",
            f"Per object: the number of target images in which no detection of it was found, and the "
            f"first {n_show} of them (scene/image; all are in the ``no_detection`` list of _skips.json).",
            "",
            "| object | images | first images |",
            "|---|---|---|",
        ]
        for obj in sorted(per_obj, key=lambda o: (o is None, o)):
            ims = per_obj[obj]
            more = f" (+{len(ims) - n_show} more)" if len(ims) > n_show else ""
            lines.append(f"| {obj} | {len(ims)} | {', '.join(ims[:n_show])}{more} |")
    return "\n".join(lines).rstrip("\n") + "\n"


def _resumable_records(cpath: Path, fingerprint: dict, dataset: BopDataset, keys, log) -> dict[tuple, ImageRecord]:
    """The cache's finished images (same fingerprint), less those whose image files changed since
    (their sha256 in the record differs from the file's now): those are recomputed, with a warning."""
    records = read_cache(cpath, fingerprint, log=log)
    wanted = set(keys)
    for key in sorted(k for k in records if k in wanted and records[k].inputs is not None):
        try:
            now = image_hashes(dataset.scene(key[0]), key[1])
        except BopInputError:
            now = None
        if now != records[key].inputs:
            log(
                f"warning: the image files of scene {key[0]} image {key[1]} changed since they were estimated; "
                f"recomputing that image"
            )
            del records[key]
    return records


def _rejected_in(detections, keys, obj_ids=None, dataset_name: str | None = None) -> list[dict]:
    """Entries of the detections file that were refused (``detections.rejected``), as skips, for
    the images of this run (and entries whose image is unknown); with ``obj_ids`` (the dataset's
    objects) also the entries of those images whose category_id is none of them (class
    ``unknown object``: the run does not use them). Each names the file, line and entry index."""
    wanted = set(keys)
    out = []
    for r in getattr(detections, "rejected", None) or []:
        key = (r.get("scene_id"), r.get("im_id"))
        if None in key or key in wanted:
            why = f"bad detection entry: {r['reason']}"
            out.append(Skip(SkipReason.BAD_DETECTION_ENTRY, why, *key, r.get("obj_id")).record(with_image=True))
    if obj_ids is not None and detections != "gt":
        known = {int(o) for o in obj_ids}
        shown = ", ".join(str(o) for o in sorted(known))
        for d in unknown_object_detections(detections, known):
            key = (int(d.scene_id), int(d.im_id))
            if key in wanted:
                why = (
                    f"{d.source or 'detection'}: category_id {d.obj_id} is not an object of dataset "
                    f"'{dataset_name or '?'}' (objects {shown}); entry not used"
                )
                out.append(Skip(SkipReason.UNKNOWN_OBJECT, why, *key, int(d.obj_id)).record(with_image=True))
    return out


def unknown_object_detections(detections, known: set[int]) -> list:
    """The detections whose object is not in ``known`` (the dataset's obj_ids)."""
    if detections == "gt":
        return []
    return [d for d in detections if int(d.obj_id) not in known]


def check_run_csv(out_csv: Path, dataset: BopDataset) -> list:
    """Errors of the validator (submission.validate_csv, as ``bop-oneviewall check``) on the CSV the
    run wrote; an empty list = valid."""
    obj_ids = getattr(getattr(dataset, "params", None), "obj_ids", None)
    return [p for p in validate_csv(out_csv, obj_ids=obj_ids) if p.severity == "error"]
