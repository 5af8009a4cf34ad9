"""The selection evidence of every cached estimate of a run, computed again at the run's own poses (no
new estimate), with each estimate's quality by the bundled scorer (bop_toolkit_adapter/eval/oracle.py):
the data the evidence score's weights are fitted on (fit_gate.py) and checked with.

    python results/lmo-dev/evidence_features.py RUN_DIR [RUN_DIR ...]   -> work_dirs/features/<run>.pkl

Each row: scene_id, im_id, obj_id, rank, det_score, pose_score, quality, the evidence terms of
bop_oneviewall/score/evidence.py (EVIDENCE_TERMS) and the claim (np.packbits of the (H, W) pixels the
estimate explains) for the cross-object overlap.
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
from bop_oneviewall.pipeline import OneViewAll  # noqa: E402
from bop_oneviewall.score.evidence import EVIDENCE_TERMS, evidence_terms  # noqa: E402
from bop_toolkit_adapter.eval.oracle import estimate_quality  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.formats.submission import Estimate  # noqa: E402
from bop_toolkit_adapter.references.provider import ReferenceProvider  # noqa: E402
from bop_toolkit_adapter.run.selection import image_keys, load_detections_arg, select_detections  # noqa: E402

BOP = REPO.parent / "shared" / "data" / "bop"


def cache_records(run_dir: Path) -> tuple[dict, dict]:
    """(the run's fingerprint, {(scene_id, im_id): record}) from its cache."""
    lines = (Path(run_dir) / "oneviewall_lmo-test.jsonl").read_text().splitlines()
    head = json.loads(lines[0])
    recs = [json.loads(ln) for ln in lines[1:] if ln.strip()]
    return head.get("run", head), {(r["scene_id"], r["im_id"]): r for r in recs}


def run_features(ds: BopDataset, run_dir: Path) -> list[dict]:
    run, recs = cache_records(run_dir)
    cfg = PipelineConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in run["config"].items()})
    cfg = PipelineConfig(**{**cfg.__dict__, "device": "cpu"})
    method = OneViewAll(cfg)
    by_image: dict = {}
    for d in load_detections_arg(run["detections"]):
        by_image.setdefault((int(d.scene_id), int(d.im_id)), []).append(d)
    targets = image_keys(ds)
    refs = ReferenceProvider(run["references"], ds, exclude_images=sorted(recs))
    rows, ests = [], []
    for key in sorted(recs):
        rec = recs[key]
        scene = ds.scene(key[0])
        rgb, depth, K = scene.rgb(key[1]), scene.depth_mm(key[1]), scene.K(key[1])
        sel, _ = select_detections(by_image.get(key, []), targets[key], run["detections_per_object"])
        ranks: dict = {}
        det_of = {}
        for d in sel:
            r = ranks.get(int(d.obj_id), 0)
            ranks[int(d.obj_id)] = r + 1
            det_of[(int(d.obj_id), r)] = d
        for e in rec["estimates"]:
            d = det_of[(e["obj_id"], e["rank"])]
            ctx = method.context(refs.get(e["obj_id"]), rgb, depth, K, np.asarray(d.mask, bool), tuple(d.bbox))
            R = torch.tensor(e["R"], dtype=torch.float32).reshape(1, 3, 3)
            t = torch.tensor(e["t"], dtype=torch.float32).reshape(1, 3)
            with torch.no_grad():
                ev = evidence_terms(ctx, R, t, full_claim=True)
            row = {k: key[i] for i, k in enumerate(("scene_id", "im_id"))}
            row.update({k: e[k] for k in ("obj_id", "rank", "det_score", "pose_score", "score")})
            row.update({k: float(ev[k][0]) for k in EVIDENCE_TERMS})
            row["claim"] = np.packbits(ev["claim"][0].numpy())
            row["shape"] = tuple(ev["claim"].shape[1:])
            rows.append(row)
            ests.append(Estimate(key[0], key[1], e["obj_id"], e["score"], np.reshape(e["R"], (3, 3)), e["t"]))
    tg = Path(run_dir) / "targets_evaluated.json"
    q = estimate_quality(ds, ests, str(tg.resolve()) if tg.exists() else "test_targets_bop19.json")
    for row, qi in zip(rows, q):
        row["quality"] = float(qi)
    return rows


def main(argv=None) -> int:
    runs = [Path(a) for a in (argv or sys.argv[1:])]
    ds = BopDataset("lmo", BOP)
    out = REPO / "work_dirs" / "features"
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    for run in runs:
        rows = run_features(ds, run)
        with open(out / f"{run.name}.pkl", "wb") as f:
            pickle.dump(rows, f)
        print(run.name, len(rows), "rows")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
