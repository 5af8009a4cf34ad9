"""The one path from a results CSV to its scores and reports: :func:`evaluate_run`, with its options
typed (:class:`EvalOptions`). Every evaluation takes it: the ``eval`` command (BOP19,
``eval.cli``; ``--task bop24``, ``eval.bop24.main_bop24``) and the eval driver (``make eval``,
``eval-all``: ``eval.driver.score_targets`` and its detection task).

It scores into a folder the caller owns (the staging folder of ``eval.publish.eval_outputs``,
published by the caller when the status is 0) and prints nothing: the callers say what they always
said (the headline keys, the score line, "nothing scored" in their own words), so their outputs and
exit codes are what they were."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..formats.submission import validate_csv
from .bop24 import evaluate_bop24
from .constants import DEFAULT_ERRORS
from .core import evaluate
from .parallel import default_workers
from .report import errors_markdown, write_eval_md, write_eval_md_bop24

#: the tasks of :class:`EvalOptions` and their default targets file (in the dataset's folder)
TASK_TARGETS = {"bop19": "test_targets_bop19.json", "bop24": "test_targets_bop24.json"}


@dataclass(frozen=True)
class EvalReport:
    """What ``eval.md`` records (the eval driver): the ``command`` that made it, the run's
    ``_run.json`` summary (None: the CSV was given, not run here, and has none) and the code version
    at the start of the command."""

    command: str
    run_summary: dict | None = None
    code_version: str | None = None


@dataclass(frozen=True)
class EvalOptions:
    """How to evaluate a CSV. ``task``: "bop19" (BOP19 pose estimation: scores_bop19.json,
    summary.md, per_object_recall.png) or "bop24" (the BOP 2024 6D-detection mAP:
    scores_bop24.json, scores_bop24_details.json). ``targets``: the targets file, a name inside the
    dataset folder or a path (None: the task's, :data:`TASK_TARGETS`). ``errors``: the BOP19 error
    types. ``device``: torch device of the scorers (None: theirs, the CPU). ``workers``: BOP19 scoring
    processes, images split between them (None: ``parallel.default_workers()``; the same scores for
    any number). ``progress``: a progress bar (BOP19). ``max_estimates_per_image``: the BOP24 cap
    (None: the toolkit's). ``check_csv``: check the CSV first as ``bop-oneviewall check`` does
    (``cli.csv_problems``, its problems on stderr). ``errors_table`` (BOP19): also
    errors_per_estimate.json / .md; ``overlays`` (BOP19): that many overlay images in overlays/;
    ``report``: also ``eval.md`` (:class:`EvalReport`)."""

    task: str = "bop19"
    targets: str | None = None
    errors: tuple[str, ...] = DEFAULT_ERRORS
    device: str | None = None
    workers: int | None = None
    progress: bool = False
    max_estimates_per_image: int | None = None
    check_csv: bool = False
    errors_table: bool = False
    overlays: int = 0
    report: EvalReport | None = None

    def __post_init__(self):
        if self.task not in TASK_TARGETS:
            raise ValueError(f"EvalOptions.task: expected one of {', '.join(TASK_TARGETS)}, got {self.task!r}")

    @property
    def targets_file(self) -> str:
        """The targets file scored against (``targets``, else the task's)."""
        return self.targets or TASK_TARGETS[self.task]


@dataclass
class EvalResult:
    """What :func:`evaluate_run` did. ``status``: 0 scored (the caller publishes), 1 the CSV fails
    the check (``csv_problems`` > 0, ``scores`` None) or nothing of it is scored (``scores`` says
    how many estimates there were). ``overlays``: the overlay images written."""

    status: int
    scores: dict | None = None
    csv_problems: int = 0
    overlays: list[Path] = field(default_factory=list)

    @property
    def scored(self) -> bool:
        return self.status == 0


def evaluate_run(
    dataset: BopDataset,
    csv_path,
    out_dir,
    options: EvalOptions = EvalOptions(),
    on_scored: Callable[[dict], None] | None = None,
) -> EvalResult:
    """Score the results CSV ``csv_path`` of ``dataset`` as ``options`` say, writing the scorer's
    files (and the errors table, overlays, ``eval.md`` where asked) into ``out_dir``; nothing but
    the scorer's files is written when nothing is scored. ``on_scored(scores)``: called once the CSV
    is scored, before the errors table, overlays and eval.md (the eval driver prints its score line
    there). BopInputError for bad input."""
    out_dir = Path(out_dir)
    if options.check_csv:
        n = csv_problems(csv_path, dataset)
        if n:
            return EvalResult(1, csv_problems=n)
    scores = _score(dataset, csv_path, out_dir, options)
    if not scores.get("n_estimates_scored"):
        return EvalResult(1, scores)
    result = EvalResult(0, scores)
    if on_scored is not None:
        on_scored(scores)
    if options.task == "bop19":
        if options.errors_table:
            rows = per_estimate_errors(dataset, csv_path)
            (out_dir / "errors_per_estimate.json").write_text(json.dumps(rows, indent=1))
            (out_dir / "errors_per_estimate.md").write_text(
                errors_markdown(rows, f"Per-estimate errors of {Path(csv_path).name}")
            )
        if options.overlays > 0:
            from .overlays import write_overlays

            result.overlays = write_overlays(dataset, csv_path, out_dir / "overlays", n_images=options.overlays)
    if options.report is not None:
        r = options.report
        write = write_eval_md if options.task == "bop19" else write_eval_md_bop24
        write(out_dir, scores, Path(csv_path), r.command, r.run_summary, r.code_version)
    return result


def score_into(dataset: BopDataset, results, out, options: EvalOptions, scope: str) -> dict | None:
    """The shared body of the eval commands (``bop-oneviewall eval``, ``eval_bop24``): score the CSV
    ``results`` as ``options`` say into a staging folder and publish it as ``out`` (all the outputs or
    none: :func:`.publish.eval_outputs`). Returns the scores, or None when the CSV fails its checks
    (reported by :func:`csv_problems`) or nothing was scored: then stderr says that none of the CSV's
    estimates is ``scope`` (e.g. "of a target of test_targets_bop19.json") and nothing is written to
    ``out``. BopInputError when ``results`` is not a file."""
    from .publish import eval_outputs

    if not Path(results).is_file():
        raise BopInputError("results file not found", results)
    with eval_outputs(out) as staging:
        result = evaluate_run(dataset, results, staging.dir, options)
        if result.csv_problems:
            return None
        if not result.scored:
            print(
                f"error: nothing scored: none of the {result.scores.get('n_estimates')} estimates of {results} is "
                f"{scope}; nothing written to {out}",
                file=sys.stderr,
            )
            return None
        staging.publish()
    return result.scores


def _score(dataset: BopDataset, csv_path, out_dir: Path, options: EvalOptions) -> dict:
    """The task's scorer on the CSV (its files into ``out_dir``)."""
    kw = {"targets_filename": options.targets} if options.targets else {}
    if options.task == "bop24":
        return evaluate_bop24(
            dataset,
            csv_path,
            out_dir,
            device=options.device,
            max_estimates_per_image=options.max_estimates_per_image,
            **kw,
        )
    return evaluate(
        dataset,
        csv_path,
        out_dir,
        errors=options.errors,
        device=options.device,
        progress=options.progress,
        workers=options.workers or default_workers(),
        **kw,
    )


def csv_problems(results, dataset: BopDataset) -> int:
    """The CSV checked as ``check`` does (the name aside), except for obj_ids: its errors printed (at
    most 20, each with its line) and counted. Rows whose obj_id is not an object of ``dataset`` are
    no error here: the scorers ignore them (one warning, counted in the scores), as the toolkit's
    check accepts them and its eval ignores them; ``bop-oneviewall check`` keeps refusing them."""
    problems = [p for p in validate_csv(results, obj_ids=None, check_name=False) if p.severity == "error"]
    for p in problems[:20]:
        print(p.format(results), file=sys.stderr)
    if problems:
        print(
            f"error: {len(problems)} problem(s) in the results file {results}; see 'bop-oneviewall check'; not scored",
            file=sys.stderr,
        )
    return len(problems)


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
