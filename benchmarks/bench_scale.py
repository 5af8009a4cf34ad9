"""Benchmark: images/s of ``bop-oneviewall run`` across engines and widths (``make bench-scale``).

    python benchmarks/bench_scale.py [--max-images 20] [--repeat 2] [--threading-images 10]
                                     [--mode standard] [--out results/bench_scale.md]

Input: the LM-O dev images of ../shared (``--bop-path ../shared/data/bop``, the simulated CNOS
detections, the real LINEMOD reference frames); without ../shared, the generated mini-split.

Every configuration is one ``bop-oneviewall run`` command in its own process (``--no-resume``), timed
wall-clock from start to exit (process start, worker start-up and reference loading included):
images/s = images / wall s. Rows:

* scaling (``--max-images`` images, ``--repeat`` runs of each, interleaved so that a noisy
  neighbour hits all rows alike; the mean is compared): ``--workers 1`` vs ``--workers 2`` (goal
  >= 1.7x on 2 cores); ``--engine ray --num-workers 2`` on a running Ray cluster (``ray start
  --head`` on this machine, as a Ray user has one; goal within 15 % of local 2) and on a local Ray
  instance that the run starts and stops itself (shown: Ray's own start and stop are a fixed cost
  per run);
* threading (``--threading-images`` images), idle and beside a competing 2-thread torch job (goal:
  the default within 1.3x of the best in both): the default run (no flags), ``--threads 1``,
  ``--workers 1 --threads 1`` and ``--workers 1 --threads <cores>`` (the old default: one process,
  torch's threads).

Also: peak resident memory per worker and its growth (first vs last image, from ``_run.json``),
and whether all CSVs are identical but for the time column. Speed claims need a quiet machine.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bop_oneviewall.io import atomic_write_text  # noqa: E402

COMPETITOR = (
    "import torch\ntorch.set_num_threads(2)\na = torch.randn(600, 600)\nwhile True:\n    a = torch.tanh(a @ a * 1e-3)\n"
)


def inputs(args) -> dict:
    """--dataset/--bop-path/--detections/--references of the benchmark (LM-O of ../shared, else the mini-split)."""
    shared = REPO.parent / "shared" / "data"
    lmo = shared / "bop" / "lmo"
    if lmo.is_dir() and not args.mini:
        return {
            "name": "LM-O dev (../shared)",
            "dataset": "lmo",
            "bop_path": str(shared / "bop"),
            "detections": str(shared / "bop" / "detections" / "sim-cnos_lmo-test.json"),
            "references": str(shared / "references" / "linemod_real"),
        }
    from bop_toolkit_adapter.sim.mini import make_mini

    mini = make_mini(Path(args.work) / "mini", seed=0)
    return {
        "name": "mini-split (no ../shared)",
        "dataset": "mini",
        "bop_path": str(mini.bop_path),
        "detections": str(mini.detections),
        "references": "auto",
    }


def run_once(inp: dict, args, label: str, flags: list[str], env=None, n_images: int | None = None) -> dict:
    """One run command over ``n_images`` images; returns wall s, images, images/s, the engine summary
    and the CSV rows."""
    out = Path(args.work) / label.replace(" ", "_").replace("-", "") / f"oneviewall_{inp['dataset']}-test.csv"
    cmd = [
        sys.executable,
        "-m",
        "bop_toolkit_adapter.cli",
        "run",
        "--dataset",
        inp["dataset"],
        "--bop-path",
        inp["bop_path"],
        "--detections",
        inp["detections"],
        "--references",
        inp["references"],
        "--mode",
        args.mode,
        "--max-images",
        str(n_images or args.max_images),
        "--out",
        str(out),
        "--no-resume",
        "--quiet",
        *flags,
    ]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{label}: run failed ({r.returncode}):\n{r.stderr[-3000:]}")
    summary = json.loads(out.with_name(out.stem + "_run.json").read_text())
    rows = [ln.rsplit(",", 1)[0] for ln in out.read_text().splitlines()[1:]]
    n = int(summary["n_images"])
    eng = summary.get("engine", {})
    timed = eng.get("wall_s") and eng.get("startup_s") is not None
    steady = n / max(1e-9, eng["wall_s"] - eng["startup_s"]) if timed else float("nan")
    print(f"{label:<48} {wall:7.1f} s  {n / wall:6.3f} img/s  ({steady:6.3f} after start-up)", flush=True)
    return {
        "label": label,
        "flags": " ".join(flags) or "(none)",
        "wall_s": wall,
        "images": n,
        "img_s": n / wall,
        "steady_img_s": steady,
        "startup_s": eng.get("startup_s"),
        "engine": eng,
        "rows": rows,
    }


def threading_rows(inp, args, cores: int, tag: str) -> list[dict]:
    cfgs = [
        ("default", []),
        ("--threads 1", ["--threads", "1"]),
        ("--workers 1 --threads 1", ["--workers", "1", "--threads", "1"]),
        (f"--workers 1 --threads {cores} (old default)", ["--workers", "1", "--threads", str(cores)]),
    ]
    return [run_once(inp, args, f"{tag}: {name}", flags, n_images=args.threading_images) for name, flags in cfgs]


RAY2 = ["--engine", "ray", "--num-workers", "2"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RayCluster:
    """A Ray cluster on this machine for the benchmark (``ray start --head``), as a Ray user has one
    running; its workers at normal priority (``RAY_worker_niceness=0``, the README's recipe)."""

    def __init__(self, cores: int):
        self.ray = str(Path(sys.executable).with_name("ray"))
        if not Path(self.ray).exists():
            self.ray = shutil.which("ray") or "ray"
        self.port, self.cores = _free_port(), cores
        self.env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}

    def __enter__(self):
        cmd = [self.ray, "start", "--head", f"--port={self.port}", f"--num-cpus={self.cores}"]
        cmd += ["--include-dashboard=false", "--disable-usage-stats"]
        subprocess.run(cmd, check=True, capture_output=True, env={**self.env, "RAY_worker_niceness": "0"})
        return f"127.0.0.1:{self.port}"

    def __exit__(self, *exc):
        subprocess.run([self.ray, "stop", "--force"], capture_output=True, env=self.env)


def scaling_rows(inp, args, cores: int) -> list[dict]:
    """--workers 1, --workers 2 and Ray (cluster, local instance), ``args.repeat`` rounds interleaved;
    one dict per configuration with every run and the mean wall."""
    has_ray = not args.no_ray and importlib.util.find_spec("ray") is not None
    if not args.no_ray and not has_ray:
        print("ray not installed: no Ray rows (pip install -e '.[ray]')")
    no_addr = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    cfgs = [("--workers 1", ["--workers", "1"], None), ("--workers 2", ["--workers", "2"], None)]
    if has_ray:
        cfgs += [
            ("--engine ray, 2 workers, running cluster", [*RAY2, "--address"], no_addr),
            ("--engine ray, 2 workers, local instance", RAY2, no_addr),
        ]
    runs: dict[str, list[dict]] = {label: [] for label, _, _ in cfgs}
    for _ in range(args.repeat):
        for label, flags, env in cfgs:
            if flags[-1] == "--address":
                with RayCluster(cores) as address:
                    runs[label].append(run_once(inp, args, label, [*flags, address], env=env))
            else:
                runs[label].append(run_once(inp, args, label, flags, env=env))
    out = []
    for rs in runs.values():
        walls = [r["wall_s"] for r in rs]
        steady = [r["steady_img_s"] for r in rs]
        row = dict(rs[-1])
        n = row["images"]
        flags = row["flags"].split(" --address")[0] + (" --address <cluster>" if "--address" in row["flags"] else "")
        row.update(
            flags=flags,
            walls=walls,
            wall_s=statistics.mean(walls),
            img_s=n / statistics.mean(walls),
            steady_img_s=statistics.mean(steady),
            startup_s=round(statistics.mean(r["startup_s"] or 0.0 for r in rs), 3),
            all_rows=[r["rows"] for r in rs],
        )
        out.append(row)
    return out


def memory_lines(results: list[dict]) -> list[str]:
    lines = [
        "| run | worker | images | first image RSS (MiB) | last RSS (MiB) | peak RSS (MiB) |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        for w, m in sorted(r["engine"].get("memory_mb", {}).items()):
            lines.append(
                f"| {r['label']} | {w} | {m.get('images')} | {m.get('first_rss_mb')} | "
                f"{m.get('last_rss_mb')} | {m.get('peak_rss_mb')} |"
            )
    return lines


def report(inp, args, scale: list[dict], idle: list[dict], busy: list[dict], cores: int, loads) -> str:
    by = {r["label"]: r for r in scale}
    w1, w2 = by["--workers 1"], by["--workers 2"]
    ray_c = by.get("--engine ray, 2 workers, running cluster")
    ray_l = by.get("--engine ray, 2 workers, local instance")
    big = [rows for r in scale for rows in r["all_rows"]]
    small = [r["rows"] for r in idle + busy]
    # the threading runs cover the first images of the scaling runs: their rows must be among those
    same = all(rows == big[0] for rows in big) and all(rows == small[0] for rows in small)
    same = same and (not small or not big or set(small[0]) <= set(big[0]))
    n_csvs = len(big) + len(small)
    lines = [
        f"# Run scaling ({inp['name']}, mode {args.mode})",
        "",
        f"`python benchmarks/bench_scale.py --max-images {args.max_images} --repeat {args.repeat} "
        f"--threading-images {args.threading_images} --mode {args.mode}`; {cores} cores; load average before / "
        f"after: {loads[0]:.2f} / {loads[1]:.2f}. wall: the whole `bop-oneviewall run` command (process start, "
        "worker start-up, input loading and hashing, outputs); images/s = images / wall; after start-up: images / "
        "(engine wall - worker start-up), from `_run.json`.",
        "",
        "Goals:",
        "",
        f"- `--workers 2` / `--workers 1`: {w2['img_s'] / w1['img_s']:.2f}x (goal >= 1.7x)",
    ]
    if ray_c:
        lines.append(
            f"- Ray 2 workers on a running cluster / local 2 workers: {ray_c['img_s'] / w2['img_s']:.2f} (goal >= 0.85)"
        )
    if ray_l:
        lines.append(
            f"- Ray 2 workers on a local instance the run starts and stops / local 2 workers: "
            f"{ray_l['img_s'] / w2['img_s']:.2f} (Ray's start and stop, about 3 s, in every run)"
        )
    for tag, rs in (("idle", idle), ("beside a 2-thread job", busy)):
        if rs:
            best = max(r["img_s"] for r in rs)
            lines.append(f"- {tag}: best / default = {best / rs[0]['img_s']:.2f}x (goal <= 1.3x)")
    lines += [
        f"- CSVs identical (time column aside) across all {n_csvs} runs (the threading runs' images are the "
        f"first of the scaling runs'; their rows compared with those): {'yes' if same else 'NO'}",
        "",
        f"Scaling ({args.max_images} images; {args.repeat} runs of each, interleaved; mean wall):",
        "",
        "| run | flags | wall of each run (s) | mean wall (s) | images/s | vs --workers 1 | start-up (s) "
        "| images/s after start-up |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in scale:
        each = " / ".join(f"{w:.1f}" for w in r["walls"])
        lines.append(
            f"| {r['label']} | `{r['flags']}` | {each} | {r['wall_s']:.1f} | {r['img_s']:.3f} | "
            f"{r['img_s'] / w1['img_s']:.2f}x | {r['startup_s']} | {r['steady_img_s']:.3f} |"
        )
    lines += [
        "",
        f"Threading ({args.threading_images} images, one run each; busy: beside a 2-thread torch job):",
        "",
        "| run | flags | wall (s) | images/s | vs the default | start-up (s) | images/s after start-up |",
        "|---|---|---|---|---|---|---|",
    ]
    for rs in (idle, busy):
        for r in rs:
            lines.append(
                f"| {r['label']} | `{r['flags']}` | {r['wall_s']:.1f} | {r['img_s']:.3f} | "
                f"{r['img_s'] / rs[0]['img_s']:.2f}x | {r['startup_s']} | {r['steady_img_s']:.3f} |"
            )
    lines += ["", "Memory per worker (resident set, from each run's `_run.json`; the last run of a row):", ""]
    lines += memory_lines(scale + idle + busy) + [""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-images", type=int, default=20, help="images of the scaling rows")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each scaling row (interleaved)")
    ap.add_argument("--threading-images", type=int, default=10, help="images of the threading rows")
    ap.add_argument("--mode", default="standard", choices=["lightweight", "standard", "full"])
    ap.add_argument("--mini", action="store_true", help="use the generated mini-split even when ../shared exists")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray rows")
    ap.add_argument("--no-busy", action="store_true", help="skip the runs beside a competing job")
    ap.add_argument("--out", default=str(REPO / "results" / "bench_scale.md"))
    args = ap.parse_args(argv)
    from bop_toolkit_adapter.engine import available_cores

    cores = available_cores()
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as work:
        args.work = work
        inp = inputs(args)
        load0 = os.getloadavg()[0]
        scale = scaling_rows(inp, args, cores)
        idle = threading_rows(inp, args, cores, "idle")
        busy = []
        if not args.no_busy:
            comp = subprocess.Popen([sys.executable, "-c", COMPETITOR])
            try:
                time.sleep(2)
                busy = threading_rows(inp, args, cores, "busy")
            finally:
                comp.kill()
                comp.wait()
        text = report(inp, args, scale, idle, busy, cores, (load0, os.getloadavg()[0]))
    atomic_write_text(args.out, text)
    print(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
