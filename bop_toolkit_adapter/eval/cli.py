"""``bop-oneviewall eval``: refuse a CSV whose file name breaks the leaderboard's contract
(``METHOD_DATASET-SPLIT[-SPLITTYPE][_ID].csv`` naming --dataset / --split) unless
``--allow-name-mismatch``, validate it as ``check`` does, score it with N worker processes
(``evaluation.evaluate_run``, the path the eval driver takes too) and publish the outputs into
``--out`` as one set (:mod:`.publish`: one eval per folder, all files or none). Exit status as
``run``: 0 scored; 1 the CSV fails the check, or no estimate of it is of a
target (nothing scored); 2 bad input, or an unusable or locked ``--out``; 130 interrupted (Ctrl-C,
SIGTERM: the workers are ended, nothing is published).

``csv_problems`` lives in :mod:`.evaluation` (imported here by its old name)."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..formats.submission import parse_result_filename
from ..integrity.interrupt import sigterm_as_interrupt
from .args import add_scoring_inputs
from .bop24 import main_bop24
from .constants import ALL_ERRORS, DEFAULT_ERRORS, HEADLINE_KEYS
from .evaluation import EvalOptions, csv_problems, evaluate_run, score_into  # noqa: F401 (csv_problems: its old home)
from .report import OUTPUT_NAMES


def name_warnings(path, dataset: str, split: str) -> list[str]:
    """Why the file name would pair the results with another dataset or split on the leaderboard
    (which parses the name as the toolkit's ``inout.parse_result_filename``); [] when it is fine."""
    name = Path(path).name
    try:
        parts = parse_result_filename(path)
    except BopInputError:
        return [
            f"the file name '{name}' is not METHOD_DATASET-SPLIT.csv (METHOD without '_'); the BOP "
            f"leaderboard and toolkit parse the name, expected e.g. 'mymethod_{dataset}-{split}.csv'"
        ]
    out = []
    if parts["dataset"] != dataset:
        out.append(
            f"the file name '{name}' names dataset '{parts['dataset']}' but it is scored as "
            f"--dataset {dataset}; the leaderboard would score it against '{parts['dataset']}'"
        )
    if parts["split"] != split:
        out.append(
            f"the file name '{name}' names split '{parts['split']}' but it is scored as "
            f"--split {split}; the leaderboard would score it against '{parts['split']}'"
        )
    return out


def add_parser(subparsers):
    p = subparsers.add_parser(
        "eval",
        help="score a BOP19 results CSV with the bundled scorers",
        description="BOP19 scoring (VSD, MSSD, MSPD, AR) plus ADD(-S)-0.1d and AUC.",
    )
    add_scoring_inputs(p, "test_targets_bop19.json")
    p.add_argument(
        "--errors", default=",".join(DEFAULT_ERRORS), help=f"comma-separated error types (of {','.join(ALL_ERRORS)})"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes, images split between them (default: the cores available; "
        "the scores are the same for any number)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's; 1 is faster on a busy shared machine)",
    )
    p.add_argument(
        "--task",
        choices=("bop19", "bop24"),
        default="bop19",
        help="bop19: the BOP19 pose-estimation scores (default); bop24: the BOP 2024 6D-detection "
        "mAP (scores_bop24.json; --targets defaults to test_targets_bop24.json)",
    )
    p.add_argument("--no-progress", action="store_true")
    add_name_override(p)
    return p


def add_name_override(p) -> None:
    """``--allow-name-mismatch`` (eval and the eval driver)."""
    p.add_argument(
        "--allow-name-mismatch",
        action="store_true",
        help="score a results file whose name does not name --dataset / --split (METHOD_DATASET-SPLIT.csv); "
        "without it such a file is refused (exit 2), as 'bop-oneviewall check' refuses it, because the "
        "leaderboard would score it against the dataset its name says",
    )


def check_result_name(path, dataset: str, split: str, allow: bool) -> None:
    """Refuse (BopInputError, one line) a results file named for another dataset or split, or not
    named METHOD_DATASET-SPLIT.csv; with ``allow`` only warn."""
    problems = name_warnings(path, dataset, split)
    if problems and not allow:
        raise BopInputError(f"{problems[0]} (pass --allow-name-mismatch to score it anyway)", path)
    for w in problems:
        print(f"warning: {w}", file=sys.stderr)


def main(args) -> int:
    """``bop-oneviewall eval``; the exit status of the module docstring (2 is raised to the CLI)."""
    with sigterm_as_interrupt():
        try:
            check_result_name(args.results, args.dataset, args.split, getattr(args, "allow_name_mismatch", False))
            if getattr(args, "task", "bop19") == "bop24":
                return main_bop24(args)
            return _main_bop19(args)
        except KeyboardInterrupt:
            print(f"interrupted: nothing was written to {args.out}", file=sys.stderr)
            return 130


def _main_bop19(args) -> int:
    if getattr(args, "threads", None):
        torch.set_num_threads(int(args.threads))
    ds = BopDataset(args.dataset, args.bop_path, split=args.split)
    options = EvalOptions(
        task="bop19",
        targets=args.targets,
        errors=tuple(e.strip() for e in args.errors.split(",") if e.strip()),
        device=args.device,
        workers=getattr(args, "workers", None) or None,
        progress=not args.no_progress,
        check_csv=True,
    )
    scores = score_into(ds, args.results, args.out, options, f"of a target of {args.targets}")
    if scores is None:
        return 1
    for k in (*HEADLINE_KEYS, "bop19_average_time_per_image"):
        if k in scores:
            print(f"{k}: {scores[k]:.4f}")
    print(f"wrote {Path(args.out) / OUTPUT_NAMES['scores']}, {OUTPUT_NAMES['summary']}, {OUTPUT_NAMES['plot']}")
    return 0
