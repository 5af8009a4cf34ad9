"""``bop-oneviewall eval``: validate the CSV as ``check`` does, warn when its file name breaks the
leaderboard's contract (``METHOD_DATASET-SPLIT[-SPLITTYPE][_ID].csv`` naming --dataset / --split),
score it with N worker processes and write the outputs."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from ..dataset import BopDataset
from ..errors import BopInputError
from ..eval_bop24 import main_bop24
from ..submission import parse_result_filename, validate_csv
from .args import add_scoring_inputs
from .constants import ALL_ERRORS, DEFAULT_ERRORS, HEADLINE_KEYS
from .core import evaluate
from .parallel import default_workers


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
    return p


def main(args) -> int:
    if getattr(args, "task", "bop19") == "bop24":
        return main_bop24(args)
    if getattr(args, "threads", None):
        torch.set_num_threads(int(args.threads))
    for w in name_warnings(args.results, args.dataset, args.split):
        print(f"warning: {w}", file=sys.stderr)
    ds = BopDataset(args.dataset, args.bop_path, split=args.split)
    problems = [
        p for p in validate_csv(args.results, obj_ids=ds.params.obj_ids, check_name=False) if p.severity == "error"
    ]
    if problems:
        for p in problems[:20]:
            print(p.format(args.results))
        raise BopInputError(f"{len(problems)} problem(s) in the results file; run 'bop-oneviewall check'", args.results)
    errors = tuple(e.strip() for e in args.errors.split(",") if e.strip())
    workers = args.workers if getattr(args, "workers", None) else default_workers()
    scores = evaluate(
        ds,
        args.results,
        args.out,
        targets_filename=args.targets,
        errors=errors,
        device=args.device,
        progress=not args.no_progress,
        workers=workers,
    )
    for k in (*HEADLINE_KEYS, "bop19_average_time_per_image"):
        if k in scores:
            print(f"{k}: {scores[k]:.4f}")
    print(f"wrote {Path(args.out) / 'scores_bop19.json'}, summary.md, per_object_recall.png")
    return 0
