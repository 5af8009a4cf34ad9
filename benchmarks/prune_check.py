"""The rows the toolkit keeps, today's commit against this tree: the same LM-O dev images and detections
run by both, the kept rows (per target its ``inst_count`` best-scored, ties in file order) compared
row by row, and both CSVs scored by the bundled scorer.

    python benchmarks/prune_check.py [--base 279dc78] [--images 3,61,...] [--workers 2]
                                     [--run-args "--mode standard --upright-pruning on"]
                                     [--out results/prune_check.md]

The base commit is checked out into a ``git worktree`` under work_dirs/ and run with its own code
(PYTHONPATH), this tree with its own; the detections are ../shared's sim-cnos and hard-cnos (made
here, as results/lmo-dev/run_matrix.sh makes it, when missing). Runs resume from their caches (a
finished base run is not redone; a changed tree reruns). Reports per detection source: the CSV rows
of each, the kept rows, how many are identical (scene, image, object, score, R, t: exact, as read
from the CSVs) and the largest differences otherwise, the detections pruned, the CSV's mean time per
image, and the AR (BOP19) and ADD(-S) of both CSVs by this tree's scorer. Exit status 1 when a kept
row differs.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bop_oneviewall.io import atomic_write_text  # noqa: E402
from bop_toolkit_adapter.eval.api import evaluate  # noqa: E402
from bop_toolkit_adapter.eval.selection import build_groups  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.formats.submission import read_csv  # noqa: E402

SHARED = Path(os.environ.get("BOP_ONEVIEWALL_SHARED", REPO.parent / "shared")).resolve()
BOP = SHARED / "data" / "bop"
REAL = SHARED / "data" / "references" / "linemod_real"
#: results/lmo-dev/run_matrix.sh's IMAGES20 (every 5th dev image)
IMAGES20 = "3,61,102,162,224,283,368,438,494,543,615,691,750,770,808,867,909,972,1069,1144"
BASE = "279dc78"
WORK = REPO / "work_dirs" / "prune_check"


def base_worktree(commit: str) -> Path:
    """A detached ``git worktree`` of ``commit`` under work_dirs/ (made once, reused)."""
    path = REPO / "work_dirs" / f"base-{commit[:10]}"
    if not (path / "bop_oneviewall").is_dir():
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), commit], check=True)
    return path


def hard_detections(python: str) -> Path:
    path = REPO / "work_dirs" / "hard-cnos_lmo-test.json"
    if not path.is_file():
        cmd = [python, "-m", "bop_toolkit_adapter.sim.detection_sim", "--dataset", "lmo", "--bop-path", str(BOP)]
        subprocess.run(cmd + ["--out", str(path), "--seed", "0"], check=True, cwd=REPO, env=_env(REPO))
    return path


def _env(code: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(code)}


def run_csv(code: Path, python: str, detections: Path, out: Path, images: str, workers: int, run_args) -> float:
    """``bop-oneviewall run`` with the code of ``code`` (its own PYTHONPATH and working directory);
    returns the wall time (s)."""
    cmd = [python, "-m", "bop_toolkit_adapter.run", "--dataset", "lmo", "--split", "test", "--bop-path", str(BOP)]
    cmd += ["--detections", str(detections), "--references", str(REAL), "--images", images]
    cmd += ["--out", str(out), "--quiet", "--workers", str(workers), *run_args]
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=code, env=_env(code))
    return time.perf_counter() - t0


def kept_rows(ds: BopDataset, csv: Path, targets) -> list[tuple]:
    """(scene, image, object, score, R (9,), t (3,)) of the rows the toolkit keeps, target by target."""
    ests = read_csv(csv)
    groups, _ = build_groups(ds, ests, targets)
    return [
        (e.scene_id, e.im_id, e.obj_id, e.score, e.R.reshape(9), e.t.reshape(3))
        for g in groups
        for e in (ests[i] for i in g.est_idx)
    ]


def compare(a: list[tuple], b: list[tuple]) -> dict:
    """Identical kept rows and the largest differences of the others (same targets in the same order)."""
    same, d_score, d_R, d_t, other_row = 0, 0.0, 0.0, 0.0, 0
    for ra, rb in zip(a, b):
        if ra[:3] != rb[:3]:
            other_row += 1
            continue
        eq = ra[3] == rb[3] and np.array_equal(ra[4], rb[4]) and np.array_equal(ra[5], rb[5])
        same += bool(eq)
        d_score = max(d_score, abs(ra[3] - rb[3]))
        d_R = max(d_R, float(np.abs(ra[4] - rb[4]).max()))
        d_t = max(d_t, float(np.abs(ra[5] - rb[5]).max()))
    return {
        "kept_base": len(a),
        "kept_new": len(b),
        "identical": same,
        "misaligned": other_row + abs(len(a) - len(b)),
        "max_d_score": d_score,
        "max_d_R": d_R,
        "max_d_t_mm": d_t,
    }


def csv_stats(csv: Path) -> dict:
    ests = read_csv(csv)
    times = {}
    for e in ests:
        times[(e.scene_id, e.im_id)] = e.time
    run_json = csv.with_name(csv.stem + "_run.json")
    pruned = json.loads(run_json.read_text()).get("n_pruned", 0) if run_json.is_file() else 0
    return {"rows": len(ests), "time_per_image_s": float(np.mean(list(times.values()))), "pruned": pruned}


def scores(ds: BopDataset, csv: Path, targets_file: Path) -> dict:
    s = evaluate(ds, csv, csv.parent / "eval", progress=False, targets_filename=str(targets_file), workers=2)
    keys = ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd")
    keys += ("bop19_average_recall_mspd", "add_s_0.1d")
    return {k: float(s[k]) for k in keys}


def targets_subset(ds: BopDataset, images: str, path: Path) -> Path:
    want = {int(i) for i in images.split(",")}
    rows = [
        {"scene_id": t.scene_id, "im_id": t.im_id, "obj_id": t.obj_id, "inst_count": t.inst_count}
        for t in ds.targets()
        if t.im_id in want
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(rows))
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", default=BASE, help=f"the commit to compare against (default {BASE})")
    p.add_argument("--images", default=IMAGES20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--run-args", default="--mode standard --upright-pruning on", help="further run options (both)")
    p.add_argument("--sources", default="sim-cnos,hard-cnos")
    p.add_argument("--out", type=Path, default=REPO / "results" / "prune_check.md")
    args = p.parse_args(argv)
    python = sys.executable
    run_args = shlex.split(args.run_args)
    base = base_worktree(args.base)
    base_sha = subprocess.run(["git", "-C", str(base), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    new_sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    dirty = bool(
        subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
    )
    ds = BopDataset("lmo", BOP)
    tfile = targets_subset(ds, args.images, WORK / "targets.json")
    targets = ds.targets(str(tfile))
    sources = {"sim-cnos": BOP / "detections" / "sim-cnos_lmo-test.json", "hard-cnos": None}
    rows, bad = [], 0
    for src in args.sources.split(","):
        det = sources[src] if sources[src] is not None else hard_detections(python)
        csvs, walls = {}, {}
        for who, code in (("base", base), ("new", REPO)):
            csvs[who] = WORK / f"{who}-{src}" / "oneviewall_lmo-test.csv"
            walls[who] = run_csv(code, python, det, csvs[who], args.images, args.workers, run_args)
            print(f"{src} {who}: {walls[who]:.0f} s", flush=True)
        cmp = compare(kept_rows(ds, csvs["base"], targets), kept_rows(ds, csvs["new"], targets))
        bad += cmp["identical"] != cmp["kept_base"] or cmp["misaligned"] > 0
        st = {w: csv_stats(c) for w, c in csvs.items()}
        sc = {w: scores(ds, c, tfile) for w, c in csvs.items()}
        rows.append((src, cmp, st, sc))
        print(src, cmp, st, sc, flush=True)
    lines = [
        "# Kept rows: today's commit against this tree",
        "",
        f"Command: `python benchmarks/prune_check.py --images {args.images} --workers {args.workers} "
        f'--run-args "{args.run_args}"`  ',
        f"Base: {base_sha.strip()[:10]} (a git worktree under work_dirs/); new: {new_sha.strip()[:10]}"
        f"{' + uncommitted changes' if dirty else ''}. LM-O dev, {len(args.images.split(','))} images, "
        f"{len(targets)} targets, real LINEMOD references, K = 3 (default).",
        "",
        "Kept rows = per target the inst_count best-scored rows of the CSV (ties: file order), the "
        "toolkit's selection (bop_toolkit_adapter/eval/selection.py); identical = same scene, image, "
        "object, score, R and t as read from the two CSVs (exact float equality).",
        "",
        "| detections | kept rows (base / new) | identical | max diff score / R / t (mm) | CSV rows (base / new) "
        "| pruned (new) | time per image, CSV (s, base / new) | AR (base / new) | ADD(-S) 0.1d (base / new) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for src, c, st, sc in rows:
        lines.append(
            f"| {src} | {c['kept_base']} / {c['kept_new']} | {c['identical']} | "
            f"{c['max_d_score']:.2g} / {c['max_d_R']:.2g} / {c['max_d_t_mm']:.2g} | "
            f"{st['base']['rows']} / {st['new']['rows']} | {st['new']['pruned']} | "
            f"{st['base']['time_per_image_s']:.2f} / {st['new']['time_per_image_s']:.2f} | "
            f"{100 * sc['base']['bop19_average_recall']:.2f} / {100 * sc['new']['bop19_average_recall']:.2f} | "
            f"{100 * sc['base']['add_s_0.1d']:.2f} / {100 * sc['new']['add_s_0.1d']:.2f} |"
        )
    lines += [
        "",
        "Both CSVs scored by this tree's bundled scorer on the same targets. The time per image "
        "is the CSV's (the method's wall time, detector time 0 here) on a shared machine: see "
        "results/bench_time_per_image.md for the interleaved timing.",
        "",
    ]
    atomic_write_text(args.out, "\n".join(lines))
    print(f"wrote {args.out}; {'all kept rows identical' if not bad else 'KEPT ROWS DIFFER'}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
