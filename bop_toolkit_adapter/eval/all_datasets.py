"""``bop-oneviewall eval-all`` (``make eval-all``): every BOP dataset under BOP_PATH (or
``--datasets lmo,tless,...``; ``bop19`` = the seven core datasets), each run and scored as ``make
eval`` does, one summary table, and one folder of leaderboard-ready CSVs.

Per dataset, in ``OUT/<dataset>/`` (the files of ``make eval``: the run's CSV, cache, ``_skips.md``,
``_run.json``, the scorer's files, ``eval.md``), with eval_driver's pieces (run_method, score_targets):

- detections: ``--detections-dir`` (default ``BOP_PATH/detections``), the first file (sorted) that
  matches ``--detections-pattern`` (default ``cnos-fastsam_{dataset}-{split}*.json``: the BOP 2023
  default CNOS detections, the rule of the Makefile's DETECTIONS); ``--detections gt`` for every
  dataset = the GT masks (an oracle). A dataset without detections is skipped, with where to get them.
- references: ``--references`` when it is not ``auto``; else ``--lm-references DIR`` (the real
  LINEMOD frames) for lm / lmo when that folder exists, ``onboarding`` for a BOP-H3 layout
  (onboarding_static/ or onboarding_dynamic/), else ``auto`` (eval_driver.resolve_references).
- scoring: the BOP19 scores (AR, VSD, MSSD, MSPD, ADD(-S)-0.1d) when the dataset's test GT is public
  (the catalog's ``test_gt_public``) and every test scene of the targets has its ``scene_gt.json``;
  else (ITODD, HB) the CSV is run and checked only, and the table says "GT not public" (the BOP
  server scores it).

Outputs in ``OUT``: ``eval_all.md`` / ``eval_all.json`` / ``eval_all.csv`` (one row per dataset:
status, AR and its three terms, ADD(-S)-0.1d, time per image (s), images, targets (instances),
estimates; the BOP19 average over lmo, tless, tudl, icbin, itodd, hb, ycbv once all seven are
scored, else which are missing), rewritten after every dataset; ``submission/``: each finished
dataset's ``METHOD_DATASET-test.csv`` (the leaderboard's file name, checked as ``bop-oneviewall
check --dataset D --bop-path P`` does), ``SUBMIT.md`` (the files, the BOP19 core set, how to
submit), and ``bop19_core.zip`` (the seven core CSVs) once all seven are there.

Resume: each dataset's run resumes from its cache (``run``'s rules: a changed setting, input or code
version refuses to resume, and that dataset fails with the reason); a finished dataset (its
``eval_all_done.json``: the settings, the detections and targets files' sha256 and the CSV's
sha256 all the same) is not redone (``--redo``: redo them from the caches; ``--no-resume``: start
every run fresh). Options that only decide how wide a run goes (workers, engine, Ray, threads) are
passed to every run and do not make a finished dataset stale. A dataset that fails is reported in
the table (and on stderr) and the others go on.

Integrity: one eval-all per ``OUT`` (``OUT/eval_all.lock``, runlock.RunLock: a second one is refused
naming the first; the lock of a killed one is taken over); each dataset's folder is locked and
written as ``make eval`` writes it (``OUT/<dataset>/eval.lock``; its scores and eval.md staged and
published together, eval.publish), its finished record written last; the tables and the submission
files are each written atomically. SIGTERM ends it as Ctrl-C does.

Exit status: 0 = every dataset scored or checked; 1 = some failed or were skipped (see the table);
2 = bad input (no dataset root, no dataset found, bad options); 130 = interrupted (finished datasets
and images are kept: the same command resumes).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
import traceback
import zipfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from bop_oneviewall.io import atomic_path, atomic_write_bytes, atomic_write_json, atomic_write_text

from ..errors import BopInputError
from ..formats.dataset_catalog import BOP19_CORE
from .report import command_block

#: the seven core datasets of the BOP19 ranking, in the leaderboard's order
CORE_DATASETS = BOP19_CORE
DEFAULT_DETECTIONS_PATTERN = "cnos-fastsam_{dataset}-{split}*.json"
LINEMOD_DATASETS = ("lm", "lmo")
DONE_FILE = "eval_all_done.json"
LOCK_NAME = "eval_all.lock"
RECORD_VERSION = 1
CORE_ZIP = "bop19_core.zip"
#: options that do not decide a dataset's result: how wide a run goes (workers, engine, Ray, torch
#: threads: the CSV is the same at any width), progress, extra outputs, and --no-resume (how a run
#: starts, not what it computes)
NOT_RESULT_KEYS = frozenset(
    {
        "no_resume",
        "workers",
        "engine",
        "address",
        "num_workers",
        "cpus_per_worker",
        "gpus_per_worker",
        "max_tries",
        "threads",
        "quiet",
        "overlays",
        "errors_table",
    }
)
#: options eval-all sets per dataset (the rest of its options are passed to every dataset's run)
PER_DATASET_KEYS = frozenset({"dataset", "detections", "references", "out", "results", "bop_path"})

SCORED = "scored"
CHECKED = "GT not public"
FAILED = "failed"
SKIPPED = "skipped"
INTERRUPTED = "interrupted"
PENDING = "pending"
FINISHED = (SCORED, CHECKED)

#: summary columns: (Row field, table heading)
COLUMNS = (
    ("dataset", "dataset"),
    ("status", "status"),
    ("ar", "AR"),
    ("ar_vsd", "AR_VSD"),
    ("ar_mssd", "AR_MSSD"),
    ("ar_mspd", "AR_MSPD"),
    ("add_s_01d", "ADD(-S)-0.1d"),
    ("time_per_image_s", "time/image (s)"),
    ("n_images", "images"),
    ("n_targets", "targets"),
    ("n_estimates", "estimates"),
    ("note", "note"),
)
#: evaluate()'s keys of the score columns
SCORE_KEYS = {
    "ar": "bop19_average_recall",
    "ar_vsd": "bop19_average_recall_vsd",
    "ar_mssd": "bop19_average_recall_mssd",
    "ar_mspd": "bop19_average_recall_mspd",
    "add_s_01d": "add_s_0.1d",
}


@dataclass
class Row:
    """One dataset of the summary. Scores are fractions in [0, 1] (None when not scored); time in s
    per image (the toolkit's bop19_average_time_per_image); n_targets = instances to estimate
    (sum of inst_count over the images run)."""

    dataset: str
    status: str
    note: str = ""
    ar: float | None = None
    ar_vsd: float | None = None
    ar_mssd: float | None = None
    ar_mspd: float | None = None
    add_s_01d: float | None = None
    time_per_image_s: float | None = None
    n_images: int | None = None
    n_targets: int | None = None
    n_estimates: int | None = None
    csv: str | None = None  # the submission CSV, relative to OUT
    detections: str | None = None
    references: str | None = None
    code_version: str | None = None
    reused: bool = False  # finished by an earlier invocation, not redone

    @classmethod
    def from_dict(cls, d: dict) -> Row:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


# ---------------------------------------------------------------------------------------------
# Which datasets, detections and references
# ---------------------------------------------------------------------------------------------


def discover_datasets(bop_path: Path) -> list[str]:
    """The dataset folders under ``bop_path`` (those holding test_targets_bop19.json): the core
    datasets first in the leaderboard's order, then the others by name."""
    found = [p.name for p in Path(bop_path).iterdir() if p.is_dir() and (p / "test_targets_bop19.json").is_file()]
    return order_datasets(found)


def order_datasets(names) -> list[str]:
    core = [n for n in CORE_DATASETS if n in names]
    return core + sorted(n for n in set(names) if n not in CORE_DATASETS)


def parse_datasets(text: str | None, bop_path: Path) -> list[str]:
    """``--datasets``: None / '' / 'all' = every dataset found under ``bop_path``; 'bop19' = the
    seven core datasets; else a comma-separated list (its order kept, duplicates dropped)."""
    if text is None or text.strip() in ("", "all"):
        return discover_datasets(bop_path)
    out: list[str] = []
    for item in text.replace(" ", "").split(","):
        for name in CORE_DATASETS if item == "bop19" else (item,):
            if name and name not in out:
                out.append(name)
    return out


def find_detections(name: str, split: str, det_dir: Path, patterns: list[str]) -> tuple[Path | None, int]:
    """The detections file of dataset ``name``: the first file (sorted) in ``det_dir`` matching the
    first pattern that matches any ({dataset}, {split} filled in). Returns (path or None, number
    of files that matched that pattern)."""
    if not Path(det_dir).is_dir():
        return None, 0
    for pat in patterns:
        matches = sorted(Path(det_dir).glob(pat.format(dataset=name, split=split)))
        matches = [m for m in matches if m.is_file()]
        if matches:
            return matches[0], len(matches)
    return None, 0


def choose_references(name: str, root: Path, spec: str, lm_references: str | None) -> str:
    """The --references of one dataset: ``spec`` when it is not 'auto'; the real LINEMOD frames for
    lm / lmo when ``lm_references`` is a folder; 'onboarding' for a BOP-H3 layout; else 'auto'."""
    from ..references.onboarding import KINDS as ONBOARDING_KINDS

    if spec != "auto":
        return spec
    if name in LINEMOD_DATASETS and lm_references and Path(lm_references).is_dir():
        return str(lm_references)
    if any((Path(root) / k).is_dir() for k in ONBOARDING_KINDS):
        return "onboarding"
    return "auto"


def gt_missing(dataset) -> str | None:
    """Why the test GT of ``dataset`` cannot be scored here, or None when it can: the dataset's test
    GT is not public (the catalog's ``test_gt_public``: ITODD, HB; the BOP server scores them), or a
    scene of the targets has no scene_gt.json."""
    if not dataset.params.test_gt_public:
        return "test GT not public: run and checked, not scored (the BOP server scores it)"
    scenes = sorted({t.scene_id for t in dataset.targets()})
    absent = [s for s in scenes if not (dataset.split_dir / f"{s:06d}" / "scene_gt.json").is_file()]
    if absent:
        return (
            f"no test GT here (no scene_gt.json in test scene(s) {', '.join(str(s) for s in absent[:5])}"
            f"{' ...' if len(absent) > 5 else ''}): run and checked, not scored"
        )
    return None


def detections_hint(name: str, split: str, det_dir: Path, patterns: list[str]) -> str:
    from .driver import BOP23_DETECTIONS_URL

    return (
        f"no detections file {' or '.join(p.format(dataset=name, split=split) for p in patterns)} in {det_dir}; "
        f"get the BOP 2023 default CNOS (FastSAM) detections from {BOP23_DETECTIONS_URL} "
        f"('default detections') into {det_dir}, or pass --detections-dir"
    )


# ---------------------------------------------------------------------------------------------
# One dataset
# ---------------------------------------------------------------------------------------------


def sha256_of(path) -> str | None:
    path = Path(path)
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def dataset_args(args, name: str, bop_path: Path, detections: str, references: str, out_dir: Path):
    """The eval driver's arguments of one dataset: its parser's defaults, eval-all's options (the
    run's method, selection, engine and image options), and this dataset's name, detections,
    references and output folder."""
    from .driver import build_parser

    ns = build_parser().parse_args(
        ["--dataset", name, "--detections", detections, "--references", references, "--out", str(out_dir)]
    )
    for k, v in vars(args).items():
        if k not in PER_DATASET_KEYS and hasattr(ns, k):
            setattr(ns, k, v)
    ns.bop_path = str(bop_path)
    return ns


def dataset_settings(ns, dataset, gt: bool) -> dict:
    """What decides a dataset's result: the driver's arguments (but the width options), the hashes
    of the detections and targets files, whether it is scored."""
    settings = {k: v for k, v in sorted(vars(ns).items()) if k not in NOT_RESULT_KEYS}
    return {
        "record_version": RECORD_VERSION,
        "args": settings,
        "detections_sha256": None if ns.detections == "gt" else sha256_of(ns.detections),
        "targets_sha256": sha256_of(dataset.root / "test_targets_bop19.json"),
        "gt_public": gt,
    }


def _finished_record(out_dir: Path, settings: dict) -> Row | None:
    """The finished row of an earlier invocation when nothing that decides it has changed."""
    path = out_dir / DONE_FILE
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("settings") != settings:
        return None
    csv = out_dir / str(rec.get("csv_name", ""))
    if not csv.is_file() or sha256_of(csv) != rec.get("csv_sha256"):
        return None
    row = Row.from_dict(rec.get("row", {}))
    row.reused = True
    return row


def earlier_rows(out: Path, names: list[str], method: str, split: str) -> list[Row]:
    """Datasets finished in ``out`` by an earlier invocation that this one does not run (another
    --datasets list): their recorded rows, when their CSV is still the one recorded, so that the
    table, the BOP19 line and the submission folder cover everything finished in ``out``."""
    from ..formats.submission import result_filename

    found = []
    for d in order_datasets([p.parent.name for p in Path(out).glob(f"*/{DONE_FILE}")]):
        if d in names:
            continue
        try:
            rec = json.loads((out / d / DONE_FILE).read_text())
        except (OSError, ValueError):
            continue
        csv = out / d / result_filename(method, d, split)
        if rec.get("csv_name") != csv.name or not csv.is_file() or sha256_of(csv) != rec.get("csv_sha256"):
            continue
        row = Row.from_dict(rec.get("row", {}))
        row.reused = True
        row.note = "; ".join(x for x in ("not in this --datasets list", row.note or "") if x)
        found.append(row)
    return found


def check_csv(csv_path: Path, dataset) -> list:
    """The errors ``bop-oneviewall check CSV --dataset D --bop-path P`` reports (file name, rows,
    obj_ids of the dataset, image ids of the split)."""
    from ..formats.submission import validate_csv

    image_ids = {(s, i) for s in dataset.scene_ids for i in dataset.scene(s).im_ids}
    problems = validate_csv(csv_path, dataset=dataset.name, obj_ids=dataset.params.obj_ids, image_ids=image_ids)
    return [p for p in problems if p.severity == "error"]


def _counts(ns, dataset, csv_path: Path, run_summary: dict | None) -> dict:
    """Images, targets (instances) and estimates of the run, and the time per image of its CSV."""
    from ..formats.submission import average_time_per_image, read_csv
    from ..run.selection import image_keys, parse_images, select_images

    tbi = image_keys(dataset, "target")
    keys = select_images(tbi, parse_images(ns.images), ns.max_images)
    ests = read_csv(csv_path)
    return {
        "n_images": int(run_summary["n_images"]) if run_summary else len(keys),
        "n_targets": int(sum(sum(tbi[k].values()) for k in keys)),
        "n_estimates": len(ests),
        "time_per_image_s": average_time_per_image(ests),
    }


def write_checked_md(out_dir: Path, csv_path: Path, row: Row, command: str) -> None:
    """eval.md (into ``out_dir``: the staging folder) of a dataset whose test GT is not public: what
    was run and checked."""
    lines = [
        f"# {csv_path.name}",
        "",
        *command_block(command),
        f"{row.note}. The CSV passes `bop-oneviewall check`.",
        "",
        f"Run: {row.n_images} images, {row.n_targets} targets, {row.n_estimates} estimates, "
        f"{row.time_per_image_s:.4f} s per image; references: {row.references}.",
        "",
        f"Code (at the start of this command): {row.code_version}.",
        "",
    ]
    atomic_write_text(out_dir / "eval.md", "\n".join(lines))


def eval_dataset(name: str, args, ctx: dict) -> Row:
    """Run, check and (test GT at hand) score one dataset into ``OUT/<name>/`` as ``make eval`` does
    (its lock ``eval.lock``, the scores and eval.md staged and published together); then its
    submission CSV is copied to OUT/submission/ and the finished record written."""
    from ..formats.dataset import BopDataset
    from .driver import EVAL_OUTPUTS, dataset_help, run_method, score_targets
    from .publish import eval_outputs

    bop_path, out = ctx["bop_path"], ctx["out"]
    if not (bop_path / name / "test_targets_bop19.json").is_file():
        return Row(name, FAILED, note=dataset_help(name, bop_path).replace("\n", " "))
    dataset = BopDataset(name, bop_path, split=args.split)
    if args.detections == "gt":
        det = "gt"
    else:
        path, n = find_detections(name, args.split, ctx["det_dir"], ctx["patterns"])
        if path is None:
            return Row(name, SKIPPED, note=detections_hint(name, args.split, ctx["det_dir"], ctx["patterns"]))
        if n > 1:
            print(f"note: {n} detections files match for {name}; using {path.name}")
        det = str(path.resolve())
    refs = choose_references(name, dataset.root, args.references, args.lm_references)
    out_dir = out / name
    ns = dataset_args(args, name, bop_path, det, refs, out_dir)
    not_scored = gt_missing(dataset)
    settings = dataset_settings(ns, dataset, not_scored is None)
    if not (args.redo or args.no_resume):
        row = _finished_record(out_dir, settings)
        if row is not None:
            print(f"{name}: finished earlier with the same settings and inputs; not redone (--redo to redo)")
            return row
    command = f"{ctx['command']}  # dataset {name}"
    with eval_outputs(out_dir) as staging:  # out_dir/eval.lock, as make eval into it
        (out_dir / DONE_FILE).unlink(missing_ok=True)
        csv_path, run_summary, error = run_method(ns, dataset, out_dir)
        if error:
            return Row(name, FAILED, note=error, detections=det, references=refs)
        problems = check_csv(csv_path, dataset)
        if problems:
            return Row(name, FAILED, note=f"{csv_path} fails the check: {problems[0].format(csv_path)}")
        row = Row(
            name,
            SCORED if not_scored is None else CHECKED,
            detections=det,
            references=refs,
            code_version=ctx["code_version"],
            **_counts(ns, dataset, csv_path, run_summary),
        )
        if not_scored is None:
            scores = score_targets(ns, dataset, csv_path, out_dir, staging.dir, command, run_summary, row.code_version)
            if scores is None:
                return Row(name, FAILED, note=f"nothing scored: no estimate of {csv_path.name} is of a target")
            for f, k in SCORE_KEYS.items():
                setattr(row, f, float(scores[k]) if scores.get(k) is not None else None)
            row.time_per_image_s = float(scores["bop19_average_time_per_image"])
        else:
            row.note = not_scored
            write_checked_md(staging.dir, csv_path, row, command)
        staging.publish(stale=EVAL_OUTPUTS["target"])
        sub = out / "submission" / csv_path.name
        atomic_write_bytes(sub, csv_path.read_bytes())
        row.csv = str(sub.relative_to(out))
        atomic_write_json(
            out_dir / DONE_FILE,
            {"settings": settings, "csv_name": csv_path.name, "csv_sha256": sha256_of(csv_path), "row": asdict(row)},
        )
    return row


# ---------------------------------------------------------------------------------------------
# Summary and submission
# ---------------------------------------------------------------------------------------------


def bop19_summary(rows: list[Row]) -> dict:
    """The BOP19 average AR over the seven core datasets when all are scored, else which are missing
    and why; plus the mean over the scored core datasets (not the BOP19 score)."""
    by = {r.dataset: r for r in rows}
    scored = {n: by[n].ar for n in CORE_DATASETS if n in by and by[n].status == SCORED and by[n].ar is not None}
    missing = {}
    for n in CORE_DATASETS:
        if n in scored:
            continue
        r = by.get(n)
        missing[n] = (
            "not in this run"
            if r is None
            else ("GT not public: the BOP server scores it" if r.status == CHECKED else r.status)
        )
    out = {"datasets": list(CORE_DATASETS), "complete": not missing, "missing": missing}
    out["average_ar"] = float(sum(scored.values()) / len(scored)) if not missing else None
    out["scored_core"] = sorted(scored, key=CORE_DATASETS.index)
    out["mean_ar_scored_core"] = float(sum(scored.values()) / len(scored)) if scored else None
    return out


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def summary_markdown(rows: list[Row], bop19: dict, method: str, command: str, submission: dict) -> str:
    lines = [
        f"# eval-all: {method}, BOP19 target task",
        "",
        *command_block(command),
        "| " + " | ".join(h for _, h in COLUMNS) + " |",
        "|---" * len(COLUMNS) + "|",
    ]
    for r in rows:
        cells = []
        for f, _ in COLUMNS:
            v = getattr(r, f)
            if f == "note":
                v = "; ".join(x for x in ("finished earlier, not redone" if r.reused else "", v or "") if x)
                v = v.replace("|", "/").replace("\n", " ")
            cells.append(_cell(v) or ("-" if f not in ("note",) else ""))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if bop19["complete"]:
        lines.append(f"**BOP19 average AR ({', '.join(CORE_DATASETS)}): {bop19['average_ar']:.4f}**")
    else:
        miss = "; ".join(f"{n} ({why})" for n, why in bop19["missing"].items())
        lines.append(f"BOP19 average AR: not available, it needs all seven core datasets scored; missing: {miss}.")
        if bop19["scored_core"]:
            lines.append(
                f"Mean AR over the scored core datasets ({', '.join(bop19['scored_core'])}): "
                f"{bop19['mean_ar_scored_core']:.4f} (not the BOP19 score)."
            )
    lines += ["", f"Submission: `submission/` ({len(submission['files'])} CSVs, each passing `bop-oneviewall check`)."]
    if submission["core_zip"]:
        lines.append(f"BOP19 core set: `submission/{submission['core_zip']}` (all seven core CSVs).")
    else:
        lines.append(f"BOP19 core set incomplete: no CSV for {', '.join(submission['core_missing'])}.")
    versions = sorted({r.code_version for r in rows if r.code_version})
    if len(versions) > 1:
        lines += ["", f"Note: the rows were made by different code versions: {'; '.join(versions)}."]
    elif versions:
        lines += ["", f"Code: {versions[0]}."]
    return "\n".join(lines) + "\n"


def summary_csv(rows: list[Row]) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([f for f, _ in COLUMNS] + ["reused", "csv"])
    for r in rows:
        w.writerow([_cell(getattr(r, f)) for f, _ in COLUMNS] + [int(r.reused), r.csv or ""])
    return buf.getvalue()


def write_submission(rows: list[Row], out: Path, method: str, split: str) -> dict:
    """Bring ``OUT/submission/`` in line with the rows: the finished datasets' CSVs (copied again
    from the dataset folder when missing or different), stale CSVs of unfinished datasets removed,
    SUBMIT.md, and bop19_core.zip once the seven core CSVs are there."""
    from ..formats.submission import result_filename

    sub = out / "submission"
    sub.mkdir(parents=True, exist_ok=True)
    files = {}
    for r in rows:
        name = result_filename(method, r.dataset, split)
        dst = sub / name
        if r.status in FINISHED:
            src = out / r.dataset / name
            if src.is_file() and sha256_of(src) != sha256_of(dst):
                atomic_write_bytes(dst, src.read_bytes())
            files[r.dataset] = name
        elif r.status != PENDING and dst.is_file():
            dst.unlink()  # from an earlier state of this dataset that is no longer finished
    keep = set(files.values()) | {result_filename(method, r.dataset, split) for r in rows if r.status == PENDING}
    for p in sub.glob(result_filename(method, "*", split)):
        if p.name not in keep:  # a dataset with no finished record in this folder any more
            p.unlink()
    core_missing = [n for n in CORE_DATASETS if n not in files]
    zpath = sub / CORE_ZIP
    if not core_missing:
        with atomic_path(zpath) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
            for n in CORE_DATASETS:
                z.write(sub / files[n], files[n])
    elif zpath.is_file():
        zpath.unlink()
    lines = [
        f"# Submission files ({method})",
        "",
        "One CSV per dataset, named `METHOD_DATASET-test.csv` as the BOP leaderboard reads it; each passes "
        "`bop-oneviewall check --dataset DATASET --bop-path BOP_PATH`. Upload each file through the BOP "
        "submission form (https://bop.felk.cvut.cz/sub_upload/): one submission per dataset; the BOP19 "
        "ranking needs all seven core datasets (lmo, tless, tudl, icbin, itodd, hb, ycbv) under one method name.",
        "",
        "| dataset | file | status |",
        "|---|---|---|",
    ]
    by = {r.dataset: r for r in rows}
    for d, name in files.items():
        lines.append(f"| {d} | {name} | {by[d].status} |")
    lines.append("")
    if not core_missing:
        lines.append(f"BOP19 core set complete: `{CORE_ZIP}` holds the seven CSVs.")
    else:
        lines.append(f"BOP19 core set incomplete: missing {', '.join(core_missing)}.")
    atomic_write_text(sub / "SUBMIT.md", "\n".join(lines) + "\n")
    return {
        "dir": str(sub),
        "files": files,
        "core_missing": core_missing,
        "core_zip": None if core_missing else CORE_ZIP,
    }


def write_summary(rows: list[Row], out: Path, method: str, split: str, command: str) -> dict:
    """eval_all.md / .json / .csv and the submission folder; returns the JSON written."""
    submission = write_submission(rows, out, method, split)
    bop19 = bop19_summary(rows)
    data = {
        "method": method,
        "split": split,
        "command": command,
        "rows": [asdict(r) for r in rows],
        "bop19": bop19,
        "submission": submission,
    }
    atomic_write_json(out / "eval_all.json", data)
    atomic_write_text(out / "eval_all.csv", summary_csv(rows))
    atomic_write_text(out / "eval_all.md", summary_markdown(rows, bop19, method, command, submission))
    return data


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``run``'s options (method, selection, engine, images; passed to every dataset's run), with
    --datasets / --detections / --references / --out redefined for many datasets."""
    from ..run import add_arguments as add_run_arguments

    add_run_arguments(p)  # p resolves conflicts: the options below replace run's
    p.add_argument(
        "--datasets",
        "--dataset",
        dest="datasets",
        default=None,
        help="comma-separated dataset names (bop19 = the seven core datasets); default: every folder under "
        "--bop-path holding test_targets_bop19.json",
    )
    p.add_argument(
        "--detections",
        default=None,
        help="'gt' = the GT visible masks for every dataset (an oracle); default: each dataset's file in "
        "--detections-dir",
    )
    p.add_argument(
        "--detections-dir", default=None, help="folder of the detections files (default: BOP_PATH/detections)"
    )
    p.add_argument(
        "--detections-pattern",
        default=DEFAULT_DETECTIONS_PATTERN,
        help="comma-separated glob patterns of a dataset's detections file, tried in order ({dataset}, {split} "
        f"filled in; default {DEFAULT_DETECTIONS_PATTERN}, the BOP 2023 default CNOS detections)",
    )
    p.add_argument(
        "--references",
        default="auto",
        help="auto (default: --lm-references for lm/lmo, onboarding for BOP-H3 layouts, else the run's auto) "
        "or a spec of `run --references` for every dataset (e.g. rendered)",
    )
    p.add_argument(
        "--lm-references",
        default=None,
        help="folder of obj_XXXXXX/ real LINEMOD frames used for lm and lmo when it exists "
        "(e.g. ../shared/data/references/linemod_real)",
    )
    p.add_argument("--out", default="results/eval-all", help="output folder (default results/eval-all)")
    p.add_argument("--method", default="oneviewall", help="METHOD part of the CSV names (no '_')")
    p.add_argument("--overlays", type=int, default=0, help="overlay images per scored dataset (default 0)")
    p.add_argument("--errors-table", action="store_true", help="also write each dataset's errors_per_estimate.md")
    p.add_argument(
        "--redo", action="store_true", help="redo finished datasets (their runs still resume from the caches)"
    )
    return p


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "eval-all",
        help="run and score every dataset under BOP_PATH -> summary table + leaderboard CSVs",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        conflict_handler="resolve",
    )
    p.set_defaults(_argv=None)  # the command line (cli.main sets it), for the records
    return add_arguments(p)


def _context(args) -> dict:
    from ..formats.dataset import resolve_bop_path
    from .driver import _code_version

    if args.task != "target":
        raise BopInputError("eval-all runs the BOP19 target task (--task target); use 'make eval TASK=detection'")
    if args.detections not in (None, "gt"):
        raise BopInputError("eval-all --detections takes only 'gt'; a file per dataset comes from --detections-dir")
    bop_path = resolve_bop_path(args.bop_path).resolve()
    det_dir = Path(args.detections_dir) if args.detections_dir else bop_path / "detections"
    patterns = [p.strip() for p in str(args.detections_pattern).split(",") if p.strip()]
    if not patterns:
        raise BopInputError("--detections-pattern is empty")
    argv = sys.argv[1:] if args._argv is None else args._argv
    return {
        "bop_path": bop_path,
        "out": Path(args.out).resolve(),
        "det_dir": det_dir.resolve(),
        "patterns": patterns,
        "code_version": _code_version(),
        "command": "bop-oneviewall " + " ".join(shlex.quote(a) for a in argv),
    }


def _failure_row(name: str, exc: BaseException, out: Path) -> Row:
    """A dataset that raised: the message in the table, the traceback in OUT/<name>/eval_all_error.log."""
    if isinstance(exc, BopInputError):
        return Row(name, FAILED, note=str(exc))
    log = out / name / "eval_all_error.log"
    try:
        log.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(log, "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
        where = f" (traceback in {log})"
    except OSError:
        where = ""
    return Row(name, FAILED, note=f"{type(exc).__name__}: {exc}{where}")


def run_all(args, log=print) -> tuple[int, dict]:
    """Every dataset in turn (a tqdm bar over them), with ``--out`` locked (``OUT/eval_all.lock``: a
    second eval-all into it is refused naming the first; the lock of a killed one is taken over);
    returns (exit status, the summary JSON)."""
    from tqdm import tqdm

    from ..integrity.runlock import RunLock, stale_message
    from ..run import check_numeric_args
    from .publish import check_out_dir

    check_numeric_args(args)
    ctx = _context(args)
    names = parse_datasets(args.datasets, ctx["bop_path"])
    if not names:
        raise BopInputError(
            "no dataset found (no folder holding test_targets_bop19.json); pass --datasets or the right --bop-path",
            ctx["bop_path"],
        )
    out = check_out_dir(ctx["out"])
    with RunLock(out / "eval_all", command=ctx["command"], lock_file=out / LOCK_NAME, what="eval-all") as lock:
        if lock.stale:
            log(stale_message(lock.stale, lock.path))
        rows = [Row(n, PENDING) for n in names]
        earlier = earlier_rows(out, names, args.method, args.split)
        rc = 0
        bar = tqdm(list(enumerate(names)), desc="eval-all", unit="dataset", disable=bool(args.quiet), position=0)
        try:
            for i, name in bar:
                bar.set_postfix_str(name)
                log(f"== {name} ({i + 1}/{len(names)}) ==")
                try:
                    rows[i] = eval_dataset(name, args, ctx)
                except KeyboardInterrupt:
                    rows[i] = Row(name, INTERRUPTED, note="interrupted; the same command resumes from its run cache")
                    rc = 130
                    break
                except Exception as exc:  # noqa: BLE001 - one dataset's failure must not cost the others
                    rows[i] = _failure_row(name, exc, out)
                line = f"{name}: {rows[i].status}" + (f" ({rows[i].note})" if rows[i].note else "")
                print(line, file=sys.stderr if rows[i].status not in FINISHED else sys.stdout)
                write_summary(rows + earlier, out, args.method, args.split, ctx["command"])
        finally:
            bar.close()
        data = write_summary(rows + earlier, out, args.method, args.split, ctx["command"])
    if rc == 0 and any(r.status not in FINISHED for r in rows):
        rc = 1
    return rc, data


def main(args) -> int:
    """``bop-oneviewall eval-all``: see the module docstring for the exit status."""
    from ..integrity.interrupt import sigterm_as_interrupt

    with sigterm_as_interrupt():
        rc, data = run_all(args)
    out = Path(args.out)
    print((out / "eval_all.md").read_text())
    bad = [r for r in data["rows"] if r["status"] not in FINISHED]  # earlier rows are all finished
    if rc == 130:
        print(
            "interrupted: finished datasets and images are kept; run the same command again to resume", file=sys.stderr
        )
    elif bad:
        print(
            f"error: {len(bad)} dataset(s) not finished ({', '.join(r['dataset'] + ': ' + r['status'] for r in bad)}); "
            f"see {out / 'eval_all.md'}",
            file=sys.stderr,
        )
    return rc
