"""Best-of-K oracle of eval_driver runs: the AR of the run's CSV as it is and with each target's
estimates ranked by the bundled scorer's own per-estimate errors (bop_toolkit_adapter/eval/oracle.py),
on the run's own targets (``targets_evaluated.json``). No estimate is run again.

    python results/lmo-dev/oracle.py RUN_DIR [RUN_DIR ...] [--json OUT.json] [--workers 1]

Prints, per run, AR / VSD / MSSD / MSPD / ADD(-S)-0.1d as run and for the oracle; the difference
is what the CSV score's selection loses.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from bop_toolkit_adapter.eval.oracle import oracle_scores  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402

BOP = REPO.parent / "shared" / "data" / "bop"
KEYS = {
    "AR": "bop19_average_recall",
    "VSD": "bop19_average_recall_vsd",
    "MSSD": "bop19_average_recall_mssd",
    "MSPD": "bop19_average_recall_mspd",
    "ADD(-S)": "add_s_0.1d",
}


def summary(scores: dict) -> dict:
    return {k: round(float(scores[v]), 4) for k, v in KEYS.items() if v in scores}


def run_oracle(ds: BopDataset, run_dir: Path, workers: int = 1) -> dict:
    csv = next(Path(run_dir).glob("*_lmo-test.csv"))
    as_run, best, _ = oracle_scores(ds, csv, str((Path(run_dir) / "targets_evaluated.json").resolve()), workers)
    return {"run": summary(as_run), "oracle": summary(best), "n_targets": as_run["n_targets"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--bop-path", type=Path, default=BOP)
    args = p.parse_args(argv)
    ds = BopDataset("lmo", args.bop_path)
    out = {}
    for run in args.runs:
        out[run.name] = res = run_oracle(ds, run, args.workers)
        print(f"{run.name}: AR {res['run']['AR']:.4f} -> oracle {res['oracle']['AR']:.4f} ({json.dumps(res)})")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
