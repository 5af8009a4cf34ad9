"""``bop-oneviewall run`` from the command line: the options (:func:`add_arguments`), the
provenance fingerprint, the run from parsed arguments (:func:`run_from_args`, also used by
eval_driver and regress) and the exit status (:func:`main`)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

import numpy as np
import torch

from bop_oneviewall.config import parse_overrides

from ..engine import EngineOptions, EstimatorFactory, make_engine
from ..engine import add_arguments as add_engine_arguments
from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..integrity.fingerprint import (
    code_version,
    config_record,
    dataset_files,
    folder_hashes,
    references_record,
    sha256_file,
)
from ..integrity.skips import SkipReason
from ..references.provider import ReferenceProvider
from . import scoring
from .config import (
    DEFAULT_SELECTION,
    MIRROR_FUSION_CHOICES,
    MODE_CHOICES,
    ON_OFF,
    REFINER_CHOICES,
    SCORER_CHOICES,
    SELECTION_CHOICES,
    make_config,
    make_estimator,
)
from .driver import DEFAULT_SCORE_FLOOR, MAX_PER_IMAGE, run
from .records import RunResult, skip_counts
from .scoring import DEFAULT_DETECTIONS_PER_OBJECT
from .selection import TASKS, bbox_sizes_by_object, image_keys, load_detections_arg, parse_images, select_images


def run_provenance(args, dataset: BopDataset, detections, references, config, keys) -> dict:
    """The fingerprint fields beyond the CLI settings (bop_toolkit_adapter.integrity.fingerprint): code version,
    the full effective configuration, and content hashes of the detections, references and dataset
    files read (for the scenes of ``keys``: all target images, so that a run over a subset resumes
    into the full run)."""
    if detections == "gt":
        det = "gt"
    else:
        det = {
            "sha256": getattr(detections, "sha256", None) or sha256_file(args.detections),
            "n_entries": len(detections) + len(getattr(detections, "rejected", []) or []),
        }
    device = getattr(config, "device", None) or ("cuda" if torch.cuda.is_available() else "cpu")
    inputs = {
        "detections": det,
        "references": references_record(args.references, references, dataset),
        "dataset": dataset_files(dataset, keys),
    }
    if args.weights:
        inputs["weights"] = folder_hashes(args.weights)
    return {
        "code": {**code_version(), "torch": torch.__version__, "numpy": np.__version__, "device": str(device)},
        "config": config_record(config),
        "inputs": inputs,
    }


def run_from_args(args: argparse.Namespace, log=print) -> RunResult:
    """Everything ``bop-oneviewall run`` does, from parsed arguments (the namespace of a parser made
    by :func:`add_arguments`; also used by eval_driver and regress). The driver (:func:`run`)
    checks and locks ``--out`` before any image is estimated."""
    check_numeric_args(args)
    overrides = parse_overrides(args.set)  # --set FIELD=VALUE: refused before any work when wrong
    torch.set_num_threads(args.threads or 1)  # the workers' count too: same result any width
    dataset = BopDataset(args.dataset, args.bop_path, split=args.split)
    if not dataset.split_dir.is_dir():
        raise BopInputError(
            f"split '{dataset.split_name}' not found (pass --split; the evaluated images live in <dataset>/<split>/)",
            dataset.split_dir,
        )
    targets_by_image = image_keys(dataset, args.task)
    images = parse_images(args.images)
    keys = select_images(targets_by_image, images, args.max_images)
    values = dict(
        mode=args.mode,
        refiner=args.refiner,
        scorer=args.scorer,
        mirror_fusion=args.mirror_fusion,
        device=args.device,
        seed=args.seed,
        weights_dir=args.weights,
        refine=args.refine == "on",
        selection=args.selection,
        **({} if args.upright_pruning == "auto" else {"upright_pruning": args.upright_pruning == "on"}),
    )
    values.update(overrides)  # any PipelineConfig field; --set has the last word
    config = make_config(**values)
    # the workers start now and import the method while this process loads the detections and
    # references and hashes the inputs (engine.prestart); close() ends any the run did not use
    engine = make_engine(EngineOptions.from_args(args), log=log, n_images=len(keys))
    try:
        engine.prestart(len(keys))
        return _run_with_engine(args, log, dataset, config, targets_by_image, images, keys, engine)
    finally:
        engine.close()


def check_numeric_args(args) -> None:
    """Options that must be positive, refused before any work (not a traceback from torch later)."""
    for name, flag in (
        ("threads", "--threads"),
        ("ref_distance_mm", "--ref-distance-mm"),
        ("detections_per_object", "--detections-per-object"),
        ("max_per_image", "--max-per-image"),
    ):
        v = getattr(args, name)
        if v is not None and not (np.isfinite(v) and v > 0):
            raise BopInputError(f"{flag} must be a positive number, got {v}")


def _run_with_engine(args, log, dataset, config, targets_by_image, images, keys, engine) -> RunResult:
    detections = load_detections_arg(args.detections)
    references = ReferenceProvider(
        args.references,
        dataset,
        exclude_images=keys,
        ref_split=args.ref_split,
        bbox_sizes_px=bbox_sizes_by_object(detections, dataset, keys),
        render_distance_mm=args.ref_distance_mm,
        device=args.device,
    )
    estimator = EstimatorFactory(make_estimator, (config,))  # built where the images are estimated
    fingerprint = {
        "dataset": args.dataset,
        "split": dataset.split_name,
        "bop_path": str(Path(dataset.bop_path).resolve()),
        "detections": args.detections if args.detections == "gt" else str(Path(args.detections).resolve()),
        "references": args.references if not Path(args.references).exists() else str(Path(args.references).resolve()),
        "ref_split": args.ref_split,
        "ref_distance_mm": args.ref_distance_mm,
        "mode": args.mode,
        "refiner": args.refiner,
        "scorer": args.scorer,
        "mirror_fusion": args.mirror_fusion,
        "upright_pruning": args.upright_pruning,
        **_selection_settings(args),
        "weights": str(args.weights) if args.weights else None,
        "seed": args.seed,
        # intra-op threads change float reductions, so they are part of the result's identity (workers are not)
        "threads": args.threads or 1,
        **run_provenance(args, dataset, detections, references, config, sorted(targets_by_image)),
    }
    log(f"references: {references.describe()}; {len(keys)} images; mode {args.mode}")
    return run(
        dataset,
        detections,
        references,
        estimator,
        args.out,
        images=images,
        max_images=args.max_images,
        resume=not args.no_resume,
        progress=not args.quiet,
        seed=args.seed,
        fingerprint=fingerprint,
        log=log,
        engine=engine,
        **_selection_kwargs(args),
    )


def _selection_kwargs(args) -> dict:
    """run()'s task and detection-selection arguments from parsed arguments."""
    return {
        "task": args.task,
        "per_object": args.detections_per_object,
        "score_floor": args.score_floor,
        "max_per_image": args.max_per_image,
        "prune_detections": args.prune_detections == "on",
    }


def _selection_settings(args) -> dict:
    """The fingerprint fields of the selection and of the CSV score (a change refuses a resume)."""
    kw = _selection_kwargs(args)
    return {
        "task": kw["task"],
        "detections_per_object": kw["per_object"],
        "score_formula": scoring.score_formula(args.selection),
        **({"prune_detections": kw["prune_detections"]} if kw["task"] == "target" else {}),
        **(
            {"score_floor": kw["score_floor"], "max_per_image": kw["max_per_image"]}
            if kw["task"] == "detection"
            else {}
        ),
    }


def add_arguments(p: argparse.ArgumentParser):
    """The options of ``bop-oneviewall run`` (also the eval driver's): inputs, method, selection,
    engine, images and outputs."""
    _input_arguments(p)
    _method_arguments(p)
    _selection_arguments(p)
    add_engine_arguments(p)
    p.add_argument("--max-images", type=int, default=None, help="only the first N target images (sorted)")
    p.add_argument("--images", default=None, help="comma-separated image ids or scene/image, e.g. 3,2/5")
    p.add_argument("--out", required=True, help="results CSV (BOP name METHOD_DATASET-SPLIT.csv)")
    p.add_argument("--no-resume", action="store_true", help="ignore (and overwrite) the run cache next to --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _input_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, help="BOP dataset name (lmo, ycbv, ...; or a mini-split's name)")
    p.add_argument("--bop-path", default=None, help="folder holding <dataset>/ (default: $BOP_PATH)")
    p.add_argument("--split", default="test")
    p.add_argument(
        "--detections",
        required=True,
        help="BOP 2D detection JSON (e.g. CNOS default detections), or 'gt' = GT visible masks (oracle, for debugging)",
    )
    p.add_argument(
        "--references",
        default="auto",
        help="folder of obj_XXXXXX/ single frames | 'rendered' | references JSON file | 'auto' "
        "(most visible instance in --ref-split, never an evaluated image) | auto:SPLIT | "
        "onboarding[:OBJ=FOLDER:IM_ID,...] (BOP-H3 onboarding folders, frame picked per object)",
    )
    p.add_argument(
        "--ref-split",
        default=None,
        help="split for --references auto (default: train, train_pbr, train_real, val, else the "
        "evaluated split minus its evaluated images)",
    )
    p.add_argument(
        "--ref-distance-mm",
        type=float,
        default=None,
        help="camera distance of rendered references (default: from the detections' box size)",
    )


def _method_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", default="standard", choices=MODE_CHOICES)
    p.add_argument(
        "--refine",
        default="on",
        choices=ON_OFF,
        help="off = score the unrefined hypotheses (PipelineConfig.refine False; for ablations)",
    )
    p.add_argument("--refiner", default="icp", choices=REFINER_CHOICES)
    p.add_argument("--scorer", default="geometric", choices=SCORER_CHOICES)
    p.add_argument("--weights", default=None, help="folder with learned refiner/scorer weights")
    p.add_argument("--mirror-fusion", default="auto", choices=MIRROR_FUSION_CHOICES)
    p.add_argument(
        "--selection",
        default=DEFAULT_SELECTION,
        choices=SELECTION_CHOICES,
        help="how the CSV score rates each estimate among its object's detections: geometric = the pose "
        "score (det**3 * clip(pose)); evidence = the evidence gate, the whole image around the pose "
        "(bop_oneviewall/score/evidence.py: det**3 * g) (default: %(default)s)",
    )
    p.add_argument(
        "--upright-pruning",
        default="auto",
        choices=("auto",) + ON_OFF,
        help="keep only views from above (object-frame height >= 0.35); auto = the mode's default "
        "(lightweight: on; standard, full: off)",
    )
    p.add_argument("--device", default=None, help="torch device (default: the method's default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="set any PipelineConfig field (bop_oneviewall/config.py), e.g. --set keep_frac=0.25; repeatable; "
        "part of the run's fingerprint like every other option",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads per worker (default 1 in every engine: parallelism is across images, "
        "and results do not depend on the width)",
    )


def _selection_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--task",
        default="target",
        choices=TASKS,
        help="target = the BOP19 targets (per target object its best detections); detection = the "
        "BOP 2024 6D detection task (every detection above --score-floor, images of "
        "test_targets_bop24.json or all images of the split, at most --max-per-image rows)",
    )
    p.add_argument(
        "--detections-per-object",
        type=int,
        default=DEFAULT_DETECTIONS_PER_OBJECT,
        metavar="K",
        help="target task: estimate the K best-scored detections of each target object (at least its "
        f"inst_count); the CSV score ranks them (default {DEFAULT_DETECTIONS_PER_OBJECT})",
    )
    p.add_argument(
        "--prune-detections",
        default="on",
        choices=ON_OFF,
        help="target task: do not estimate a detection whose best possible CSV score (detector score ** 3) "
        "cannot enter the inst_count best rows of its object (exact: the rows the toolkit keeps are the "
        "same; off: estimate all K, e.g. to re-score the cache with another formula)",
    )
    p.add_argument(
        "--score-floor",
        type=float,
        default=DEFAULT_SCORE_FLOOR,
        help=f"detection task: skip detections scored below (default {DEFAULT_SCORE_FLOOR})",
    )
    p.add_argument(
        "--max-per-image",
        type=int,
        default=MAX_PER_IMAGE,
        help=f"detection task: estimates kept per image, best combined score first (default {MAX_PER_IMAGE})",
    )


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "run",
        help="run OneViewAll over the BOP19 targets of a dataset -> results CSV",
        description=sys.modules[__package__].__doc__,  # the package's docstring: the command's manual
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    return add_arguments(p)


def summary_line(res: RunResult) -> str:
    """One line: estimates, images, skips by reason, time, and where the outputs are."""
    counts = skip_counts(res.skips)
    if res.no_detection:
        counts[SkipReason.NO_DETECTION.value] += len(res.no_detection)
    skips = ", ".join(f"{r} {c}" for r, c in counts.most_common()) or "none"
    stem = Path(res.out_csv).with_name(Path(res.out_csv).stem)
    return (
        f"run: {res.n_estimates} estimates on {res.n_images} images in {res.elapsed_s:.1f} s; skipped: {skips} "
        f"(see {stem}_skips.md); wrote {res.out_csv}"
    )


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
        raise BopInputError(
            f"{exc.strerror or exc}; finished images are kept in the run cache, run the same command again to resume",
            getattr(exc, "filename", None),
        ) from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    print(summary_line(res))
    if res.n_estimates == 0:
        print(
            f"error: nothing was estimated ({res.n_images} images); the reasons are in "
            f"{Path(res.out_csv).with_name(Path(res.out_csv).stem)}_skips.md",
            file=sys.stderr,
        )
        return 1
    if res.problems:
        for p in res.problems[:20]:
            print(p.format(res.out_csv), file=sys.stderr)
        print(
            f"error: {res.out_csv} fails the BOP19 check ({len(res.problems)} error(s)); it must not be submitted",
            file=sys.stderr,
        )
        return 1
    return 0
