"""Benchmark (`make bench-eval`): full BOP19 (VSD, MSSD, MSPD) plus ADD(-S) scoring of one results
CSV with `bop-oneviewall eval`, as a user runs it (a fresh process: imports, reading, scoring,
outputs), N runs: wall, CPU (the process and its workers), peak memory, per-stage seconds, and the
ratio against the official toolkit. Writes results/bench_eval.md.

    python benchmarks/bench_eval.py [--bop-path ../shared/data/bop] [--results CSV] [--workers 2] [--runs 3]
        [--toolkit "SHELL COMMAND"]   # time the toolkit side by side (same runs, same machine)

The reference figure without --toolkit is the toolkit's check + eval_bop19_pose.py on the MegaPose
CSV measured side by side on this 2-core machine, three runs each, quiet: 77.7 s wall,
143.6 s CPU, 241 MB peak (BOP_NUM_WORKERS=2, vispy on llvmpipe)."""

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

TOOLKIT_WALL_S, TOOLKIT_CPU_S, TOOLKIT_PEAK_MB = 77.7, 143.6, 241.0
TOOLKIT_SOURCE = (
    "the toolkit's check_results_bop19.py + eval_bop19_pose.py (vispy, 2 workers) on the same CSV, "
    "measured side by side on this 2-core machine, three runs, quiet"
)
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
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def timed(cmd: list[str] | str, shell: bool = False) -> dict:
    """Run a command; wall s, CPU s (user + sys of it and its children), peak RSS MB of the largest process."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, shell=shell, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"command failed ({proc.returncode}): {cmd}\n{proc.stdout[-3000:]}")
    return {
        "wall": wall,
        "cpu": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime),
        "peak_mb": r1.ru_maxrss / 1024.0,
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


def _row(label, r):
    return f"| {label} | {r['wall']:.1f} | {r['cpu']:.1f} | {r['peak_mb']:.0f} |"


def report(args, csv, runs, scores, tk_runs, load) -> str:
    best = min(runs, key=lambda r: r["wall"])
    med = sorted(r["wall"] for r in runs)[len(runs) // 2]
    tk_wall = sorted(r["wall"] for r in tk_runs)[len(tk_runs) // 2] if tk_runs else TOOLKIT_WALL_S
    src = "measured here, same session (median)" if tk_runs else f"reference figure: {TOOLKIT_SOURCE}"
    peak = scores.get("peak_rss_mb", {})
    lines = [
        "# BOP19 + ADD(-S) scoring speed (`make bench-eval`)",
        "",
        f"Command: `{' '.join(['python', 'benchmarks/bench_eval.py'] + args.argv)}`  ",
        f"Scored: `{' '.join(shlex.quote(c) for c in _ours(args, csv, Path('OUT'))[1:])}`  ",
        f"Results file: `{csv.name}` ({scores['n_estimates']} estimates, {scores['n_estimates_scored']} scored, "
        f"{scores['n_targets']} targets)  ",
        f"Machine: {_cpu_name()}, {os.cpu_count()} cores; load average {load[0]:.1f} at start, "
        f"{load[1]:.1f} at the end",
        "",
        "| run | wall (s) | CPU (s, with workers) | peak RSS (MB, largest process) |",
        "|---|---|---|---|",
    ]
    lines += [_row(f"ours {i + 1}", r) for i, r in enumerate(runs)]
    lines += [_row(f"toolkit {i + 1}", r) for i, r in enumerate(tk_runs)]
    if not tk_runs:
        lines.append(f"| toolkit (reference) | {TOOLKIT_WALL_S} | {TOOLKIT_CPU_S} | {TOOLKIT_PEAK_MB:.0f} |")
    lines += [
        "",
        f"**Speed-up in wall time: {tk_wall / med:.1f}x** (toolkit {tk_wall:.1f} s: {src}; ours: median "
        f"of {len(runs)} runs {med:.1f} s, best {best['wall']:.1f} s, {args.workers} workers).",
        "",
        f"Peak memory (last run): main process {peak.get('main', 0):.0f} MB, largest worker "
        f"{peak.get('largest_worker', 0):.0f} MB; total {peak.get('total_estimate', 0):.0f} MB (main + each "
        f"worker's growth above the pages it shares with the main process after the fork).",
        "",
        "Scores: "
        + ", ".join(
            f"{k} {scores[k]:.4f}"
            for k in (
                "bop19_average_recall_vsd",
                "bop19_average_recall_mssd",
                "bop19_average_recall_mspd",
                "bop19_average_recall",
                "add_s_0.1d",
            )
            if k in scores
        ),
        "",
        "Where the time goes (s, last run, summed over the workers):",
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
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--errors", default="vsd,mssd,mspd,ad")
    ap.add_argument("--toolkit", default=None, help="shell command running the toolkit on the same CSV")
    ap.add_argument("--out", default=str(REPO / "results" / "bench_eval.md"))
    args = ap.parse_args(argv)
    args.argv = list(argv if argv is not None else sys.argv[1:])
    csv = Path(args.results) if args.results else Path(args.bop_path) / "results" / "test-megapose_lmo-test.csv"
    if not csv.is_file():
        print(f"error: {csv} not found (pass --results and --bop-path)", file=sys.stderr)
        return 2
    load0 = os.getloadavg()
    runs, tk_runs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            runs.append(timed(_ours(args, csv, Path(tmp) / "out")))
            print(f"ours {i + 1}: {runs[-1]}", flush=True)
            if args.toolkit:
                tk_runs.append(timed(args.toolkit, shell=True))
                print(f"toolkit {i + 1}: {tk_runs[-1]}", flush=True)
        scores = json.loads((Path(tmp) / "out" / "scores_bop19.json").read_text())
    text = report(args, csv, runs, scores, tk_runs, (load0[0], os.getloadavg()[0]))
    atomic_write_text(Path(args.out), text)
    print(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
