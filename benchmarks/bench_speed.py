"""Time per image and per detection, a base commit against this tree, measured side by side in one
session: per-stage latency (benchmarks/bench_pipeline.py of each tree) and the run's CSV time on LM-O
dev images, the two trees taking turns (base, new, base, new, ...) so that the load of a shared
machine hits both; the rows the toolkit keeps compared and both CSVs scored.

    python benchmarks/bench_speed.py [--base main] [--images 3,102,...] [--modes standard,lightweight]
                                     [--rounds 2] [--n-detections 8] [--workers 1] [--out results/bench_speed.md]

The base is checked out as a detached ``git worktree`` under work_dirs/ (benchmarks/prune_check.py) and
run with its own code (PYTHONPATH), this tree with its own; both with one torch thread, ``nice`` as
the caller set it. Per stage: the median ms per detection of bench_pipeline.py (projection,
refinement, scoring, total), the median over the rounds. Per run: the CSV's time column averaged
over the images (the method's wall time per image, detector time included) and the estimates'
``wall_s`` averaged over the detections (the run's .jsonl cache), the mean over the rounds; the
ratio is base / new. The kept rows (per target its inst_count best-scored rows) of the last round's
CSVs are compared (scene, image, object, score, R, t) and both CSVs are scored by this tree's scorer.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.prune_check import (  # noqa: E402
    BOP,
    SHARED,
    base_worktree,
    compare,
    kept_rows,
    run_csv,
    scores,
    targets_subset,
)
from bop_oneviewall.io import atomic_write_text  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.formats.submission import read_csv  # noqa: E402

#: ten LM-O dev images spread over the split (every other of prune_check's IMAGES20)
IMAGES10 = "3,102,224,368,494,615,750,808,909,1069"
WORK = REPO / "work_dirs" / "bench_speed"


def _sha(path: Path) -> str:
    return subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()


def stage_times(code: Path, python: str, modes: list[str], n: int) -> dict:
    """{mode: row of bench_pipeline.py's JSON} from the tree ``code`` (its own bench_pipeline.py)."""
    out = Path(tempfile.mkdtemp(prefix="bench_speed_")) / "stages.md"
    cmd = [python, str(code / "benchmarks" / "bench_pipeline.py"), "--n-detections", str(n), "--threads", "1"]
    cmd += ["--modes", ",".join(modes), "--data", "lmo", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(code), "BOP_ONEVIEWALL_SHARED": str(SHARED)}
    subprocess.run(cmd, check=True, cwd=code, env=env, stdout=subprocess.DEVNULL)
    return json.loads(out.with_suffix(".json").read_text())["modes"]


def run_times(csv: Path) -> dict:
    """The CSV's mean time per image (s), the estimates' mean wall time per detection (s, the .jsonl
    cache), and the counts."""
    ests = read_csv(csv)
    per_image = {(e.scene_id, e.im_id): e.time for e in ests}
    walls, pruned = [], 0
    for line in csv.with_suffix(".jsonl").read_text().splitlines():
        rec = json.loads(line)
        walls += [float(e["wall_s"]) for e in rec.get("estimates", [])]
        pruned += len(rec.get("pruned", []))
    return {
        "time_per_image_s": float(np.mean(list(per_image.values()))),
        "time_per_detection_s": float(np.mean(walls)) if walls else float("nan"),
        "images": len(per_image),
        "estimates": len(walls),
        "pruned": pruned,
    }


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{cpu}; {os.cpu_count()} logical CPUs; load average {load:.1f} at the end"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", default="main", help="commit or branch to compare against (default main)")
    p.add_argument("--images", default=IMAGES10)
    p.add_argument("--modes", default="standard,lightweight")
    p.add_argument("--rounds", type=int, default=2, help="turns of each tree (stages and runs)")
    p.add_argument("--n-detections", type=int, default=8, help="detections of the per-stage benchmark")
    p.add_argument("--workers", type=int, default=1, help="run workers (both trees)")
    p.add_argument("--out", type=Path, default=REPO / "results" / "bench_speed.md")
    args = p.parse_args(argv)
    python = sys.executable
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    base_sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", args.base], capture_output=True, text=True)
    base = base_worktree(base_sha.stdout.strip())
    trees = {"base": base, "new": REPO}
    shas = {w: _sha(c) for w, c in trees.items()}
    dirty = bool(
        subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
    )
    det = BOP / "detections" / "sim-cnos_lmo-test.json"
    ds = BopDataset("lmo", BOP)
    tfile = targets_subset(ds, args.images, WORK / "targets.json")
    targets = ds.targets(str(tfile))
    stages = {w: [] for w in trees}
    runs = {(w, m): [] for w in trees for m in modes}
    csvs = {}
    for r in range(args.rounds):
        for who, code in trees.items():
            stages[who].append(stage_times(code, python, modes, args.n_detections))
            totals = {m: round(v["median_total_ms"]) for m, v in stages[who][-1].items()}
            print(f"round {r} {who} stages (ms per detection): {totals}", flush=True)
        for mode in modes:
            for who, code in trees.items():
                csv = WORK / f"{who}-{mode}" / "oneviewall_lmo-test.csv"
                run_args = ["--mode", mode, "--threads", "1", "--no-resume"]
                run_csv(code, python, det, csv, args.images, args.workers, run_args)
                runs[(who, mode)].append(run_times(csv))
                csvs[(who, mode)] = csv
                print(f"round {r} {who} {mode}: {runs[(who, mode)][-1]}", flush=True)
    lines = [
        "# Time per image and per detection: base against this tree, side by side",
        "",
        f"Command: `python benchmarks/bench_speed.py --base {args.base} --images {args.images} --modes {args.modes} "
        f"--rounds {args.rounds} --n-detections {args.n_detections} --workers {args.workers}`  ",
        f"Base: {shas['base'][:10]} ({args.base}, a git worktree under work_dirs/); new: {shas['new'][:10]}"
        f"{' + uncommitted changes' if dirty else ''}.  ",
        f"Machine: {machine()}; one torch thread per process, the two trees taking turns ({args.rounds} rounds).  ",
        f"Data: LM-O dev ({len(args.images.split(','))} images, {len(targets)} targets), simulated CNOS "
        "detections, real LINEMOD references, default settings otherwise (K = 3, pruning of detections on).",
        "",
        "## Per stage (benchmarks/bench_pipeline.py, median ms per detection, median over the rounds)",
        "",
        "| mode | tree | total | projection | refinement | scoring | total ratio base / new |",
        "|---|---|---|---|---|---|---|",
    ]
    for mode in modes:
        med = {
            w: {
                k: float(np.median([s[mode][f"median_{k}_ms"] for s in stages[w]]))
                for k in ("total", "projection", "refinement", "scoring")
            }
            for w in trees
        }
        for w in trees:
            m = med[w]
            ratio = f"{med['base']['total'] / m['total']:.2f}x" if w == "new" else ""
            lines.append(
                f"| {mode} | {w} | {m['total']:.0f} | {m['projection']:.0f} | {m['refinement']:.0f} | "
                f"{m['scoring']:.0f} | {ratio} |"
            )
    lines += [
        "",
        f"## The run (`bop-oneviewall run`, {args.workers} worker(s), --threads 1), mean over the rounds",
        "",
        "| mode | tree | time per image, CSV (s) | time per detection (s) | estimates / pruned | ratio per image "
        "| ratio per detection | kept rows identical (of) | max diff score / R / t (mm) | AR | ADD(-S) 0.1d |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    summary = {}
    for mode in modes:
        mean = {
            w: {
                k: float(np.mean([x[k] for x in runs[(w, mode)]])) for k in ("time_per_image_s", "time_per_detection_s")
            }
            for w in trees
        }
        cmp = compare(kept_rows(ds, csvs[("base", mode)], targets), kept_rows(ds, csvs[("new", mode)], targets))
        sc = {w: scores(ds, csvs[(w, mode)], tfile) for w in trees}
        summary[mode] = {"runs": {w: runs[(w, mode)] for w in trees}, "compare": cmp, "scores": sc}
        for w in trees:
            last = runs[(w, mode)][-1]
            r_img = mean["base"]["time_per_image_s"] / mean[w]["time_per_image_s"]
            r_det = mean["base"]["time_per_detection_s"] / mean[w]["time_per_detection_s"]
            extra = (
                f"{r_img:.2f}x | {r_det:.2f}x | {cmp['identical']} ({cmp['kept_base']}) | "
                f"{cmp['max_d_score']:.2g} / {cmp['max_d_R']:.2g} / {cmp['max_d_t_mm']:.2g}"
                if w == "new"
                else " | | | "
            )
            lines.append(
                f"| {mode} | {w} | {mean[w]['time_per_image_s']:.2f} | {mean[w]['time_per_detection_s']:.3f} | "
                f"{last['estimates']} / {last['pruned']} | {extra} | {100 * sc[w]['bop19_average_recall']:.2f} | "
                f"{100 * sc[w]['add_s_0.1d']:.2f} |"
            )
    lines += [
        "",
        "Kept rows = per target the inst_count best-scored rows (the toolkit's selection); identical = same "
        "scene, image, object, score, R and t as read from the CSVs (exact). AR (BOP19) and ADD(-S) by this "
        "tree's scorer on the same targets. Every round's numbers: work_dirs/bench_speed/summary.json.",
        "",
    ]
    atomic_write_text(args.out, "\n".join(lines))
    atomic_write_text(
        WORK / "summary.json",
        json.dumps({"command": shlex.join(sys.argv), "shas": shas, "stages": stages, "modes": summary}, indent=1),
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
