"""``bop-oneviewall run``: OneViewAll over the BOP19 targets (or the BOP 2024 6D detection task) of a dataset.

``--task target`` (default): for every image of ``test_targets_bop19.json`` (optionally restricted
by ``--images`` / ``--max-images``), and every target object of it, the max(inst_count, K)
highest-scored detections of that object are estimated (K = ``--detections-per-object``, default
3; ``--detections gt`` = the GT visible masks of its most visible instances, an oracle for
debugging); all of them are written, and the toolkit keeps the ``inst_count`` best by the CSV
score. ``--task detection``: no target list; the images of ``test_targets_bop24.json`` (else every
image of the split), every detection of every object with score >= ``--score-floor``, at most
``--max-per-image`` (100) rows per image, the best by the CSV score. Results: a BOP CSV.

Package rooms: ``selection`` (images, detections), ``process`` (one image -> its record),
``scoring`` (the CSV score), ``records`` (records -> CSV, skips, summary), ``driver`` (:func:`run`),
``config`` (PipelineConfig, estimator), ``cli`` (options, provenance, exit status).

Resume: each finished image is appended (and fsync'ed) to ``<out>.jsonl`` next to the output; a
second run with the same fingerprint skips those images. The CSV is written atomically from that
cache at the end and on interruption (Ctrl-C, SIGTERM), so an interrupted run leaves a valid CSV of
its finished images. The fingerprint (bop_toolkit_adapter.integrity.fingerprint) holds the settings, the code
version (commit, dirty flag), the full PipelineConfig, and sha256 hashes of the detections file, the
references and the dataset files read; any difference refuses the resume, field by field, with how
to start fresh (``--no-resume``) or write elsewhere (``--out``). Each image record holds the hashes
of its image files: a changed image is recomputed. A cut last cache line is redone, a corrupt line
is skipped with a warning and its image redone (bop_toolkit_adapter.integrity.runcache).

Integrity: ``--out`` is checked before any work (bop_toolkit_adapter.integrity.outpath) and locked for the
run (``<out stem>.lock``, bop_toolkit_adapter.integrity.runlock): a second run on the same outputs is refused
naming the first; the lock of a killed run is taken over. The CSV is checked with the validator of
``bop-oneviewall check`` at the end. Exit status: 0 = a valid CSV with estimates, 1 = nothing was
estimated or the CSV fails the check, 2 = bad input or an unusable or locked ``--out``, 130 =
interrupted (finished images kept).

Skips: images or detections that cannot be used (image files missing or unreadable, a bad
scene_camera entry, intrinsics without meaning: a focal length <= 0 or a principal point far outside
the image, no mask, a mask of another size than the image, empty mask, no valid depth in the mask,
an object without a usable reference, an entry of the detections file that fails its checks or whose
category_id is no object of the dataset) are reported, not fatal, and cost that entry, image or
object only: ``<out stem>_skips.json`` / ``_skips.md`` list (scene, image, object, one-line reason
naming the file, line and entry where it applies), counted by class (``skips.SkipReason``). Target
objects without any detection are listed per object in ``_skips.md`` (how many images, the first of
them) and one by one in ``_skips.json`` (``no_detection``).

Time column: per image, the sum of the wall-clock times of ``OneViewAll.estimate`` of its
detections (reference preparation and image loading excluded), plus the detector's time for that
image (``time`` of the detection file, the same for all its detections; 0 for ``gt``). Every row
of an image carries the same time. The score column combines the detection score (``gt``:
visib_fract) with the method's pose score, det_score ** 3 * clip(pose_score, 0, 1)
(bop_toolkit_adapter.run.scoring); both parts are kept in the cache (``det_score``, ``pose_score``).

Determinism: the torch RNG is reseeded before each detection from (seed, scene, image, object,
rank), so a resumed run gives the same CSV as an uninterrupted one.
"""

from __future__ import annotations

from ..integrity.runcache import CACHE_VERSION, CacheWriter, cache_path, read_cache
from .cli import add_arguments, add_parser, check_numeric_args, main, run_from_args, run_provenance, summary_line
from .config import make_config, make_estimator
from .driver import DEFAULT_SCORE_FLOOR, MAX_PER_IMAGE, run
from .process import process_image
from .records import RunResult, check_run_csv, records_to_estimates
from .scoring import DEFAULT_DETECTIONS_PER_OBJECT, calibrated_pose_score, combined_score
from .selection import (
    TASKS,
    GtDetection,
    bbox_sizes_by_object,
    gt_detections,
    image_keys,
    load_detections_arg,
    parse_images,
    select_all_detections,
    select_detections,
    select_images,
)

__all__ = [
    "CACHE_VERSION",
    "CacheWriter",
    "DEFAULT_DETECTIONS_PER_OBJECT",
    "DEFAULT_SCORE_FLOOR",
    "GtDetection",
    "MAX_PER_IMAGE",
    "RunResult",
    "TASKS",
    "add_arguments",
    "add_parser",
    "bbox_sizes_by_object",
    "cache_path",
    "calibrated_pose_score",
    "check_numeric_args",
    "check_run_csv",
    "combined_score",
    "gt_detections",
    "image_keys",
    "load_detections_arg",
    "main",
    "make_config",
    "make_estimator",
    "parse_images",
    "process_image",
    "read_cache",
    "records_to_estimates",
    "run",
    "run_from_args",
    "run_provenance",
    "select_all_detections",
    "select_detections",
    "select_images",
    "summary_line",
]
