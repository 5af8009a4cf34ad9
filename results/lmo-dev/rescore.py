"""Re-score a run's cached estimates with the evidence selection (PipelineConfig's evidence_* weights,
bop_oneviewall/score/evidence.py) from the features of evidence_features.py, and score the CSV with the
bundled BOP19 scorer on the run's own targets: the AR the run would have had with --selection evidence
(the poses do not depend on the selection; the run with --selection evidence gives the same CSV
scores to float rounding).

    python results/lmo-dev/rescore.py RUN_DIR [RUN_DIR ...]     (features: work_dirs/features/<run>.pkl)
"""

from __future__ import annotations

import json
import pickle
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from bop_oneviewall.config import PipelineConfig  # noqa: E402
from bop_oneviewall.score.evidence import EVIDENCE_TERMS, evidence_gate  # noqa: E402
from bop_toolkit_adapter.eval.api import evaluate  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.formats.submission import Estimate  # noqa: E402
from bop_toolkit_adapter.run.scoring import combined_score  # noqa: E402

BOP = REPO.parent / "shared" / "data" / "bop"


def rescored(run_dir: Path, config: PipelineConfig) -> tuple[list, list]:
    """(estimates as run, estimates with the evidence score) of a run, from its cache and features."""
    rows = pickle.load(open(REPO / "work_dirs" / "features" / f"{Path(run_dir).name}.pkl", "rb"))
    lines = (Path(run_dir) / "oneviewall_lmo-test.jsonl").read_text().splitlines()[1:]
    recs = {(r["scene_id"], r["im_id"]): r for r in (json.loads(x) for x in lines if x.strip())}
    terms = {k: torch.tensor([r[k] for r in rows]) for k in EVIDENCE_TERMS}
    g = evidence_gate(terms, torch.tensor([r["pose_score"] for r in rows]), config).tolist()
    before, after = [], []
    for r, gi in zip(rows, g):
        e = next(
            x
            for x in recs[(r["scene_id"], r["im_id"])]["estimates"]
            if (x["obj_id"], x["rank"]) == (r["obj_id"], r["rank"])
        )
        R, t = np.reshape(e["R"], (3, 3)), e["t"]
        before.append(Estimate(r["scene_id"], r["im_id"], r["obj_id"], e["score"], R, t))
        after.append(Estimate(r["scene_id"], r["im_id"], r["obj_id"], combined_score(r["det_score"], 0.0, gi), R, t))
    return before, after


def main(argv=None) -> int:
    ds = BopDataset("lmo", BOP)
    cfg = PipelineConfig(device="cpu")
    for run in [Path(a) for a in (argv or sys.argv[1:])]:
        tg = str((run / "targets_evaluated.json").resolve())
        res = {}
        for name, ests in zip(("geometric", "evidence"), rescored(run, cfg)):
            s = evaluate(ds, ests, None, targets_filename=tg, progress=False)
            res[name] = round(float(s["bop19_average_recall"]), 4)
        print(run.name, json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
