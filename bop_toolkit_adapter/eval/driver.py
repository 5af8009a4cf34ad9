"""What ``make eval`` runs: check the inputs (and say how to get them), run OneViewAll over the BOP19
targets, score the CSV with the bundled BOP scorers, and draw a few overlays, all into ``--out``.

    python -m bop_toolkit_adapter.eval.driver --dataset lmo --split test --bop-path DIR \\
        --detections FILE|gt --references SPEC --mode standard --method oneviewall --out results/lmo \\
        [--results FILE.csv]   # score an existing CSV only

Outputs in ``--out``: ``<method>_<dataset>-<split>.csv`` (+ its run cache, ``_skips.md``,
``_run.json``), the scorer's files (scores_bop19.json, tables), ``overlays/``, and ``eval.md``
(the scores and the command that made them).

Integrity (as ``run``): one eval per ``--out`` (``<out>/eval.lock``; a second is refused naming
the first, the lock of a killed one is taken over); the scorer's files, the overlays and
``eval.md`` are written into a hidden staging folder and published together at the end
(eval.publish), so an eval that fails, scores nothing or is interrupted leaves no new file that
looks final; SIGTERM ends it as Ctrl-C does (the workers are ended). Exit status: 0 scored; 1
nothing estimated or scored, or a CSV that fails the check; 2 bad input (a --results file named for
another dataset included, unless --allow-name-mismatch), or an unusable or locked ``--out``; 130
interrupted (the run's finished images are kept in its cache).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from bop_oneviewall.runtime import tune_malloc

from ..errors import BopInputError
from ..integrity.interrupt import sigterm_as_interrupt
from ..references.onboarding import KINDS as ONBOARDING_KINDS
from ..run import parse_images, select_images
from ..run.selection import BOP24_TARGETS, image_keys
from .bop24 import SCORE_KEYS
from .cli import add_name_override, check_result_name
from .evaluation import EvalOptions, EvalReport, csv_problems, evaluate_run, per_estimate_errors
from .publish import eval_outputs
from .report import code_version_text as _code_version
from .report import errors_markdown, is_num, write_eval_md

__all__ = [  # errors_markdown, per_estimate_errors, write_eval_md: their old home (eval.report, eval.evaluation)
    "EVAL_OUTPUTS",
    "build_parser",
    "check_inputs",
    "errors_markdown",
    "main",
    "per_estimate_errors",
    "resolve_references",
    "run_method",
    "score_line",
    "score_targets",
    "write_bop24_targets",
    "write_eval_md",
    "write_targets_subset",
]

BOP_DATASETS_URL = "https://bop.felk.cvut.cz/datasets/"
BOP23_DETECTIONS_URL = "https://bop.felk.cvut.cz/challenges/bop-challenge-2023/#task-4"


def dataset_help(name: str, bop_path) -> str:
    return (
        f"dataset '{name}' not found under {bop_path}.\n"
        f"  Get it from {BOP_DATASETS_URL}: download {name}_base.zip, {name}_models.zip and "
        f"{name}_test_bop19.zip (or _test_all.zip), unzip them into $BOP_PATH/{name}/ (models/, models_eval/, "
        f"test/, test_targets_bop19.json), then run\n"
        f"  make eval DATASET={name} BOP_PATH=/path/to/bop_datasets"
    )


def detections_help(name: str, split: str, path) -> str:
    return (
        f"detections file not found: {path}\n"
        f"  The default detections are the BOP 2023 CNOS (FastSAM) ones for unseen objects, from the "
        f"'default detections' section of {BOP23_DETECTIONS_URL} (file name cnos-fastsam_{name}-{split}_<id>.json).\n"
        f"  Pass it with: make eval DATASET={name} DETECTIONS=/path/to/cnos-fastsam_{name}-{split}_....json\n"
        f"  (or DETECTIONS=gt to use the GT visible masks, an oracle for debugging)."
    )


def check_inputs(args) -> list[str]:
    """Problems that stop the run, each with how to fix it (empty = all good)."""
    from ..formats.dataset import resolve_bop_path

    problems = []
    try:
        bop_path = resolve_bop_path(args.bop_path)
    except BopInputError:
        return [dataset_help(args.dataset, args.bop_path or "$BOP_PATH")]
    root = bop_path / args.dataset
    if not root.is_dir() or not (root / "test_targets_bop19.json").is_file():
        problems.append(dataset_help(args.dataset, bop_path))
    if not args.results and args.detections != "gt" and not Path(args.detections).is_file():
        problems.append(detections_help(args.dataset, args.split, args.detections))
    if args.results and not Path(args.results).is_file():
        problems.append(f"results file not found: {args.results}")
    return problems


def resolve_references(spec: str, dataset, log=print) -> str:
    """``auto`` needs a split other than the evaluated one (e.g. train_pbr); without one, fall back to
    rendered references (CAD model, the paper's rendered setting) and say so."""
    if spec != "auto":
        return spec
    from ..references.provider import AUTO_SPLITS

    if any((dataset.root / s).is_dir() for s in AUTO_SPLITS):
        return spec
    if any((dataset.root / k).is_dir() for k in ONBOARDING_KINDS):  # BOP-H3 model-free layout
        log(f"note: --references auto: {dataset.root} has onboarding folders (BOP-H3); using --references onboarding")
        return "onboarding"
    log(
        f"note: --references auto found no reference split ({', '.join(AUTO_SPLITS)}) in {dataset.root}; "
        f"using rendered references (CAD model). Pass REFERENCES=<folder of obj_XXXXXX/ frames> "
        f"(e.g. ../shared/data/references/linemod_real) or a references file to choose."
    )
    return "rendered"


def write_targets_subset(dataset, images=None, max_images=None, path: Path | None = None) -> Path | None:
    """When the run was restricted (--images / --max-images): write the BOP19 targets of those images
    to ``path`` (JSON, same format) and return it; else None."""
    if images is None and max_images is None:
        return None
    from collections import defaultdict

    tb = defaultdict(dict)
    for t in dataset.targets():
        tb[(t.scene_id, t.im_id)][t.obj_id] = t.inst_count
    keys = set(select_images(tb, parse_images(images) if isinstance(images, str) else images, max_images))
    sub = [
        {"scene_id": t.scene_id, "im_id": t.im_id, "obj_id": t.obj_id, "inst_count": t.inst_count}
        for t in dataset.targets()
        if (t.scene_id, t.im_id) in keys
    ]
    path = Path(path)
    path.write_text(json.dumps(sub))
    return path


def write_bop24_targets(dataset, images=None, max_images=None, path: Path | None = None) -> Path | None:
    """The 6D detection task's images of a run when they differ from the dataset's
    ``test_targets_bop24.json`` (a run restricted by --images / --max-images, or a dataset without
    that file: then every image of the split), written to ``path`` as a BOP24 targets file
    ([{scene_id, im_id}]) and returned; else None (the dataset's file is used)."""
    if (dataset.root / BOP24_TARGETS).is_file() and images is None and max_images is None:
        return None
    keys = select_images(
        image_keys(dataset, "detection"), parse_images(images) if isinstance(images, str) else images, max_images
    )
    path = Path(path)
    path.write_text(json.dumps([{"scene_id": s, "im_id": i} for s, i in keys]))
    return path


def bop24_score_line(scores: dict) -> str:
    """The toolkit's BOP24 keys, one line."""
    return ", ".join(f"{k} {float(scores[k]):.4f}" for k in SCORE_KEYS if k in scores)


def _score_detection_task(
    args,
    dataset,
    csv_path: Path,
    out_dir: Path,
    stage: Path,
    command: str,
    run_summary: dict | None,
    code_version: str,
) -> int:
    """``make eval TASK=detection``: the CSV scored on the BOP 2024 6D detection task
    (``evaluation.evaluate_run``, task bop24: scores_bop24.json, scores_bop24_details.json), and
    eval.md, all written into ``stage`` (the staging folder, published into ``out_dir`` by the
    caller; messages name the published paths); 1 when nothing is scored."""
    targets_file = write_bop24_targets(dataset, args.images, args.max_images, stage / "targets_evaluated_bop24.json")
    if targets_file:
        print(f"scoring the images that were run only ({out_dir / targets_file.name})")
    options = EvalOptions(
        task="bop24",
        targets=str(Path(targets_file).resolve()) if targets_file else None,
        device=args.device,
        max_estimates_per_image=args.max_per_image,
        report=EvalReport(command, run_summary, code_version),
    )
    result = evaluate_run(
        dataset,
        csv_path,
        stage,
        options,
        on_scored=lambda sc: print(f"scores ({csv_path.name}): {bop24_score_line(sc)}"),
    )
    if not result.scored:
        print(
            f"error: nothing scored: no estimate of {csv_path} is in an image of the targets; not written",
            file=sys.stderr,
        )
        return 1
    return 0


def score_line(scores: dict) -> str:
    keys = [
        ("AR", "bop19_average_recall"),
        ("VSD", "bop19_average_recall_vsd"),
        ("MSSD", "bop19_average_recall_mssd"),
        ("MSPD", "bop19_average_recall_mspd"),
        ("ADD(-S)-0.1d", "add_s_0.1d"),
        ("time/image s", "bop19_average_time_per_image"),
    ]
    return ", ".join(f"{n} {float(scores[k]):.4f}" for n, k in keys if k in scores and is_num(scores[k]))


def build_parser() -> argparse.ArgumentParser:
    from ..run import add_arguments

    p = argparse.ArgumentParser(
        prog="python -m bop_toolkit_adapter.eval.driver",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    for a in p._actions:  # --out is a folder here; the CSV name is METHOD_DATASET-SPLIT.csv inside it
        if a.dest == "out":
            a.help = "output folder"
    p.add_argument("--method", default="oneviewall", help="METHOD part of the CSV name (no '_')")
    p.add_argument("--results", default=None, help="score this CSV instead of running the method")
    p.add_argument("--overlays", type=int, default=4, help="number of overlay images (0 = none)")
    p.add_argument(
        "--errors-table",
        action="store_true",
        help="also write errors_per_estimate.md/.json (re, te, ADD, ADI of each estimate vs its nearest GT)",
    )
    add_name_override(p)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    tune_malloc()  # freed memory kept for reuse: the same results, less time in the kernel (runtime.py)
    command = "python -m bop_toolkit_adapter.eval.driver " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    problems = check_inputs(args)
    if problems:
        for msg in problems:
            print(f"error: {msg}", file=sys.stderr)
        return 2
    try:
        with sigterm_as_interrupt():
            return _main(args, command)
    except BopInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"interrupted: no score was written to {args.out}; finished images are kept, run the same command "
            f"again to resume",
            file=sys.stderr,
        )
        return 130


#: what an eval publishes into --out; those of an earlier eval that this one does not write are
#: removed when it publishes (so that the folder never mixes two evals)
EVAL_OUTPUTS = {
    "target": (
        "scores_bop19.json",
        "summary.md",
        "per_object_recall.png",
        "errors_per_estimate.json",
        "errors_per_estimate.md",
        "overlays",
        "targets_evaluated.json",
        "source_run.json",
        "eval.md",
    ),
    "detection": (
        "scores_bop24.json",
        "scores_bop24_details.json",
        "targets_evaluated_bop24.json",
        "source_run.json",
        "eval.md",
    ),
}


def run_method(args, dataset, out_dir: Path) -> tuple[Path, dict | None, str | None]:
    """Run OneViewAll on ``dataset`` into ``out_dir/<method>_<dataset>-<split>.csv`` (resuming from its
    cache; ``args.references`` 'auto' resolved by :func:`resolve_references`). Returns (CSV path, the
    run's ``_run.json`` summary or None, error): error is None when the CSV has estimates and passes
    the BOP19 check, else the reason it must not be scored (its problems are printed to stderr)."""
    from ..formats.submission import result_filename
    from ..run import run_from_args

    csv_path = Path(out_dir) / result_filename(args.method, args.dataset, args.split)
    run_args = argparse.Namespace(**vars(args))
    run_args.out = str(csv_path)
    run_args.references = resolve_references(args.references, dataset)
    res = run_from_args(run_args)
    print(
        f"run: {res.n_estimates} estimates on {res.n_images} images, {len(res.skips)} skipped, "
        f"{len(res.no_detection)} targets without detection -> {csv_path}"
    )
    run_summary = json.loads(Path(res.summary_path).read_text()) if res.summary_path else None
    if res.n_estimates == 0 or res.problems:  # nothing to score, or a CSV the scorer must not see
        why = "nothing was estimated" if res.n_estimates == 0 else f"{csv_path} fails the BOP19 check"
        for p in res.problems[:20]:
            print(p.format(csv_path), file=sys.stderr)
        return csv_path, run_summary, f"{why}; see {csv_path.with_name(csv_path.stem)}_skips.md"
    return csv_path, run_summary, None


def score_targets(
    args,
    dataset,
    csv_path: Path,
    out_dir: Path,
    stage: Path,
    command: str,
    run_summary: dict | None,
    code_version: str,
) -> dict | None:
    """The BOP19 target task's scoring of ``csv_path`` (``evaluation.evaluate_run``; only the
    targets of the images that were run when --images / --max-images restricted the run), the errors
    table (--errors-table), overlays (--overlays N) and eval.md, all written into ``stage``
    (published into ``out_dir`` by the caller). Returns the scores (evaluate's dict), or None when
    nothing is scored (said on stderr)."""
    targets_file = write_targets_subset(dataset, args.images, args.max_images, stage / "targets_evaluated.json")
    if targets_file:
        print(f"scoring the targets of the images that were run only ({out_dir / targets_file.name})")
    options = EvalOptions(
        task="bop19",
        targets=str(Path(targets_file).resolve()) if targets_file else None,
        errors_table=bool(args.errors_table),
        overlays=int(args.overlays),
        report=EvalReport(command, run_summary, code_version),
    )
    result = evaluate_run(
        dataset, csv_path, stage, options, on_scored=lambda sc: print(f"scores ({csv_path.name}): {score_line(sc)}")
    )
    if not result.scored:
        print(f"error: nothing scored: no estimate of {csv_path} is of a target; not written", file=sys.stderr)
        return None
    if args.overlays > 0:
        print(f"overlays: {len(result.overlays)} images in {out_dir / 'overlays'}")
    return result.scores


def _main(args, command: str) -> int:
    from ..formats.dataset import BopDataset

    code_version = _code_version()  # before the run: the modules are imported now
    out_dir = Path(args.out)
    dataset = BopDataset(args.dataset, args.bop_path, split=args.split)
    if args.results:
        check_result_name(args.results, args.dataset, args.split, args.allow_name_mismatch)
    with eval_outputs(out_dir) as staging:
        rc = _run_and_score(args, command, dataset, out_dir, staging.dir, code_version)
        if rc != 0:
            return rc
        task = "detection" if args.task == "detection" else "target"
        staging.publish(stale=EVAL_OUTPUTS[task])
    print(f"summary: {out_dir / 'eval.md'}")
    return 0


def _run_and_score(args, command: str, dataset, out_dir: Path, stage: Path, code_version: str) -> int:
    """The run (unless --results) into ``out_dir``, then the scores, tables, overlays and eval.md
    into ``stage`` (published by the caller when this returns 0)."""
    run_summary = None
    if args.results:
        csv_path = Path(args.results)
        if csv_problems(csv_path, dataset):
            return 1
        src = csv_path.with_name(csv_path.stem + "_run.json")  # the run that made the CSV, if ours
        if src.is_file():
            run_summary = json.loads(src.read_text())
            (stage / "source_run.json").write_text(json.dumps(run_summary, indent=1))
    else:
        csv_path, run_summary, error = run_method(args, dataset, out_dir)
        if error:
            print(f"error: {error}; not scored", file=sys.stderr)
            return 1
    if args.task == "detection":
        return _score_detection_task(args, dataset, csv_path, out_dir, stage, command, run_summary, code_version)
    scores = score_targets(args, dataset, csv_path, out_dir, stage, command, run_summary, code_version)
    return 0 if scores is not None else 1


if __name__ == "__main__":
    from ..integrity.fast_exit import exit_now

    exit_now(main())
