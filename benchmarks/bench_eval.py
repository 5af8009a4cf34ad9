"""Benchmark: full BOP19 scoring (VSD, MSSD, MSPD + ADD(-S)) of one results CSV with the bundled
scorers, wall time and where it goes. Writes a Markdown report (default results/bench_eval.md).

    python benchmarks/bench_eval.py [--bop-path ../shared/data/bop] [--results CSV] [--threads 2]

Two runs: "cold" (empty GT render cache: what one `bop-oneviewall eval` costs) and "warm" (the GT
renders cached in the same process, as when several CSVs are scored in one process)."""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="lmo")
    ap.add_argument("--bop-path", default=str(REPO.parent / "shared" / "data" / "bop"))
    ap.add_argument("--results", default=None, help="CSV (default: the MegaPose submission in <bop-path>/results)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (1: on a shared 2-core machine two threads oversubscribe)")
    ap.add_argument("--out", default=str(REPO / "results" / "bench_eval.md"))
    ap.add_argument("--no-warm", action="store_true", help="skip the second (GT renders cached) run")
    ap.add_argument("--errors", default="vsd,mssd,mspd,ad")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from bop_toolkit_adapter.dataset import BopDataset
    from bop_toolkit_adapter.evaluate import GT_RENDER_CACHE, evaluate
    from bop_toolkit_adapter.submission import atomic_write_text

    bop = Path(args.bop_path)
    csv = Path(args.results) if args.results else bop / "results" / "test-megapose_lmo-test.csv"
    if not csv.is_file():
        print(f"error: {csv} not found (pass --results and --bop-path)", file=sys.stderr)
        return 2
    errors = tuple(e for e in args.errors.split(",") if e)
    load0 = os.getloadavg()
    runs = []
    GT_RENDER_CACHE.clear()
    for label in ["cold"] + ([] if args.no_warm else ["warm"]):
        ds = BopDataset(args.dataset, bop)  # fresh reader: JSON / depth loading counted in every run
        t0 = time.perf_counter()
        s = evaluate(ds, csv, None, errors=errors, progress=False)
        runs.append((label, time.perf_counter() - t0, s))
        print(f"{label}: {runs[-1][1]:.1f} s  AR {s.get('bop19_average_recall', float('nan')):.4f}  "
              f"{s['timings_s']}", flush=True)
    load1 = os.getloadavg()

    s = runs[0][2]
    keys = [("loading", "loading (CSV, GT, models, per-object setup)"), ("vsd_loading", "VSD: test depth images"),
            ("vsd_renders", "VSD: renders (estimates + GT instances, pixel_offset 0.5, boxed)"),
            ("vsd_pixels", "VSD: distance maps, visibility, costs"), ("mssd", "MSSD"), ("mspd", "MSPD"),
            ("ad", "ADD(-S) (ADI k-d trees for objects 10, 11)"), ("matching", "matching + recalls + AUC")]
    lines = [
        "# BOP19 scoring speed (`make bench-eval`)", "",
        f"Command: `{' '.join([Path(sys.executable).name, 'benchmarks/bench_eval.py'] + (argv or sys.argv[1:]))}`  ",
        f"Results file: `{csv.name}` ({s['n_estimates']} estimates, {s['n_estimates_scored']} scored, "
        f"{s['n_targets']} targets, {args.dataset} dev split, 100 images)  ",
        f"Machine: {_cpu_name()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{args.threads} torch threads; load average {load0[0]:.1f} at start, {load1[0]:.1f} at the end "
        "(the machine is shared: other processes were running)", "",
        "| run | wall (s) | AR_VSD | AR_MSSD | AR_MSPD | AR | ADD(-S)-0.1d |", "|---|---|---|---|---|---|---|"]
    for label, wall, r in runs:
        lines.append(f"| {label} | {wall:.1f} | " + " | ".join(
            f"{r.get(k, float('nan')):.4f}" for k in ("bop19_average_recall_vsd", "bop19_average_recall_mssd",
                                                     "bop19_average_recall_mspd", "bop19_average_recall",
                                                     "add_s_0.1d")) + " |")
    lines += ["", "Where the time goes (s):", "", "| stage | " + " | ".join(l for l, *_ in runs) + " |",
              "|---|" + "---|" * len(runs)]
    for k, name in keys:
        lines.append(f"| {name} | " + " | ".join(f"{r['timings_s'].get(k, 0.0):.2f}" for _, _, r in runs) + " |")
    lines.append("| total | " + " | ".join(f"{r['timings_s'].get('total', 0.0):.2f}" for _, _, r in runs) + " |")
    bop19 = sum(s["timings_s"].get(k, 0.0) for k in ("loading", "vsd_loading", "vsd_renders", "vsd_pixels",
                                                     "mssd", "mspd", "matching"))
    lines += ["", f"BOP19 part only (everything but ADD(-S)), cold: {bop19:.1f} s.", ""]
    atomic_write_text(Path(args.out), "\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
