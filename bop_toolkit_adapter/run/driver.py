"""The run over the targets of a dataset (:func:`run`): images and detections selected, the run
cache resumed, the images estimated by an engine as they finish, the outputs written; wrapped by
the output checks and the lock (:func:`_exclusive_output`, the only place that checks and locks
``--out``: the command line goes through here too)."""

from __future__ import annotations

import functools
import sys
import time
from collections import defaultdict
from contextlib import closing
from pathlib import Path

from tqdm import tqdm

from ..engine import Engine, InProcessEngine, WorkerFailure, WorkerResult, WorkerSpec
from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..integrity.outpath import check_output_path
from ..integrity.runcache import CacheWriter, cache_path
from ..integrity.runlock import RunLock, stale_message
from .process import process_image
from .records import RunResult, _rejected_in, _resumable_records, _write_outputs, check_run_csv
from .scoring import DEFAULT_DETECTIONS_PER_OBJECT
from .selection import TASKS, gt_detections, image_keys, select_all_detections, select_detections, select_images

#: the 6D detection task's cap of estimates per image (BOP 2024; the toolkit scores the 100 best)
MAX_PER_IMAGE = 100
#: ``--score-floor`` default: detections scored below it are not estimated in the detection task
#: (a low-ranked estimate cannot lower an interpolated AP; the floor only saves time)
DEFAULT_SCORE_FLOOR = 0.1


def _plan(dataset: BopDataset, detections, keys, targets_by_image: dict, task: str, per_object, score_floor: float):
    """Per image the detections to estimate, and the target objects without any detection
    (target task only): ({key: [detection, ...]}, [{scene_id, im_id, obj_id, reason}])."""
    dets_by_image = defaultdict(list)
    known = _known_objects(dataset)
    if detections != "gt":
        for d in detections:
            if known is None or int(d.obj_id) in known:  # others: reported by _rejected_in
                dets_by_image[(int(d.scene_id), int(d.im_id))].append(d)
    selected, no_detection = {}, []
    for key in keys:
        if task == "detection":
            dets = gt_detections(dataset, *key, None) if detections == "gt" else dets_by_image.get(key, [])
            selected[key] = select_all_detections(dets, score_floor)
            continue
        tg = targets_by_image[key]
        dets = gt_detections(dataset, *key, tg) if detections == "gt" else dets_by_image.get(key, [])
        selected[key], missing = select_detections(dets, tg, per_object)
        no_detection += [{"scene_id": key[0], "im_id": key[1], "obj_id": o, "reason": "no detection"} for o in missing]
    return selected, no_detection


def _known_objects(dataset) -> set[int] | None:
    """The dataset's obj_ids (None when its parameters do not say)."""
    obj_ids = getattr(getattr(dataset, "params", None), "obj_ids", None)
    return {int(o) for o in obj_ids} if obj_ids else None


def _estimate_images(engine: Engine, spec, tasks: list, writer, records: dict, progress: bool, out_csv: Path) -> None:
    """The images of ``tasks`` [(key, detections)] through ``engine``: each WorkerResult's record, as
    it comes back, appended to the cache (``writer``) and to ``records``; a WorkerFailure (an image
    that failed on every try) is reported (its record in ``records``), not cached; one progress bar
    (images, estimates, skips, the engine's counters)."""
    bar = None
    if progress and tasks:
        bar = tqdm(total=len(tasks), desc=f"run {out_csv.name}", unit="img", file=sys.stderr, dynamic_ncols=True)
    n_est = n_skip = 0
    with closing(engine.imap(spec, tasks)) as results:
        for outcome in results:
            if isinstance(outcome, WorkerFailure):
                rec = outcome.record()
            elif isinstance(outcome, WorkerResult):
                rec = outcome.record
                writer.append(rec)
            else:
                raise TypeError(f"engine {engine.name} yielded {type(outcome).__name__}, not an engine.Outcome")
            records[outcome.key] = rec
            n_est += len(rec.estimates)
            n_skip += len(rec.skips)
            if bar is not None:
                bar.set_postfix(est=n_est, skipped=n_skip, **engine.summary.postfix(), refresh=False)
                bar.update(1)
    if bar is not None:
        bar.close()


def _exclusive_output(fn):
    """Wraps :func:`run`: ``--out`` checked (its name must be the dataset's) before any image is
    estimated, the outputs locked for the run (runlock.RunLock; a stale lock of a dead run is taken
    over and logged), and the CSV checked by the validator at the end (``RunResult.problems``);
    ``RunResult.elapsed_s`` = wall time."""

    @functools.wraps(fn)
    def wrapper(dataset, detections, references, estimator, out_csv, *args, log=print, **kwargs):
        t0 = time.perf_counter()
        out_csv = check_output_path(out_csv, getattr(dataset, "name", None))
        with RunLock(out_csv) as lock:
            if lock.stale:
                log(stale_message(lock.stale, lock.path))
            res = fn(dataset, detections, references, estimator, out_csv, *args, log=log, **kwargs)
        res.problems = check_run_csv(res.out_csv, dataset)
        res.elapsed_s = time.perf_counter() - t0
        return res

    return wrapper


@_exclusive_output
def run(
    dataset: BopDataset,
    detections,
    references,
    estimator,
    out_csv,
    *,
    images=None,
    max_images: int | None = None,
    resume: bool = True,
    progress: bool = True,
    seed: int = 0,
    fingerprint: dict | None = None,
    log=print,
    engine: Engine | None = None,
    per_object: int | None = DEFAULT_DETECTIONS_PER_OBJECT,
    task: str = "target",
    score_floor: float = DEFAULT_SCORE_FLOOR,
    max_per_image: int = MAX_PER_IMAGE,
    prune_detections: bool = True,
) -> RunResult:
    """Run ``estimator`` (``.estimate(reference, rgb, depth_mm, K, mask, bbox=)`` -> PoseEstimate) over the
    BOP19 targets of ``dataset`` (``task`` "target": per target object its ``per_object`` best
    detections, at least inst_count) or the 6D detection task's images (``task`` "detection": every
    detection with score >= ``score_floor``, the CSV keeps the ``max_per_image`` best by the
    combined score, run.scoring). ``detections``: list of detections.Detection, or "gt". ``references``:
    a references.ReferenceProvider (``.get(obj_id)`` -> Reference | None). Writes ``out_csv``, its
    ``.jsonl`` cache, ``_skips.json/.md`` and ``_run.json``; returns a RunResult. ``engine``: where the
    images are estimated (bop_toolkit_adapter.engine; default: in this process); records come back as
    images finish and only this process writes the cache and outputs. ``prune_detections`` (target
    task): a detection whose best possible CSV score cannot enter the ``inst_count`` best rows of its
    object is not estimated (run.process_image; the rows the toolkit keeps are unchanged)."""
    out_csv = Path(out_csv)
    fingerprint = dict(fingerprint or {})
    if task not in TASKS:
        raise BopInputError(f"--task: expected one of {', '.join(TASKS)}, got {task!r}")
    targets_by_image = image_keys(dataset, task)
    keys = select_images(targets_by_image, images, max_images)

    cpath = cache_path(out_csv)
    records = _resumable_records(cpath, fingerprint, dataset, keys, log) if resume else {}
    rejected = _rejected_in(detections, keys, _known_objects(dataset), getattr(dataset, "name", None))
    todo = [k for k in keys if k not in records]
    if records and resume:
        log(f"resuming: {len(keys) - len(todo)} of {len(keys)} images already done ({cpath})")
    writer = CacheWriter(cpath, fingerprint, fresh=not resume or not records)
    selected_all, no_detection = _plan(dataset, detections, keys, targets_by_image, task, per_object, score_floor)
    cap = max_per_image if task == "detection" else None
    extra = {
        "references": references.describe() if hasattr(references, "describe") else str(references),
        "images": [list(k) for k in keys],
    }
    engine = engine or InProcessEngine(threads=None, log=log)
    extra["engine"] = None  # engine.summary.to_dict() when the outputs are written (its place in _run.json)
    prune = task == "target" and prune_detections  # {image: {obj_id: inst_count}} for process_image
    inst_counts = {k: dict(targets_by_image[k]) for k in todo} if prune else None
    spec = WorkerSpec(
        dataset, references, estimator, process_image, seed, threads=engine.threads, inst_counts=inst_counts
    )
    try:
        _estimate_images(engine, spec, [(key, selected_all[key]) for key in todo], writer, records, progress, out_csv)
    except KeyboardInterrupt:
        writer.close()
        records.update(writer.appended)  # an image written to the cache counts, even if Ctrl-C came right after
        done = {k: records[k] for k in keys if k in records}
        _write_outputs(
            out_csv,
            done,
            [n for n in no_detection if (n["scene_id"], n["im_id"]) in done],
            fingerprint,
            {**extra, "engine": engine.summary.to_dict(), "interrupted": True},
            rejected,
            cap,
        )
        log(f"interrupted: {len(done)} of {len(keys)} images written to {out_csv}; run again to resume")
        raise
    writer.close()
    done = {k: records[k] for k in keys}
    extra["references_used"] = {
        str(o): f.source for o, f in sorted(getattr(references, "_frames", {}).items()) if f is not None
    }
    extra["engine"] = engine.summary.to_dict()
    summary_path = _write_outputs(out_csv, done, no_detection, fingerprint, extra, rejected, cap)
    skips = [s for r in done.values() for s in r.image_skips()] + rejected
    return RunResult(
        out_csv, len(done), sum(len(r.estimates) for r in done.values()), skips, no_detection, done, summary_path
    )
