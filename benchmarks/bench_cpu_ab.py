"""CPU time per detection of OneViewAll.estimate, a base tree against this one, alternating in one session:
on a shared machine the CPU time of a one-thread process is far less sensitive to the other processes than
its wall time (bench_speed.py's figures), so this is the steadier ratio of the two.

    python benchmarks/bench_cpu_ab.py --base work_dirs/base-cc2d3d7 [--modes standard,lightweight]
                                      [--n-detections 6] [--rounds 3] [--out results/bench_cpu_ab.md]

Each round runs one subprocess per tree (its own code on PYTHONPATH, one torch thread) that estimates the
first ``--n-detections`` detections of bench_pipeline.py's list in every mode after one warm-up estimate,
and reports the process CPU time (``time.process_time``) per detection; the table gives the median over
the rounds and the ratio base / new.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: run in the subprocess of each tree: CPU ms per detection for each mode (JSON on stdout)
CHILD = r"""
import json, sys, time, torch
sys.path.insert(0, sys.argv[1])
from benchmarks.bench_pipeline import load_inputs
from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.pipeline import OneViewAll
torch.set_num_threads(1)
items, _ = load_inputs("lmo", int(sys.argv[2]))
out = {}
for mode in sys.argv[3].split(","):
    est = OneViewAll(PipelineConfig(mode=mode, device="cpu"))
    torch.manual_seed(0)
    est.estimate(*items[0][:5], bbox=items[0][5])
    cpu = []
    for it in items:
        torch.manual_seed(0)
        t0 = time.process_time()
        est.estimate(*it[:5], bbox=it[5])
        cpu.append(time.process_time() - t0)
    out[mode] = 1000 * sum(cpu) / len(cpu)
print(json.dumps(out))
"""


def cpu_ms(code: Path, n: int, modes: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code), "BOP_ONEVIEWALL_SHARED": str(REPO.parent / "shared")}
    res = subprocess.run(
        [sys.executable, "-c", CHILD, str(code), str(n), modes], cwd=code, env=env, capture_output=True, text=True
    )
    if res.returncode:
        raise SystemExit(f"{code}: {res.stderr.strip().splitlines()[-1]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    from bop_oneviewall.io import atomic_write_text

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", type=Path, required=True, help="a checkout of the base commit")
    p.add_argument("--modes", default="standard,lightweight")
    p.add_argument("--n-detections", type=int, default=6)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", type=Path, default=REPO / "results" / "bench_cpu_ab.md")
    args = p.parse_args(argv)
    trees = {"base": args.base.resolve(), "new": REPO}
    got = {w: [] for w in trees}
    for r in range(args.rounds):
        for w, code in trees.items():
            got[w].append(cpu_ms(code, args.n_detections, args.modes))
            print(f"round {r} {w}: {got[w][-1]}", flush=True)
    sha = {
        w: subprocess.run(
            ["git", "-C", str(c), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        for w, c in trees.items()
    }
    lines = [
        "# CPU time per detection: base against this tree, alternating",
        "",
        f"Command: `python benchmarks/bench_cpu_ab.py --base {args.base} --modes {args.modes} "
        f"--n-detections {args.n_detections} --rounds {args.rounds}`; base {sha['base']}, new {sha['new']}; "
        "LM-O dev (bench_pipeline.py's detections), one torch thread, process CPU time per `estimate` "
        f"(ms), median over {args.rounds} rounds; load average {os.getloadavg()[0]:.1f} at the end.",
        "",
        "| mode | base (ms) | new (ms) | ratio base / new | every round base / new |",
        "|---|---|---|---|---|",
    ]
    for mode in args.modes.split(","):
        b = float(np.median([g[mode] for g in got["base"]]))
        n = float(np.median([g[mode] for g in got["new"]]))
        each = ", ".join(f"{x[mode]:.0f} / {y[mode]:.0f}" for x, y in zip(got["base"], got["new"]))
        lines.append(f"| {mode} | {b:.0f} | {n:.0f} | {b / n:.2f}x | {each} |")
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
