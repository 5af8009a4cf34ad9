"""How the CSV score's exponent on the detector's score decides among the K detections of an object:
the runs of the LM-O matrix (K = 3) re-scored from their caches with other exponents, no new run.

    python results/lmo-dev/exponent_sweep.py [--exponents 0,1,2,3,4,6] [--out results/lmo-dev/exponent_sweep.md]

Each estimate of the run's ``.jsonl`` cache keeps ``det_score``, ``pose_score`` and (``--selection
evidence``, the default) its evidence gate ``gate``; the score ``det_score ** e * gate`` (or
``det_score ** e * clip(pose_score, 0, 1)`` for a ``--selection geometric`` run; e = 3 is
bop_toolkit_adapter.run.scoring's, so that column is the run's own CSV) is written
into a CSV, which the bundled scorer scores on the run's own targets (``targets_evaluated.json``).
The toolkit keeps the ``inst_count`` best-scored estimates per target, so the exponent is what
picks among the K detections. The exponent 3 was chosen on the 20 images of ``*-on20``; the
``heldout-*`` configs are 20 other images with a new draw of the hard detections (seed 1).
Run by results/lmo-dev/run_matrix.sh after the matrix.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from bop_oneviewall.io import atomic_write_text  # noqa: E402
from bop_toolkit_adapter.eval.api import evaluate  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.formats.submission import write_csv  # noqa: E402
from bop_toolkit_adapter.integrity.image_record import ImageRecord  # noqa: E402
from bop_toolkit_adapter.run.records import records_to_estimates  # noqa: E402
from bop_toolkit_adapter.run.scoring import DET_EXPONENT, calibrated_pose_score  # noqa: E402

LMO = REPO / "results" / "lmo-dev"
BOP = REPO.parent / "shared" / "data" / "bop"
#: (label, the K = 3 config, the K = 1 config of the same images and detections)
SETS = [
    ("sim-cnos, the 20 images of the choice", "real-standard-on20", "sim-k1-standard-on20"),
    ("hard-cnos seed 0, the 20 images of the choice", "hard-standard-on20", "hard-k1-standard-on20"),
    ("held out: hard-cnos seed 1, 20 other images", "heldout-hard1", "heldout-hard1-k1"),
]


def cache_records(config: str) -> dict:
    """{(scene_id, im_id): record} of a config's run cache (its first line is the fingerprint)."""
    path = LMO / config / "oneviewall_lmo-test.jsonl"
    lines = path.read_text().splitlines()[1:]
    recs = [json.loads(ln) for ln in lines if ln.strip()]
    if any(r.get("pruned") for r in recs):
        raise SystemExit(
            f"{path}: the run pruned detections (its cache lacks them); re-scoring with another exponent "
            f"needs the run made with --prune-detections off (results/lmo-dev/run_matrix.sh)"
        )
    return {(r["scene_id"], r["im_id"]): r for r in recs}


def pose_term(e: dict) -> float:
    """The run's own pose factor of an estimate: its evidence gate ``g`` (``--selection evidence``,
    the default) where the cache has one, else ``clip(pose_score, 0, 1)`` (``--selection geometric``)."""
    g = e.get("gate")
    return float(g) if g is not None else calibrated_pose_score(e["pose_score"])


def rescored(records: dict, exponent: float) -> dict:
    """{(scene_id, im_id): ImageRecord} with every estimate's score ``det_score ** exponent * pose term``."""
    out = {}
    for key, rec in records.items():
        ests = []
        for e in rec["estimates"]:
            d = float(np.clip(e["det_score"], 0.0, 1.0))
            ests.append({**e, "score": d**exponent * pose_term(e)})
        out[key] = ImageRecord.from_json({**rec, "estimates": ests})
    return out


def ar(config: str, records: dict, work: Path, ds: BopDataset) -> float:
    csv = work / config / "sweep_lmo-test.csv"
    csv.parent.mkdir(parents=True, exist_ok=True)
    write_csv(csv, records_to_estimates(records))
    targets = (LMO / config / "targets_evaluated.json").resolve()
    scores = evaluate(ds, csv, work / config / "eval", progress=False, targets_filename=str(targets), workers=2)
    return float(scores["bop19_average_recall"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--exponents", default="0,1,2,3,4,6")
    p.add_argument("--out", type=Path, default=LMO / "exponent_sweep.md")
    args = p.parse_args(argv)
    exps = [float(x) for x in args.exponents.split(",")]
    ds = BopDataset("lmo", BOP)
    rows = []
    with tempfile.TemporaryDirectory(prefix="exponent_sweep_") as work:
        for label, config, k1 in SETS:
            if not (LMO / config / "oneviewall_lmo-test.jsonl").is_file():
                rows.append(f"| {label} | not run | " + " | ".join("" for _ in exps) + " |")
                continue
            recs = cache_records(config)
            got = [ar(config, rescored(recs, e), Path(work), ds) for e in exps]
            k1_file = LMO / k1 / "scores_bop19.json"
            k1_ar = json.loads(k1_file.read_text())["bop19_average_recall"] if k1_file.is_file() else None
            cells = [f"**{100 * a:.1f}**" if e == DET_EXPONENT else f"{100 * a:.1f}" for e, a in zip(exps, got)]
            k1_cell = "-" if k1_ar is None else f"{100 * k1_ar:.1f}"
            rows.append(f"| {label} | {k1_cell} | " + " | ".join(cells) + " |")
            print(label, k1_cell, cells, flush=True)
    head = " | ".join(f"e = {e:g}" for e in exps)
    text = "\n".join(
        [
            "# The detector-score exponent of the CSV score (LM-O dev, K = 3, standard mode)",
            "",
            "`python results/lmo-dev/exponent_sweep.py`: AR (%) of each K = 3 run re-scored from its cache with",
            "`score = det_score ** e * g` (g: the run's evidence gate, its default `--selection evidence`);",
            "K = 1: the run with one detection per target object. e = 0: the gate alone; bold: the default",
            "(e = 3: the run's own CSV).",
            "",
            f"| detections, images | K = 1 | {head} |",
            "|---|---|" + "---|" * len(exps),
            *rows,
            "",
        ]
    )
    atomic_write_text(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
