"""Benchmark (`make bench-eval`): full BOP19 (VSD, MSSD, MSPD) plus ADD(-S) scoring of one results
CSV with `bop-oneviewall eval`, as a user runs it (a fresh process: imports, reading, scoring,
outputs), side by side with the official toolkit (check_results_bop19.py + eval_bop19_pose.py, vispy,
the same number of workers) when it is built: the runs are interleaved in one session (ours, toolkit,
then toolkit, ours, ...) so that the load of a shared machine falls on both alike. Reports wall, CPU
(the process and its workers), peak memory, per-stage seconds of our last run, both scores, and the
wall-time ratio. Without the toolkit it times ours alone and prints no ratio. Writes
results/bench_eval.md.

    python benchmarks/bench_eval.py [--bop-path ../shared/data/bop] [--results CSV] [--workers 2] [--runs 2]
        [--toolkit-dir DIR]   # a toolkit built by ../shared/tools/bop_toolkit/setup.sh (default: $BOP_TOOLKIT_DIR)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bop_oneviewall.io import atomic_write_text  # noqa: E402

STAGES = [
    ("loading", "reading CSV, GT, models; selection"),
    ("vsd_loading", "VSD: test depth images"),
    ("vsd_renders", "VSD: renders (estimates + GT instances, boxed)"),
    ("vsd_pixels", "VSD: distance maps, visibility, costs"),
    ("mssd", "MSSD"),
    ("mspd", "MSPD"),
    ("ad", "ADD(-S) (ADI k-d trees for the symmetric objects)"),
    ("matching", "matching + recalls + AUC"),
]


def _cpu_name() -> str:
    """lscpu's model name (else /proc/cpuinfo's, else platform's)."""
    try:
        out = subprocess.run(["lscpu"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def timed(cmd: list[str]) -> dict:
    """Run a command; wall s, CPU s (user + sys of it and its children), peak RSS MB of the largest
    process so far (getrusage of the children: a maximum over this session's runs), its last stdout line."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"command failed ({proc.returncode}): {cmd}\n{proc.stdout[-3000:]}")
    return {
        "wall": wall,
        "cpu": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime),
        "peak_mb": r1.ru_maxrss / 1024.0,
        "last_line": (proc.stdout.strip().splitlines() or [""])[-1],
    }


def _ours(args, csv: Path, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "bop_toolkit_adapter.cli",
        "eval",
        "--dataset",
        args.dataset,
        "--bop-path",
        str(args.bop_path),
        "--results",
        str(csv),
        "--out",
        str(out),
        "--errors",
        args.errors,
        "--workers",
        str(args.workers),
        "--threads",
        "1",
        "--no-progress",
    ]


def _toolkit(args, csv: Path, out: Path) -> list[str]:
    return [
        str(Path(args.toolkit_dir) / "score.sh"),
        "--workers",
        str(args.workers),
        str(args.bop_path),
        str(csv),
        str(out),
    ]


def _row(label, r):
    return f"| {label} | {r['wall']:.1f} | {r['cpu']:.1f} | {r['peak_mb']:.0f} |"


def _mean(xs) -> float:
    return sum(xs) / len(xs)


def report(args, csv, runs, scores, tk_runs, tk_scores, load) -> str:
    walls = [r["wall"] for r in runs]
    peak = scores.get("peak_rss_mb", {})
    lines = [
        "# BOP19 + ADD(-S) scoring speed (`make bench-eval`)",
        "",
        f"Command: `{' '.join(['python', 'benchmarks/bench_eval.py'] + args.argv)}`  ",
        f"Ours: `bop-oneviewall {' '.join(shlex.quote(c) for c in _ours(args, csv, Path('OUT'))[3:])}`  ",
    ]
    if tk_runs:
        lines.append(
            f"Toolkit: `{' '.join(shlex.quote(c) for c in _toolkit(args, csv, Path('OUT')))}` "
            f"(check_results_bop19.py + eval_bop19_pose.py, vispy on llvmpipe, {args.workers} workers)  "
        )
    lines += [
        f"Results file: `{csv.name}` ({scores['n_estimates']} estimates, {scores['n_estimates_scored']} scored, "
        f"{scores['n_targets']} targets)  ",
        f"Machine: {_cpu_name()}, {os.cpu_count()} cores; load average {load[0]:.1f} at the start, "
        f"{load[1]:.1f} at the end  ",
    ]
    if tk_runs:
        tk_walls = [r["wall"] for r in tk_runs]
        per_round = [t / o for t, o in zip(tk_walls, walls)]
        lines.append(
            f"**Speed-up in wall time, side by side: {_mean(tk_walls) / _mean(walls):.1f}x** (toolkit "
            f"{_mean(tk_walls):.1f} s, ours {_mean(walls):.1f} s: means of {len(runs)} interleaved runs each; "
            f"per round {', '.join(f'{x:.1f}x' for x in per_round)}). The machine is shared: other jobs' load "
            f"falls on both (interleaved), but wall times vary from run to run.  "
        )
    else:
        lines.append("No toolkit given (`--toolkit-dir`, `$BOP_TOOLKIT_DIR`): ours alone, no ratio.  ")
    lines += [
        "",
        "| run | wall (s) | CPU (s, with workers) | peak RSS so far (MB, largest process) |",
        "|---|---|---|---|",
    ]
    order = []
    for i in range(len(runs)):
        pair = [("ours", i, runs)] + ([("toolkit", i, tk_runs)] if tk_runs else [])
        order += pair if i % 2 == 0 else pair[::-1]
    lines += [_row(f"{name} {i + 1}", rs[i]) for name, i, rs in order]
    score_keys = (
        "bop19_average_recall_vsd",
        "bop19_average_recall_mssd",
        "bop19_average_recall_mspd",
        "bop19_average_recall",
    )
    lines += [
        "",
        "Scores, ours: " + ", ".join(f"{k} {scores[k]:.4f}" for k in score_keys + ("add_s_0.1d",) if k in scores),
    ]
    if tk_scores:
        lines.append("Scores, toolkit: " + ", ".join(f"{k} {tk_scores[k]:.4f}" for k in score_keys if k in tk_scores))
    lines += [
        "",
        f"Peak memory (our last run): main process {peak.get('main', 0):.0f} MB, largest worker "
        f"{peak.get('largest_worker', 0):.0f} MB; total {peak.get('total_estimate', 0):.0f} MB (main + each "
        f"worker's growth above the pages it shares with the main process after the fork).",
        "",
        "Where our time goes (s, last run, summed over the workers):",
        "",
        "| stage | s |",
        "|---|---|",
    ]
    t = scores.get("timings_s", {})
    lines += [f"| {name} | {t.get(k, 0.0):.2f} |" for k, name in STAGES]
    lines += [f"| total (wall of the scoring call) | {t.get('total', 0.0):.2f} |", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="lmo")
    ap.add_argument("--bop-path", default=str(REPO.parent / "shared" / "data" / "bop"))
    ap.add_argument("--results", default=None, help="CSV (default: the MegaPose submission in <bop-path>/results)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", type=int, default=2, help="runs of each (interleaved with the toolkit's)")
    ap.add_argument("--errors", default="vsd,mssd,mspd,ad")
    ap.add_argument(
        "--toolkit-dir",
        default=os.environ.get("BOP_TOOLKIT_DIR") or None,
        help="the official toolkit built by ../shared/tools/bop_toolkit/setup.sh (its score.sh); default "
        "$BOP_TOOLKIT_DIR; without it ours runs alone and no ratio is printed",
    )
    ap.add_argument("--out", default=str(REPO / "results" / "bench_eval.md"))
    args = ap.parse_args(argv)
    args.argv = list(argv if argv is not None else sys.argv[1:])
    csv = Path(args.results) if args.results else Path(args.bop_path) / "results" / "test-megapose_lmo-test.csv"
    if not csv.is_file():
        print(f"error: {csv} not found (pass --results and --bop-path)", file=sys.stderr)
        return 2
    if args.toolkit_dir and not (Path(args.toolkit_dir) / "score.sh").is_file():
        print(
            f"error: {args.toolkit_dir}/score.sh not found (build it: ../shared/tools/bop_toolkit/setup.sh)",
            file=sys.stderr,
        )
        return 2
    load0 = os.getloadavg()
    runs, tk_runs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            steps = [("ours", runs, _ours(args, csv, Path(tmp) / "out"))]
            if args.toolkit_dir:
                steps.append(("toolkit", tk_runs, _toolkit(args, csv, Path(tmp) / "tk")))
            for name, into, cmd in steps if i % 2 == 0 else steps[::-1]:  # alternate who goes first
                into.append(timed(cmd))
                print(f"{name} {i + 1}: wall {into[-1]['wall']:.1f} s, CPU {into[-1]['cpu']:.1f} s", flush=True)
        scores = json.loads((Path(tmp) / "out" / "scores_bop19.json").read_text())
    tk_scores = json.loads(tk_runs[-1]["last_line"]) if tk_runs else None
    text = report(args, csv, runs, scores, tk_runs, tk_scores, (load0[0], os.getloadavg()[0]))
    atomic_write_text(Path(args.out), text)
    print(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
