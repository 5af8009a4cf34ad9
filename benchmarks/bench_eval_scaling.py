"""Benchmark: scoring time against the number of estimates (1k, 5k, 20k rows generated on LM-O:
per target, estimates near the GT (N(0, 5 mm), 0-10 deg) and random ones in the view, scores drawn
with ties). Two settings: the BOP19 targets (only the inst_count best per target are scored: the
work is capped, the cost must not grow faster than the rows) and every estimate kept (targets with
inst_count raised: the pairs grow with the rows, the cost should grow at most linearly).
Writes results/bench_eval_scaling.md.

    python benchmarks/bench_eval_scaling.py [--rows 1000,5000,20000] [--workers 2] [--errors vsd,mssd,mspd,ad]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bop_oneviewall.io import atomic_write_text  # noqa: E402
from bop_toolkit_adapter.eval.api import GT_RENDER_CACHE, evaluate  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.formats.submission import Estimate, write_csv  # noqa: E402


def generate(ds: BopDataset, n_rows: int, seed: int = 0) -> list[Estimate]:
    """``n_rows`` estimates over the dataset's targets: 60 % near the GT, 40 % random in the view."""
    rng = np.random.default_rng(seed)
    targets = ds.targets()
    out = []
    for i in range(n_rows):
        tg = targets[i % len(targets)]
        gt = next(g for g in ds.scene(tg.scene_id).gt[tg.im_id] if g.obj_id == tg.obj_id)
        if rng.random() < 0.6:
            R = (
                gt.R
                @ Rotation.from_rotvec(rng.normal(size=3) * np.deg2rad(rng.uniform(0, 10)) / np.sqrt(3)).as_matrix()
            )
            t = gt.t + rng.normal(0, 5.0, 3)
        else:
            R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            t = np.array([rng.uniform(-300, 300), rng.uniform(-200, 200), rng.uniform(500, 1500)])
        out.append(Estimate(tg.scene_id, tg.im_id, tg.obj_id, float(np.round(rng.random(), 2)), R, t, 1.0))
    return out


def all_kept_targets(ds: BopDataset, ests: list[Estimate], path: Path) -> Path:
    """A targets file whose inst_count keeps every estimate of each target."""
    n = Counter((e.scene_id, e.im_id, e.obj_id) for e in ests)
    path.write_text(
        json.dumps(
            [
                {
                    "scene_id": t.scene_id,
                    "im_id": t.im_id,
                    "obj_id": t.obj_id,
                    "inst_count": max(t.inst_count, n[(t.scene_id, t.im_id, t.obj_id)]),
                }
                for t in ds.targets()
            ]
        )
    )
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bop-path", default=str(REPO.parent / "shared" / "data" / "bop"))
    ap.add_argument("--dataset", default="lmo")
    ap.add_argument("--rows", default="1000,5000,20000")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--errors", default="vsd,mssd,mspd,ad")
    ap.add_argument("--settings", default="bop19,all", help="bop19 and/or all (every estimate kept)")
    ap.add_argument("--out", default=str(REPO / "results" / "bench_eval_scaling.md"))
    args = ap.parse_args(argv)
    ds = BopDataset(args.dataset, args.bop_path)
    errors = tuple(e for e in args.errors.split(",") if e)
    rows = []
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(x) for x in args.rows.split(",")):
            ests = generate(ds, n)
            csv = write_csv(Path(tmp) / f"scaling_{args.dataset}-test.csv", ests)
            for setting in args.settings.split(","):
                tf = (
                    "test_targets_bop19.json"
                    if setting == "bop19"
                    else str(all_kept_targets(ds, ests, Path(tmp) / f"targets_{n}.json"))
                )
                GT_RENDER_CACHE.clear()
                t0 = time.perf_counter()
                s = evaluate(ds, csv, None, targets_filename=tf, errors=errors, progress=False, workers=args.workers)
                wall = time.perf_counter() - t0
                rows.append((setting, n, s["n_estimates_scored"], wall, s["peak_rss_mb"]))
                print(rows[-1], flush=True)
    lines = [
        "# Scoring time against the number of estimates",
        "",
        f"Command: `python benchmarks/bench_eval_scaling.py {' '.join(argv if argv is not None else sys.argv[1:])}`  ",
        f"{args.dataset}, errors {','.join(errors)}, {args.workers} workers, in-process (no start-up), GT render "
        f"cache cleared before each run; load average {load0:.1f} at start, {os.getloadavg()[0]:.1f} at the end.",
        "",
        "| setting | rows | estimates scored | wall (s) | ms per scored estimate "
        "| peak RSS main / largest worker / total (MB) |",
        "|---|---|---|---|---|---|",
    ]
    for setting, n, scored, wall, peak in rows:
        lines.append(
            f"| {setting} | {n} | {scored} | {wall:.1f} | {1000 * wall / max(scored, 1):.1f} | "
            f"{peak['main']:.0f} / {peak['largest_worker']:.0f} / {peak['total_estimate']:.0f} |"
        )
    lines += [
        "",
        "bop19: only the inst_count best estimates per target are scored (the work is capped); all: "
        "every estimate is scored against the valid GTs. Linear or better: the ms per scored estimate "
        "does not grow with the rows.",
        "",
    ]
    atomic_write_text(Path(args.out), "\n".join(lines))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
