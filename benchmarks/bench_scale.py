"""Benchmark: images/s of ``bop-oneviewall run`` across engines and widths (``make bench-scale``).

    python benchmarks/bench_scale.py [--max-images 10] [--mode standard] [--out results/bench_scale.md]

Input: the LM-O dev images of ../shared (``--bop-path ../shared/data/bop``, the simulated CNOS
detections, the real LINEMOD reference frames); without ../shared, the generated mini-split.

Every configuration is one ``bop-oneviewall run`` command in its own process (``--no-resume``), timed
wall-clock from start to exit (process start, worker start-up and reference loading included):
images/s = images / wall s. Rows:

* scaling: ``--workers 1`` vs ``--workers 2`` (goal >= 1.7x on 2 cores), ``--engine ray
  --num-workers 2`` (a local Ray instance) vs local 2 (goal within 15 %);
* threading, idle and beside a competing 2-thread torch job (goal: the default within 1.3x of
  the best in both): the default run (no flags), ``--threads 1``, ``--workers 1 --threads 1`` and
  ``--workers 1 --threads <cores>`` (the old default: one process, torch's threads).

Also: peak resident memory per worker and its growth (first vs last image, from ``_run.json``),
and whether all CSVs are identical but for the time column. Speed claims need a quiet machine.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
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
    from bop_toolkit_adapter.mini import make_mini

    mini = make_mini(Path(args.work) / "mini", seed=0)
    return {
        "name": "mini-split (no ../shared)",
        "dataset": "mini",
        "bop_path": str(mini.bop_path),
        "detections": str(mini.detections),
        "references": "auto",
    }


def run_once(inp: dict, args, label: str, flags: list[str], env=None) -> dict:
    """One run command; returns wall s, images, images/s, the engine summary and the CSV rows."""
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
        str(args.max_images),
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
    return [run_once(inp, args, f"{tag}: {name}", flags) for name, flags in cfgs]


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
    w1, w2, ray2 = scale[0], scale[1], scale[2] if len(scale) > 2 else None
    allr = scale + idle + busy
    same = all(r["rows"] == allr[0]["rows"] for r in allr)
    lines = [
        f"# Run scaling ({inp['name']}, mode {args.mode}, {args.max_images} images)",
        "",
        f"`python benchmarks/bench_scale.py --max-images {args.max_images} --mode {args.mode}`; {cores} cores; "
        f"load average before / after: {loads[0]:.2f} / {loads[1]:.2f}. wall: the whole command; images/s = "
        f"images / wall; after start-up: images / (engine wall - worker start-up), from `_run.json`.",
        "",
        "| run | flags | wall (s) | images/s | vs --workers 1 | start-up (s) | images/s after start-up |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in allr:
        lines.append(
            f"| {r['label']} | `{r['flags']}` | {r['wall_s']:.1f} | {r['img_s']:.3f} | "
            f"{r['img_s'] / w1['img_s']:.2f}x | {r['startup_s']} | {r['steady_img_s']:.3f} |"
        )
    lines += ["", "Goals:", "", f"- `--workers 2` / `--workers 1`: {w2['img_s'] / w1['img_s']:.2f}x (goal >= 1.7x)"]
    if ray2:
        lines.append(f"- Ray 2 workers / local 2 workers: {ray2['img_s'] / w2['img_s']:.2f} (goal: >= 0.85)")
    for tag, rs in (("idle", idle), ("beside a 2-thread job", busy)):
        if rs:
            best = max(r["img_s"] for r in rs)
            lines.append(f"- {tag}: best / default = {best / rs[0]['img_s']:.2f}x (goal <= 1.3x)")
    lines += (
        [
            f"- CSVs identical (time column aside) across all {len(allr)} runs: {'yes' if same else 'NO'}",
            "",
            "Memory per worker (resident set, from each run's `_run.json`):",
            "",
        ]
        + memory_lines(allr)
        + [""]
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-images", type=int, default=10)
    ap.add_argument("--mode", default="standard", choices=["lightweight", "standard", "full"])
    ap.add_argument("--mini", action="store_true", help="use the generated mini-split even when ../shared exists")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray row")
    ap.add_argument("--no-busy", action="store_true", help="skip the runs beside a competing job")
    ap.add_argument("--out", default=str(REPO / "results" / "bench_scale.md"))
    args = ap.parse_args(argv)
    from bop_toolkit_adapter.engine import available_cores

    cores = available_cores()
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as work:
        args.work = work
        inp = inputs(args)
        load0 = os.getloadavg()[0]
        scale = [
            run_once(inp, args, "--workers 1", ["--workers", "1"]),
            run_once(inp, args, "--workers 2", ["--workers", "2"]),
        ]
        if not args.no_ray:
            if importlib.util.find_spec("ray") is None:
                print("ray not installed: no Ray row (pip install -e '.[ray]')")
            else:
                scale.append(
                    run_once(
                        inp,
                        args,
                        "--engine ray 2 workers",
                        ["--engine", "ray", "--num-workers", "2"],
                        env={k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"},
                    )
                )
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
