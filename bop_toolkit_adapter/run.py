"""``bop-oneviewall run``: OneViewAll over the BOP19 targets of a dataset.

For every image of ``test_targets_bop19.json`` (optionally restricted by ``--images`` /
``--max-images``), and every target object of it, the ``inst_count`` highest-scored detections of
that object are estimated (``--detections gt`` = the GT visible masks of its ``inst_count`` most
visible instances, an oracle for debugging). Results are written as a BOP19 CSV.

Resume: each finished image is appended (and fsync'ed) to ``<out>.jsonl`` next to the output; a
second run with the same fingerprint skips those images. The CSV is written atomically from that
cache at the end and on interruption (Ctrl-C, SIGTERM), so an interrupted run leaves a valid CSV of
its finished images. The fingerprint (bop_toolkit_adapter.fingerprint) holds the settings, the code
version (commit, dirty flag), the full PipelineConfig, and sha256 hashes of the detections file, the
references and the dataset files read; any difference refuses the resume, field by field, with how
to start fresh (``--no-resume``) or write elsewhere (``--out``). Each image record holds the hashes
of its image files: a changed image is recomputed. A cut last cache line is redone, a corrupt line
is skipped with a warning and its image redone (bop_toolkit_adapter.runcache).

Integrity: ``--out`` is checked before any work (bop_toolkit_adapter.outpath) and locked for the
run (``<out stem>.lock``, bop_toolkit_adapter.runlock): a second run on the same outputs is refused
naming the first; the lock of a killed run is taken over. The CSV is checked with the validator of
``bop-oneviewall check`` at the end. Exit status: 0 = a valid CSV with estimates, 1 = nothing was
estimated or the CSV fails the check, 2 = bad input or an unusable or locked ``--out``, 130 =
interrupted (finished images kept).

Skips: images or detections that cannot be used (image files missing or unreadable, a bad
scene_camera entry, no mask, empty mask, no valid depth in the mask, an object without a usable
reference, an entry of the detections file that fails its checks) are reported, not fatal, and cost
that entry, image or object only: ``<out stem>_skips.json`` / ``_skips.md`` list (scene, image,
object, reason); target objects without any detection are listed there too (as ``no detection``).

Time column: per image, the sum of the wall-clock times of ``OneViewAll.estimate`` of its
detections (reference preparation and image loading excluded), plus the detector's time for that
image (``time`` of the detection file, the same for all its detections; 0 for ``gt``). Every row
of an image carries the same time. The score column is the detection score (``gt``: visib_fract);
the method's own pose score is kept in the cache.

Determinism: the torch RNG is reseeded before each detection from (seed, scene, image, object,
rank), so a resumed run gives the same CSV as an uninterrupted one.
"""
from __future__ import annotations

import argparse
import functools
import json
import signal
import sys
import threading
import time
from collections import Counter, defaultdict
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bop_oneviewall.io import atomic_write_text

from .dataset import BopDataset
from .engine import EstimatorFactory, InProcessEngine, WorkerSpec, make_engine
from .engine import add_arguments as add_engine_arguments
from .errors import BopInputError
from .fingerprint import (code_version, config_record, dataset_files, folder_hashes, image_hashes, references_record,
                          sha256_file)
from .outpath import check_output_path
from .runcache import CACHE_VERSION, CacheWriter, cache_path, read_cache  # noqa: F401  (re-exported)
from .runlock import RunLock, stale_message


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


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
            raise BopInputError(f"--images: no BOP19 target in image(s) {', '.join(f'{s}/{i}' if s is not None else str(i) for s, i in lost)}")
    if max_images is not None:
        keys = keys[: max(0, int(max_images))]
    return keys


def select_detections(dets, targets: dict[int, int]) -> tuple[list, list[int]]:
    """For one image: per target object (``targets`` = {obj_id: inst_count}) its ``inst_count``
    top-scored detections (ties: file order). Returns (selected detections in (obj_id, rank) order,
    target objects without any detection)."""
    by_obj = defaultdict(list)
    for i, d in enumerate(dets):
        if int(d.obj_id) in targets:
            by_obj[int(d.obj_id)].append((-float(d.score), i, d))
    selected, missing = [], []
    for obj_id in sorted(targets):
        lst = sorted(by_obj.get(obj_id, []), key=lambda x: (x[0], x[1]))
        if not lst:
            missing.append(obj_id)
        selected.extend(d for _, _, d in lst[: targets[obj_id]])
    return selected, missing


def gt_detections(dataset: BopDataset, scene_id: int, im_id: int, targets: dict[int, int]) -> list[GtDetection]:
    """Oracle detections of one image: per target object its inst_count most visible GT instances."""
    scene = dataset.scene(scene_id)
    out = []
    for g in scene.gt.get(im_id, []):
        if g.obj_id in targets:
            vf = float(g.visib_fract) if g.visib_fract is not None else 1.0
            out.append(GtDetection(scene_id, im_id, g.obj_id, vf, tuple(g.bbox_visib or (0, 0, 0, 0)), 0.0,
                                   g.gt_id, scene))
    return out


# --------------------------------------------------------------------------------------------
# Cache (JSONL, one line per finished image)
# --------------------------------------------------------------------------------------------


# cache_path, read_cache, CacheWriter: bop_toolkit_adapter.runcache (tolerant reading, repair)
_CacheWriter = CacheWriter


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


@dataclass
class RunResult:
    out_csv: Path
    n_images: int
    n_estimates: int
    skips: list[dict]
    no_detection: list[dict]
    records: dict
    summary_path: Path | None = None
    problems: list = field(default_factory=list)  # validator errors of the written CSV
    elapsed_s: float = 0.0


def _np(x):
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _seed_for(seed: int, scene_id: int, im_id: int, obj_id: int, rank: int) -> int:
    return (int(seed) * 1_000_003 + scene_id * 7_919_777 + im_id * 10_007 + obj_id * 101 + rank) % (2 ** 31)


def process_image(dataset: BopDataset, scene_id: int, im_id: int, dets: list, references, estimator,
                  seed: int = 0) -> dict:
    """Estimate the selected detections ``dets`` of one image. Returns the cache record:
    {scene_id, im_id, time, estimates: [...], skips: [{obj_id, reason}]}."""
    import torch

    rec = {"scene_id": scene_id, "im_id": im_id, "time": 0.0, "estimates": [], "skips": []}
    try:
        scene = dataset.scene(scene_id)
        rec["inputs"] = image_hashes(scene, im_id)  # sha256 of the image files: a resume redoes changed images
        rgb = scene.rgb(im_id)
        depth = scene.depth_mm(im_id)
        K = scene.K(im_id)
    except BopInputError as exc:
        rec["skips"].append({"obj_id": None, "reason": f"image unusable: {exc}"})
        return rec
    if rgb.shape[:2] != depth.shape[:2]:
        rec["skips"].append({"obj_id": None, "reason": f"rgb {rgb.shape[:2]} and depth {depth.shape[:2]} differ in size"})
        return rec
    valid_depth = depth > 0
    est_time = 0.0
    ranks = Counter()
    for det in dets:
        obj_id = int(det.obj_id)
        rank = ranks[obj_id]
        ranks[obj_id] += 1
        skip = lambda reason: rec["skips"].append({"obj_id": obj_id, "rank": rank, "score": float(det.score),
                                                   "reason": reason})
        try:
            ref = references.get(obj_id)
        except BopInputError as exc:
            skip(f"reference unusable: {exc}")
            continue
        if ref is None:
            skip(f"no reference for object {obj_id}" + (f" ({references.missing[obj_id]})"
                                                        if obj_id in getattr(references, "missing", {}) else ""))
            continue
        try:
            mask = det.mask
        except BopInputError as exc:
            skip(f"bad mask: {exc}")
            continue
        if mask is None:
            skip("detection has no mask")
            continue
        mask = np.asarray(mask).astype(bool)
        if mask.shape != depth.shape:
            skip(f"mask is {mask.shape[1]}x{mask.shape[0]}, image is {depth.shape[1]}x{depth.shape[0]}")
            continue
        n_mask = int(mask.sum())
        if n_mask == 0:
            skip("empty mask")
            continue
        if not (mask & valid_depth).any():
            skip("no valid depth in the mask")
            continue
        torch.manual_seed(_seed_for(seed, scene_id, im_id, obj_id, rank))
        t0 = time.perf_counter()
        try:
            est = estimator.estimate(ref, rgb, depth, K, mask, bbox=tuple(det.bbox) if det.bbox is not None else None)
        except (BopInputError, RuntimeError, ValueError, FloatingPointError, IndexError) as exc:
            skip(_estimation_skip(exc))  # costs this detection only
            continue
        dt = time.perf_counter() - t0
        est_time += dt
        R, t = _np(est.R).reshape(3, 3), _np(est.t).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            skip("estimation returned a non-finite pose")
            continue
        rec["estimates"].append({
            "obj_id": obj_id, "rank": rank, "score": float(det.score), "pose_score": float(est.score),
            "R": R.reshape(-1).tolist(), "t": t.tolist(), "wall_s": dt,
            "timings": {k: float(v) for k, v in (getattr(est, "timings", None) or {}).items()},
            "n_hypotheses": int(getattr(est, "n_hypotheses", 0) or 0),
        })
    # the detector's time for the image (one value per image in CNOS files; -1 = unknown -> 0)
    det_time = max([float(getattr(d, "time", 0.0) or 0.0) for d in dets] + [0.0])
    rec["time"] = est_time + det_time
    return rec


def _estimation_skip(exc: Exception) -> str:
    """The skip reason of a detection the estimator refused (BopInputError) or failed on."""
    if isinstance(exc, BopInputError):
        return f"estimation refused the input: {exc}"
    return f"estimation failed: {type(exc).__name__}: {str(exc)[:300]}"


def records_to_estimates(records: dict) -> list:
    """Cache records -> submission.Estimate list, sorted by (scene, image, object, rank)."""
    from .submission import Estimate

    out = []
    for key in sorted(records):
        rec = records[key]
        for e in sorted(rec["estimates"], key=lambda e: (e["obj_id"], e["rank"])):
            out.append(Estimate(rec["scene_id"], rec["im_id"], e["obj_id"], e["score"],
                                np.asarray(e["R"], np.float64).reshape(3, 3), np.asarray(e["t"], np.float64),
                                float(rec["time"])))
    return out


def _write_outputs(out_csv: Path, records: dict, no_detection: list[dict], fingerprint: dict, extra: dict,
                   rejected: list[dict] = ()) -> Path:
    """The CSV, ``_skips.json``/``_skips.md`` (image and detection skips, then the detection-file
    entries that were refused, ``rejected``) and ``_run.json``, each atomic. A failed write is a
    BopInputError that says the finished images are kept in the cache."""
    try:
        return _write_outputs_unchecked(out_csv, records, no_detection, fingerprint, extra, list(rejected))
    except OSError as exc:
        raise BopInputError(f"cannot write the results ({exc.strerror or exc}); the finished images are kept in "
                            f"{cache_path(out_csv)}: fix the output folder and run the same command again",
                            getattr(exc, "filename", None) or out_csv) from None


def _write_outputs_unchecked(out_csv: Path, records: dict, no_detection: list[dict], fingerprint: dict,
                             extra: dict, rejected: list[dict]) -> Path:
    from .submission import write_csv

    out_csv = Path(out_csv)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    write_csv(out_csv, records_to_estimates(records))
    skips = [{"scene_id": r["scene_id"], "im_id": r["im_id"], **s} for k in sorted(records) for r in [records[k]]
             for s in r["skips"]] + rejected
    stem = out_csv.with_name(out_csv.stem)
    by_reason = Counter(_reason_class(s["reason"]) for s in skips)
    atomic_write_text(Path(f"{stem}_skips.json"), json.dumps(
        {"skips": skips, "no_detection": no_detection, "counts": dict(by_reason)}, indent=1))
    lines = [f"# Skipped inputs of {out_csv.name}", "",
             f"{len(skips)} detections/images skipped, {len(no_detection)} target objects without a detection.", ""]
    if by_reason:
        lines += ["| reason | count |", "|---|---|"] + [f"| {r} | {c} |" for r, c in by_reason.most_common()] + [""]
    if skips:
        dash = lambda v: v if v is not None else "-"  # noqa: E731
        lines += ["| scene | image | object | reason |", "|---|---|---|---|"]
        lines += [f"| {dash(s['scene_id'])} | {dash(s['im_id'])} | {dash(s['obj_id'])} | "
                  f"{s['reason'].replace('|', '/')} |" for s in skips]
    atomic_write_text(Path(f"{stem}_skips.md"), "\n".join(lines) + "\n")
    timings = defaultdict(list)
    for r in records.values():
        for e in r["estimates"]:
            timings["total"].append(e["wall_s"])
            for k, v in e["timings"].items():
                timings[k].append(v)
    summary = {"run": fingerprint, "n_images": len(records),
               "n_estimates": sum(len(r["estimates"]) for r in records.values()),
               "n_skipped": len(skips), "n_targets_without_detection": len(no_detection),
               "median_s_per_detection": {k: float(np.median(v)) for k, v in timings.items()},
               **extra}
    path = Path(f"{stem}_run.json")
    atomic_write_text(path, json.dumps(summary, indent=1))
    return path


def _reason_class(reason: str) -> str:
    for key in ("bad detection entry", "image unusable", "no reference", "reference unusable", "bad mask", "no mask",
                "empty mask", "no valid depth", "estimation refused", "estimation failed", "non-finite", "differ in size", "mask is"):
        if key in reason:
            return key
    return reason[:40]


# --------------------------------------------------------------------------------------------
# Run integrity: exclusive output, resume checks, the final check of the CSV
# --------------------------------------------------------------------------------------------


def _resumable_records(cpath: Path, fingerprint: dict, dataset: BopDataset, keys, log) -> dict:
    """The cache's finished images (same fingerprint), less those whose image files changed since
    (their sha256 in the record differs from the file's now): those are recomputed, with a warning."""
    records = read_cache(cpath, fingerprint, log=log)
    wanted = set(keys)
    for key in sorted(k for k in records if k in wanted and "inputs" in records[k]):
        try:
            now = image_hashes(dataset.scene(key[0]), key[1])
        except BopInputError:
            now = None
        if now != records[key]["inputs"]:
            log(f"warning: the image files of scene {key[0]} image {key[1]} changed since they were estimated; "
                f"recomputing that image")
            del records[key]
    return records


def _rejected_in(detections, keys) -> list[dict]:
    """Entries of the detections file that were refused (``detections.rejected``), as skips, for
    the images of this run (and entries whose image is unknown)."""
    wanted = set(keys)
    out = []
    for r in getattr(detections, "rejected", None) or []:
        key = (r.get("scene_id"), r.get("im_id"))
        if None in key or key in wanted:
            out.append({"scene_id": key[0], "im_id": key[1], "obj_id": r.get("obj_id"),
                        "reason": f"bad detection entry: {r['reason']}"})
    return out


def check_run_csv(out_csv: Path, dataset: BopDataset) -> list:
    """Errors of the validator (submission.validate_csv, as ``bop-oneviewall check``) on the CSV the
    run wrote; an empty list = valid."""
    from .submission import validate_csv

    obj_ids = getattr(getattr(dataset, "params", None), "obj_ids", None)
    return [p for p in validate_csv(out_csv, obj_ids=obj_ids) if p.severity == "error"]


def _exclusive_output(fn):
    """Wraps :func:`run`: ``--out`` checked before any work, the outputs locked for the run
    (runlock.RunLock; a stale lock of a dead run is taken over and logged), and the CSV checked by
    the validator at the end (``RunResult.problems``); ``RunResult.elapsed_s`` = wall time."""

    @functools.wraps(fn)
    def wrapper(dataset, detections, references, estimator, out_csv, *args, log=print, **kwargs):
        t0 = time.perf_counter()
        out_csv = check_output_path(out_csv)
        with RunLock(out_csv) as lock:
            if lock.stale:
                log(stale_message(lock.stale, lock.path))
            res = fn(dataset, detections, references, estimator, out_csv, *args, log=log, **kwargs)
        res.problems = check_run_csv(res.out_csv, dataset)
        res.elapsed_s = time.perf_counter() - t0
        return res

    return wrapper


@_exclusive_output
def run(dataset: BopDataset, detections, references, estimator, out_csv, *, images=None,
        max_images: int | None = None, resume: bool = True, progress: bool = True, seed: int = 0,
        fingerprint: dict | None = None, log=print, engine=None) -> RunResult:
    """Run ``estimator`` (``.estimate(reference, rgb, depth_mm, K, mask, bbox=)`` -> PoseEstimate) over the
    BOP19 targets of ``dataset``. ``detections``: list of detections.Detection, or "gt". ``references``:
    a references.ReferenceProvider (``.get(obj_id)`` -> Reference | None). Writes ``out_csv``, its
    ``.jsonl`` cache, ``_skips.json/.md`` and ``_run.json``; returns a RunResult. ``engine``: where the
    images are estimated (bop_toolkit_adapter.engine; default: in this process); records come back as
    images finish and only this process writes the cache and outputs."""
    out_csv = Path(out_csv)
    fingerprint = dict(fingerprint or {})
    targets_by_image: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for tg in dataset.targets():
        targets_by_image[(tg.scene_id, tg.im_id)][tg.obj_id] = tg.inst_count
    keys = select_images(targets_by_image, images, max_images)
    dets_by_image = defaultdict(list)
    if detections != "gt":
        for d in detections:
            dets_by_image[(int(d.scene_id), int(d.im_id))].append(d)

    cpath = cache_path(out_csv)
    records = _resumable_records(cpath, fingerprint, dataset, keys, log) if resume else {}
    rejected = _rejected_in(detections, keys)
    todo = [k for k in keys if k not in records]
    if records and resume:
        log(f"resuming: {len(keys) - len(todo)} of {len(keys)} images already done ({cpath})")
    writer = _CacheWriter(cpath, fingerprint, fresh=not resume or not records)
    no_detection: list[dict] = []
    selected_all = {}
    for key in keys:
        tg = targets_by_image[key]
        dets = gt_detections(dataset, *key, tg) if detections == "gt" else dets_by_image.get(key, [])
        sel, missing = select_detections(dets, tg)
        selected_all[key] = sel
        no_detection += [{"scene_id": key[0], "im_id": key[1], "obj_id": o, "reason": "no detection"} for o in missing]
    extra = {"references": references.describe() if hasattr(references, "describe") else str(references),
             "images": [list(k) for k in keys]}
    engine = engine or InProcessEngine(threads=None, log=log)
    extra["engine"] = engine.summary  # filled in as the run goes
    spec = WorkerSpec(dataset, references, estimator, process_image, seed, threads=engine.threads)
    try:
        bar = None
        if progress and todo:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=f"run {out_csv.name}", unit="img", file=sys.stderr, dynamic_ncols=True)
        n_est = n_skip = 0
        with closing(engine.imap(spec, [(key, selected_all[key]) for key in todo])) as results:
            for key, rec in results:
                if not rec.get("failed"):  # an image that failed on every try is reported, not cached
                    writer.append(rec)
                records[key] = rec
                n_est += len(rec["estimates"])
                n_skip += len(rec["skips"])
                if bar is not None:
                    bar.set_postfix(est=n_est, skipped=n_skip, **engine.summary.postfix(), refresh=False)
                    bar.update(1)
        if bar is not None:
            bar.close()
    except KeyboardInterrupt:
        writer.close()
        records.update(writer.appended)  # an image written to the cache counts, even if Ctrl-C came right after
        done = {k: records[k] for k in keys if k in records}
        _write_outputs(out_csv, done, [n for n in no_detection if (n["scene_id"], n["im_id"]) in done],
                       fingerprint, {**extra, "interrupted": True}, rejected)
        log(f"interrupted: {len(done)} of {len(keys)} images written to {out_csv}; run again to resume")
        raise
    writer.close()
    done = {k: records[k] for k in keys}
    extra["references_used"] = {str(o): f.source for o, f in sorted(getattr(references, "_frames", {}).items())
                                if f is not None}
    summary_path = _write_outputs(out_csv, done, no_detection, fingerprint, extra, rejected)
    skips = [{"scene_id": r["scene_id"], "im_id": r["im_id"], **s} for r in done.values() for s in r["skips"]]
    skips += rejected
    return RunResult(out_csv, len(done), sum(len(r["estimates"]) for r in done.values()), skips, no_detection, done,
                     summary_path)


# --------------------------------------------------------------------------------------------
# Building the method and the CLI
# --------------------------------------------------------------------------------------------


def make_config(mode="standard", refiner="icp", scorer="geometric", mirror_fusion="auto", device=None, seed=0,
                weights_dir=None, **extra):
    """bop_oneviewall.config.PipelineConfig from CLI values (only fields it knows are passed)."""
    import dataclasses

    from bop_oneviewall.config import PipelineConfig

    values = dict(mode=mode, refiner=refiner, scorer=scorer, mirror_fusion=mirror_fusion, seed=seed, **extra)
    if device:
        values["device"] = device
    if weights_dir:
        values["weights_dir"] = str(weights_dir)
    if dataclasses.is_dataclass(PipelineConfig):
        names = {f.name for f in dataclasses.fields(PipelineConfig)}
        unknown = set(values) - names
        if unknown:
            raise BopInputError(f"PipelineConfig has no option(s) {sorted(unknown)}")
    if hasattr(PipelineConfig, "for_mode"):
        return PipelineConfig.for_mode(**values)
    return PipelineConfig(**values)


def make_estimator(config):
    from bop_oneviewall.pipeline import OneViewAll

    return OneViewAll(config)


def load_detections_arg(spec: str):
    """``--detections FILE|gt``. A file is read entry by entry (detections.read_detections_file): a
    bad entry is dropped and reported (``.rejected``, listed in ``_skips.md``), not the whole file."""
    if spec == "gt":
        return "gt"
    from .detections import read_detections_file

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


def run_provenance(args, dataset: BopDataset, detections, references, config, keys) -> dict:
    """The fingerprint fields beyond the CLI settings (bop_toolkit_adapter.fingerprint): code version,
    the full effective configuration, and content hashes of the detections, references and dataset
    files read (for the scenes of ``keys``: all target images, so that a run over a subset resumes
    into the full run)."""
    import torch

    if detections == "gt":
        det = "gt"
    else:
        det = {"sha256": getattr(detections, "sha256", None) or sha256_file(args.detections),
               "n_entries": len(detections) + len(getattr(detections, "rejected", []) or [])}
    device = getattr(config, "device", None) or ("cuda" if torch.cuda.is_available() else "cpu")
    inputs = {"detections": det, "references": references_record(args.references, references, dataset),
              "dataset": dataset_files(dataset, keys)}
    if getattr(args, "weights", None):
        inputs["weights"] = folder_hashes(args.weights)
    return {"code": {**code_version(), "torch": torch.__version__, "numpy": np.__version__, "device": str(device)},
            "config": config_record(config), "inputs": inputs}


def run_from_args(args, log=print) -> RunResult:
    """Everything ``bop-oneviewall run`` does, from parsed arguments (also used by eval_driver).
    ``--out`` is checked and locked before anything is loaded."""
    check_output_path(args.out, args.dataset)
    with RunLock(args.out) as lock:
        if lock.stale:
            log(stale_message(lock.stale, lock.path))
        return _run_from_args(args, log)


def check_numeric_args(args) -> None:
    """Options that must be positive, refused before any work (not a traceback from torch later)."""
    for name, flag in (("threads", "--threads"), ("ref_distance_mm", "--ref-distance-mm")):
        v = getattr(args, name, None)
        if v is not None and not (np.isfinite(v) and v > 0):
            raise BopInputError(f"{flag} must be a positive number, got {v}")


def _run_from_args(args, log=print) -> RunResult:
    from .references import ReferenceProvider

    check_numeric_args(args)
    import torch

    torch.set_num_threads(int(getattr(args, "threads", None) or 1))  # the workers' count too: same result any width
    dataset = BopDataset(args.dataset, args.bop_path, split=args.split)
    if not dataset.split_dir.is_dir():
        raise BopInputError(f"split '{dataset.split_name}' not found (pass --split; the evaluated images live "
                            f"in <dataset>/<split>/)", dataset.split_dir)
    detections = load_detections_arg(args.detections)
    targets_by_image = defaultdict(dict)
    for tg in dataset.targets():
        targets_by_image[(tg.scene_id, tg.im_id)][tg.obj_id] = tg.inst_count
    images = parse_images(args.images)
    keys = select_images(targets_by_image, images, args.max_images)
    pruning = getattr(args, "upright_pruning", "auto")
    config = make_config(mode=args.mode, refiner=args.refiner, scorer=args.scorer, mirror_fusion=args.mirror_fusion,
                         device=args.device, seed=args.seed, weights_dir=args.weights,
                         **({} if pruning == "auto" else {"upright_pruning": pruning == "on"}))
    references = ReferenceProvider(args.references, dataset, exclude_images=keys, ref_split=args.ref_split,
                                   bbox_sizes_px=bbox_sizes_by_object(detections, dataset, keys),
                                   render_distance_mm=args.ref_distance_mm, device=args.device)
    estimator = EstimatorFactory(make_estimator, (config,))  # built where the images are estimated
    engine = make_engine(args, log=log, n_images=len(keys))
    fingerprint = {
        "dataset": args.dataset, "split": dataset.split_name, "bop_path": str(Path(dataset.bop_path).resolve()),
        "detections": args.detections if args.detections == "gt" else str(Path(args.detections).resolve()),
        "references": args.references if not Path(args.references).exists() else str(Path(args.references).resolve()),
        "ref_split": args.ref_split, "ref_distance_mm": args.ref_distance_mm,
        "mode": args.mode, "refiner": args.refiner, "scorer": args.scorer, "mirror_fusion": args.mirror_fusion,
        "upright_pruning": pruning,
        "weights": str(args.weights) if args.weights else None, "seed": args.seed,
        # intra-op threads change float reductions, so they are part of the result's identity (workers are not)
        "threads": int(getattr(args, "threads", None) or 1),
        **run_provenance(args, dataset, detections, references, config, sorted(targets_by_image)),
    }
    log(f"references: {references.describe()}; {len(keys)} images; mode {args.mode}")
    return run(dataset, detections, references, estimator, args.out, images=images, max_images=args.max_images,
               resume=not args.no_resume, progress=not args.quiet, seed=args.seed, fingerprint=fingerprint, log=log,
               engine=engine)


def add_arguments(p: argparse.ArgumentParser):
    p.add_argument("--dataset", required=True, help="BOP dataset name (lmo, ycbv, ...; or a mini-split's name)")
    p.add_argument("--bop-path", default=None, help="folder holding <dataset>/ (default: $BOP_PATH)")
    p.add_argument("--split", default="test")
    p.add_argument("--detections", required=True, help="BOP 2D detection JSON (e.g. CNOS default detections), "
                                                       "or 'gt' = GT visible masks (oracle, for debugging)")
    p.add_argument("--references", default="auto",
                   help="folder of obj_XXXXXX/ single frames | 'rendered' | references JSON file | 'auto' "
                        "(most visible instance in --ref-split, never an evaluated image) | auto:SPLIT")
    p.add_argument("--ref-split", default=None, help="split for --references auto (default: train, train_pbr, "
                                                     "train_real, val, else the evaluated split minus its evaluated images)")
    p.add_argument("--ref-distance-mm", type=float, default=None,
                   help="camera distance of rendered references (default: from the detections' box size)")
    p.add_argument("--mode", default="standard", choices=["lightweight", "standard", "full"])
    p.add_argument("--refiner", default="icp", choices=["icp", "learned"])
    p.add_argument("--scorer", default="geometric", choices=["geometric", "learned"])
    p.add_argument("--weights", default=None, help="folder with learned refiner/scorer weights")
    p.add_argument("--mirror-fusion", default="auto", choices=["auto", "on", "off"])
    p.add_argument("--upright-pruning", default="auto", choices=["auto", "on", "off"],
                   help="keep only views from above (object-frame height >= 0.35); auto = the mode's default "
                        "(lightweight: on; standard, full: off)")
    p.add_argument("--device", default=None, help="torch device (default: the method's default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads per worker (default 1 in every engine: parallelism is across images, "
                        "and results do not depend on the width)")
    add_engine_arguments(p)
    p.add_argument("--max-images", type=int, default=None, help="only the first N target images (sorted)")
    p.add_argument("--images", default=None, help="comma-separated image ids or scene/image, e.g. 3,2/5")
    p.add_argument("--out", required=True, help="results CSV (BOP name METHOD_DATASET-SPLIT.csv)")
    p.add_argument("--no-resume", action="store_true", help="ignore (and overwrite) the run cache next to --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("run", help="run OneViewAll over the BOP19 targets of a dataset -> results CSV",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    return add_arguments(p)


def summary_line(res: RunResult) -> str:
    """One line: estimates, images, skips by reason, time, and where the outputs are."""
    counts = Counter(_reason_class(s["reason"]) for s in res.skips)
    if res.no_detection:
        counts["no detection"] += len(res.no_detection)
    skips = ", ".join(f"{r} {c}" for r, c in counts.most_common()) or "none"
    stem = Path(res.out_csv).with_name(Path(res.out_csv).stem)
    return (f"run: {res.n_estimates} estimates on {res.n_images} images in {res.elapsed_s:.1f} s; skipped: {skips} "
            f"(see {stem}_skips.md); wrote {res.out_csv}")


def _sigterm_as_interrupt():
    """SIGTERM (``kill``, a batch system's time limit) ends the run as Ctrl-C does: the CSV of the
    finished images is written and the lock released. Returns the previous handler (None when not
    in the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


def main(args) -> int:
    """``bop-oneviewall run``: 0 = a valid CSV with estimates; 1 = nothing estimated, or the CSV fails
    the validator; 2 = bad input or unusable/locked ``--out`` (raised to the CLI); 130 = interrupted."""
    previous = _sigterm_as_interrupt()
    try:
        res = run_from_args(args)
    except OSError as exc:  # an output or input the checks could not foresee (disk full, ...)
        raise BopInputError(f"{exc.strerror or exc}; finished images are kept in the run cache, run the same "
                            f"command again to resume", getattr(exc, "filename", None)) from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    print(summary_line(res))
    if res.n_estimates == 0:
        print(f"error: nothing was estimated ({res.n_images} images); the reasons are in "
              f"{Path(res.out_csv).with_name(Path(res.out_csv).stem)}_skips.md", file=sys.stderr)
        return 1
    if res.problems:
        for p in res.problems[:20]:
            print(p.format(res.out_csv), file=sys.stderr)
        print(f"error: {res.out_csv} fails the BOP19 check ({len(res.problems)} error(s)); it must not be submitted",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from .cli import main as cli_main

    raise SystemExit(cli_main(["run"] + sys.argv[1:]))
