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

from ..errors import BopInputError
from ..integrity.fingerprint import code_version
from ..integrity.interrupt import sigterm_as_interrupt
from ..references.onboarding import KINDS as ONBOARDING_KINDS
from ..run import parse_images, select_images
from ..run.selection import BOP24_TARGETS, image_keys
from .bop24 import SCORE_KEYS, evaluate_bop24
from .cli import add_name_override, check_result_name, csv_problems
from .publish import eval_outputs
from .report import command_block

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


def evaluate_csv(dataset, csv_path, out_dir, targets_file: Path | None = None) -> dict:
    """The scorer engineer's evaluate(dataset, csv, out_dir) -> dict with bop19_* keys. With
    ``targets_file`` (a subset of test_targets_bop19.json: the images that were run) only those
    targets count."""
    from .api import default_workers, evaluate

    kw = {"targets_filename": str(Path(targets_file).resolve())} if targets_file else {}
    return evaluate(dataset, csv_path, out_dir, progress=False, workers=default_workers(), **kw)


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
    args, dataset, csv_path: Path, out_dir: Path, command: str, run_summary: dict | None, code_version: str
) -> int:
    """``make eval TASK=detection``: the CSV scored on the BOP 2024 6D detection task
    (eval_bop24.evaluate_bop24: scores_bop24.json, scores_bop24_details.json), and eval.md, all
    written into ``out_dir`` (the staging folder); 1 when nothing is scored."""
    targets_file = write_bop24_targets(dataset, args.images, args.max_images, out_dir / "targets_evaluated_bop24.json")
    if targets_file:
        print(f"scoring the images that were run only ({targets_file})")
    kw = {"targets_filename": str(Path(targets_file).resolve())} if targets_file else {}
    scores = evaluate_bop24(
        dataset,
        csv_path,
        out_dir,
        device=args.device,
        max_estimates_per_image=args.max_per_image,
        **kw,
    )
    if not scores.get("n_estimates_scored"):
        print(
            f"error: nothing scored: no estimate of {csv_path} is in an image of the targets; not written",
            file=sys.stderr,
        )
        return 1
    print(f"scores ({csv_path.name}): {bop24_score_line(scores)}")
    lines = [
        f"# {csv_path.name} (6D detection task, BOP 2024)",
        "",
        *command_block(command),
        "| " + " | ".join(SCORE_KEYS) + " |",
        "|---" * len(SCORE_KEYS) + "|",
        "| " + " | ".join(_fmt(scores.get(k)) for k in SCORE_KEYS) + " |",
        "",
        f"Estimates: {scores['n_estimates']} ({scores['n_estimates_kept']} within the per-image cap, "
        f"{scores['n_estimates_scored']} scored).",
        "",
        f"Code (at the start of this command): {code_version}.",
        "",
    ]
    if run_summary:
        lines += [
            f"Run: {run_summary.get('n_images')} images, {run_summary.get('n_estimates')} estimates, "
            f"{run_summary.get('n_skipped')} skipped; references: {run_summary.get('references')}.",
            "",
        ]
    (out_dir / "eval.md").write_text("\n".join(lines))
    return 0


def per_estimate_errors(dataset, csv_path) -> list[dict]:
    """For each estimate of the CSV: the GT instance of its object in the image with the smallest ADD
    (ADI for the dataset's symmetric objects) and the errors re (deg), te (mm), ADD, ADI (mm), and
    ad / diameter; correct = ad < 0.1 diameter. Estimates of objects absent from the image: gt_id None."""
    import numpy as np

    from ..formats.submission import read_csv
    from ..metrics import errors as E

    sym = set(dataset.params.symmetric_obj_ids)
    rows = []
    for e in read_csv(csv_path):
        gts = [g for g in dataset.scene(e.scene_id).gt.get(e.im_id, []) if g.obj_id == e.obj_id]
        row = {"scene_id": e.scene_id, "im_id": e.im_id, "obj_id": e.obj_id, "score": e.score, "gt_id": None}
        if gts:
            pts = dataset.model(e.obj_id, eval_models=True).vertices
            if len(pts) > 3000:
                pts = pts[np.linspace(0, len(pts) - 1, 3000).astype(int)]
            Rg = np.stack([g.R for g in gts])
            tg = np.stack([g.t for g in gts])
            Re, te_ = np.repeat(e.R[None], len(gts), 0), np.repeat(e.t[None], len(gts), 0)
            add = E.add(Re, te_, Rg, tg, pts).numpy()
            adi = E.adi(Re, te_, Rg, tg, pts).numpy()
            ad = adi if e.obj_id in sym else add
            i = int(np.argmin(ad))
            diam = dataset.models_info[e.obj_id].diameter
            row.update(
                {
                    "gt_id": gts[i].gt_id,
                    "visib_fract": gts[i].visib_fract,
                    "re_deg": float(E.re(e.R[None], Rg[i : i + 1])[0]),
                    "te_mm": float(np.linalg.norm(e.t - tg[i])),
                    "add_mm": float(add[i]),
                    "adi_mm": float(adi[i]),
                    "ad_over_diameter": float(ad[i] / diam),
                    "correct_0.1d": bool(ad[i] < 0.1 * diam),
                }
            )
        rows.append(row)
    return rows


def errors_markdown(rows: list[dict], title: str) -> str:
    lines = [
        f"# {title}",
        "",
        "ad = ADD (ADI for symmetric objects) to the nearest GT instance of the object.",
        "",
        "| scene | image | obj | score | gt | visib | re (deg) | te (mm) | ADD (mm) | ADI (mm) | ad/diam | <0.1d |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["gt_id"] is None:
            lines.append(
                f"| {r['scene_id']} | {r['im_id']} | {r['obj_id']} | {r['score']:.3f} | - | - | - | - | - | - | - "
                f"| no GT |"
            )
        else:
            lines.append(
                f"| {r['scene_id']} | {r['im_id']} | {r['obj_id']} | {r['score']:.3f} | {r['gt_id']} | "
                f"{r['visib_fract']:.2f} | {r['re_deg']:.1f} | {r['te_mm']:.1f} | {r['add_mm']:.1f} | "
                f"{r['adi_mm']:.1f} | {r['ad_over_diameter']:.3f} | {'yes' if r['correct_0.1d'] else 'no'} |"
            )
    return "\n".join(lines) + "\n"


def score_line(scores: dict) -> str:
    keys = [
        ("AR", "bop19_average_recall"),
        ("VSD", "bop19_average_recall_vsd"),
        ("MSSD", "bop19_average_recall_mssd"),
        ("MSPD", "bop19_average_recall_mspd"),
        ("ADD(-S)-0.1d", "add_s_0.1d"),
        ("time/image s", "bop19_average_time_per_image"),
    ]
    return ", ".join(f"{n} {float(scores[k]):.4f}" for n, k in keys if k in scores and _is_num(scores[k]))


def _is_num(x) -> bool:
    try:
        float(x)
        return True
    except (TypeError, ValueError):
        return False


def write_eval_md(
    out_dir: Path,
    scores: dict,
    csv_path: Path,
    command: str,
    run_summary: dict | None = None,
    code_version: str | None = None,
):
    lines = [
        f"# {csv_path.name}",
        "",
        *command_block(command),
        "| AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S)-0.1d | time/image (s) |",
        "|---|---|---|---|---|---|",
        "| "
        + " | ".join(
            _fmt(scores.get(k))
            for k in (
                "bop19_average_recall",
                "bop19_average_recall_vsd",
                "bop19_average_recall_mssd",
                "bop19_average_recall_mspd",
                "add_s_0.1d",
                "bop19_average_time_per_image",
            )
        )
        + " |",
        "",
    ]
    per = scores.get("per_object") or {}
    if per:
        cols = ["AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "add_s_0.1d"]
        lines += ["| obj | name | GT instances | " + " | ".join(cols) + " |", "|---" * (len(cols) + 3) + "|"]
        for obj in sorted(per, key=lambda o: int(o)):
            d = per[obj]
            lines.append(
                f"| {obj} | {d.get('name') or '-'} | {d.get('n_targets', '-')} | "
                + " | ".join(_fmt(d.get(c)) for c in cols)
                + " |"
            )
        lines.append("")
    lines += [f"Code (at the start of this command): {code_version or _code_version()}.", ""]
    if run_summary:
        lines += [
            f"Run: {run_summary.get('n_images')} images, {run_summary.get('n_estimates')} estimates, "
            f"{run_summary.get('n_skipped')} skipped, {run_summary.get('n_targets_without_detection')} targets "
            f"without detection; references: {run_summary.get('references')}.",
            "",
        ]
    (out_dir / "eval.md").write_text("\n".join(lines))


def _code_version() -> str:
    """git commit of the package, plus the method files changed since (the run used the working tree)."""
    info = code_version()
    if not info["commit"]:
        return "unknown"
    head = info["commit"][:7]
    if not info["dirty"]:
        return f"commit {head}"
    return f"commit {head} + uncommitted changes (diff sha256 {info['diff_sha256'][:12]})"


def _fmt(v) -> str:
    return f"{float(v):.4f}" if _is_num(v) else ("-" if v is None else str(v))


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
    """The BOP19 target task's scoring of ``csv_path`` (only the targets of the images that were run
    when --images / --max-images restricted the run), the errors table (--errors-table), overlays
    (--overlays N) and eval.md, all written into ``stage`` (published into ``out_dir`` by the
    caller). Returns the scores (evaluate's dict), or None when nothing is scored (said on stderr)."""
    targets_file = write_targets_subset(dataset, args.images, args.max_images, stage / "targets_evaluated.json")
    if targets_file:
        print(f"scoring the targets of the images that were run only ({out_dir / targets_file.name})")
    scores = evaluate_csv(dataset, csv_path, stage, targets_file)
    if not scores.get("n_estimates_scored"):
        print(f"error: nothing scored: no estimate of {csv_path} is of a target; not written", file=sys.stderr)
        return None
    if args.errors_table:
        rows = per_estimate_errors(dataset, csv_path)
        (stage / "errors_per_estimate.json").write_text(json.dumps(rows, indent=1))
        (stage / "errors_per_estimate.md").write_text(errors_markdown(rows, f"Per-estimate errors of {csv_path.name}"))
    print(f"scores ({csv_path.name}): {score_line(scores)}")
    if args.overlays > 0:
        from .overlays import write_overlays

        paths = write_overlays(dataset, csv_path, stage / "overlays", n_images=args.overlays)
        print(f"overlays: {len(paths)} images in {out_dir / 'overlays'}")
    write_eval_md(stage, scores, csv_path, command, run_summary, code_version)
    return scores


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
        return _score_detection_task(args, dataset, csv_path, stage, command, run_summary, code_version)
    scores = score_targets(args, dataset, csv_path, out_dir, stage, command, run_summary, code_version)
    return 0 if scores is not None else 1


if __name__ == "__main__":
    raise SystemExit(main())
