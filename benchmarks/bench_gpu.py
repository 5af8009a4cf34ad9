"""Latency per detection and peak memory of the learned pipeline (network refiner + network scorer).

One short prepared script for a GPU session (and runnable on CPU with tiny settings, which the
tests do):

    python benchmarks/bench_gpu.py --device cuda                      # N = 14, 78 (~80), 240; fp16 and bf16
    python benchmarks/bench_gpu.py --device cuda --weights-dir weights/   # with the real checkpoints
    python benchmarks/bench_gpu.py --device cpu --width 0.125 --modes lightweight --amp off --repeats 1 --warmup 0

For each mode (lightweight N = 14, standard with upright pruning N = 78 -- the paper's "80" --, full
N = 240) and each autocast dtype it runs ``OneViewAll.estimate`` with refiner = scorer = learned
(3 refinement iterations by default) on a synthetic RGB-D query at 640 x 480 (rendered with
bop_oneviewall.render), and reports the median wall time per detection (CUDA synchronised) split
into projection / refinement / scoring, and the peak CUDA memory (torch.cuda.max_memory_allocated)
for N = 240, with the networks batched by ``--memory-budget-mb`` (default 3000 MB, so N = 240 runs
in one or more batches and stays under 6 GB). Without ``--weights-dir`` the networks have random
weights of the full FoundationPose layout: latency and memory do not depend on the weight values.

Writes a JSON report (``--out``, default results/bench_gpu.json) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bop_oneviewall.config import PipelineConfig  # noqa: E402
from bop_oneviewall.networks import RefineNet, ScoreNet  # noqa: E402
from bop_oneviewall.pipeline import OneViewAll  # noqa: E402
from bop_oneviewall.refine.learned import LearnedRefiner  # noqa: E402
from bop_oneviewall.score.learned import LearnedScorer  # noqa: E402

MODES = {
    "lightweight": dict(mode="lightweight"),
    "standard": dict(mode="standard", upright_pruning=True),
    "full": dict(mode="full"),
}
GB = 2**30


def synthetic_scene(height=480, width=640, seed=0):
    """A procedural object seen by a reference view and a query view (mm, LM-like intrinsics)."""
    from bop_oneviewall.train.synth import SynthConfig, make_sample, procedural_meshes

    mesh = procedural_meshes(2, seed=seed)[1]
    return make_sample(
        mesh, 1, seed, SynthConfig(height=height, width=width, focal_px=572.0, dist_range=(600.0, 900.0))
    )


def build_modules(args, device):
    if args.weights_dir:
        refiner = LearnedRefiner.from_weights(
            args.weights_dir, device, iterations=args.iterations, memory_budget_mb=args.memory_budget_mb
        )
        scorer = LearnedScorer.from_weights(args.weights_dir, device, memory_budget_mb=args.memory_budget_mb)
    else:
        torch.manual_seed(0)
        refiner = LearnedRefiner(
            RefineNet(width=args.width).to(device), iterations=args.iterations, memory_budget_mb=args.memory_budget_mb
        )
        scorer = LearnedScorer(ScoreNet(width=args.width).to(device), memory_budget_mb=args.memory_budget_mb)
    return refiner, scorer


def run(args) -> dict:
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda given but CUDA is not available")
    if args.threads:
        torch.set_num_threads(args.threads)
    scene = synthetic_scene(args.height, args.width_px)
    refiner, scorer = build_modules(args, device)
    report = {
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__,
        "width": refiner.net.width,
        "weights": args.weights_dir
        or ("random (full FoundationPose layout)" if args.width == 1 else f"random (width {args.width:g})"),
        "iterations": args.iterations,
        "memory_budget_mb": args.memory_budget_mb,
        "repeats": args.repeats,
        "results": [],
    }
    for amp in args.amp:
        refiner.amp = scorer.amp = None if amp == "off" else amp
        if device.type == "cuda" and amp == "bf16" and not torch.cuda.is_bf16_supported():
            report["results"].append({"amp": amp, "skipped": "bf16 not supported on this GPU"})
            continue
        for mode in args.modes:
            cfg = PipelineConfig(
                device=str(device), iterations=args.iterations, refiner="learned", scorer="learned", **MODES[mode]
            )
            ova = OneViewAll(cfg, refiner=refiner, scorer=scorer)
            times, parts = [], []
            if device.type == "cuda":
                torch.cuda.synchronize(device)
                torch.cuda.empty_cache()
                torch.cuda.reset_peak_memory_stats(device)
            for i in range(args.warmup + args.repeats):
                t0 = time.perf_counter()
                est = ova.estimate(scene.reference, scene.rgb, scene.depth_mm, scene.K, scene.mask)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                dt = time.perf_counter() - t0
                if i >= args.warmup:
                    times.append(dt)
                    parts.append(est.timings)
            rec = {
                "mode": mode,
                "n_hypotheses": est.n_hypotheses,
                "amp": amp,
                "latency_ms_median": round(1000 * statistics.median(times), 2),
                "latency_ms_min": round(1000 * min(times), 2),
                "parts_ms_median": {k: round(1000 * statistics.median(p[k] for p in parts), 2) for k in parts[0]},
                "refine_batch": refiner.last_batch_size,
                "score_batch": scorer.last_batch_size,
            }
            if device.type == "cuda":
                peak = torch.cuda.max_memory_allocated(device)
                rec["peak_memory_gb"] = round(peak / GB, 3)
                rec["under_6gb"] = bool(peak < 6 * GB)
            report["results"].append(rec)
            print(
                f"{amp:>4} {mode:>11} N={rec['n_hypotheses']:>3}: {rec['latency_ms_median']:9.1f} ms/detection "
                f"(refine batch {rec['refine_batch']}, score batch {rec['score_batch']})"
                + (f", peak {rec['peak_memory_gb']:.2f} GB" if "peak_memory_gb" in rec else ""),
                flush=True,
            )
    return report


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--modes", nargs="+", default=["lightweight", "standard", "full"], choices=list(MODES))
    p.add_argument("--amp", nargs="+", default=["fp16", "bf16"], choices=["fp16", "bf16", "off"])
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--width", type=float, default=1.0, help="network width (1 = FoundationPose layout)")
    p.add_argument("--weights-dir", default=None, help="real checkpoints (default: random weights)")
    p.add_argument("--memory-budget-mb", type=float, default=3000.0)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width-px", type=int, default=640)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=str(REPO / "results" / "bench_gpu.json"))
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    report = run(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
