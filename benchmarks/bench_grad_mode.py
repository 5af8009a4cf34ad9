"""Benchmark: ``OneViewAll.estimate`` under ``torch.inference_mode`` (what it uses) against the same
code under ``torch.no_grad`` (what it used before), in one process, in alternation.

    python benchmarks/bench_grad_mode.py [--n-detections 8] [--modes standard,lightweight] [--rounds 3]
                                         [--threads 1] [--data lmo|mini] [--out results/bench_grad_mode.md]

Both ways run the same Python code (``estimate`` unwrapped, then called inside the other context), on
the detections of the pipeline benchmark (benchmarks/bench_pipeline.py), with the allocator tuned as
the commands tune it; the torch RNG is seeded before every estimate. Reports the sum over the
detections per round (min and median over the rounds) and whether both ways give the same poses and
scores bit for bit (the command fails when they do not).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_pipeline import load_inputs, machine  # noqa: E402  (the same detections as the pipeline benchmark)

from bop_oneviewall.config import PipelineConfig  # noqa: E402
from bop_oneviewall.io import atomic_write_text  # noqa: E402
from bop_oneviewall.pipeline import OneViewAll  # noqa: E402
from bop_oneviewall.runtime import tune_malloc  # noqa: E402


def _run(est: OneViewAll, items, grad_mode: str):
    """(wall s over all items, [(R, t, score)]) with estimate run under ``grad_mode``."""
    raw = OneViewAll.estimate.__wrapped__  # estimate without its inference_mode decorator
    ctx = torch.inference_mode if grad_mode == "inference_mode" else torch.no_grad
    out = []
    t0 = time.perf_counter()
    for ref, rgb, depth, K, mask, bbox, _label in items:
        torch.manual_seed(0)
        with ctx():
            e = raw(est, ref, rgb, depth, K, mask, bbox=bbox)
        out.append((e.R, e.t, e.score))
    return time.perf_counter() - t0, out


def _same(a, b) -> bool:
    return all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) and x[2] == y[2] for x, y in zip(a, b))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-detections", type=int, default=8)
    p.add_argument("--modes", default="standard,lightweight")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--data", choices=("lmo", "mini"), default="lmo")
    p.add_argument("--out", type=Path, default=REPO / "results" / "bench_grad_mode.md")
    args = p.parse_args(argv)
    tune_malloc()
    torch.set_num_threads(args.threads)
    items, desc = load_inputs(args.data, args.n_detections + 1)
    warm, items = items[0], items[1:]
    rows, same_all = [], True
    for mode in args.modes.split(","):
        est = OneViewAll(PipelineConfig(mode=mode, device="cpu"))
        _run(est, [warm], "no_grad")
        _run(est, [warm], "inference_mode")
        times = {"no_grad": [], "inference_mode": []}
        same = True
        for _ in range(args.rounds):
            ta, oa = _run(est, items, "no_grad")
            tb, ob = _run(est, items, "inference_mode")
            times["no_grad"].append(ta)
            times["inference_mode"].append(tb)
            same &= _same(oa, ob)
        same_all &= same
        a, b = min(times["no_grad"]), min(times["inference_mode"])
        ma, mb = statistics.median(times["no_grad"]), statistics.median(times["inference_mode"])
        rows.append(
            f"| {mode} | {len(items)} | {a:.2f} / {ma:.2f} | {b:.2f} / {mb:.2f} | {a / b:.2f}x / {ma / mb:.2f}x "
            f"| {100 * (1 - b / a):.0f} % | {'yes' if same else 'NO'} |"
        )
        print(rows[-1], flush=True)
    cmd = "python benchmarks/bench_grad_mode.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = "\n".join(
        [
            "# estimate under inference_mode against no_grad (one process, in alternation)",
            "",
            f"Command: `{cmd.strip()}`  ",
            f"Data: {desc}; the detections of benchmarks/bench_pipeline.py after its warm-up one.  ",
            f"Machine: {machine()} (CPU); {args.rounds} rounds, each way once per round; the allocator tuned.",
            "",
            "| mode | detections | no_grad, s (min / median) | inference_mode, s (min / median) | ratio (min / median) "
            "| less time (min) | same poses and scores, bit for bit |",
            "|---|---|---|---|---|---|---|",
            *rows,
            "",
        ]
    )
    atomic_write_text(args.out, text)
    print(f"wrote {args.out}")
    return 0 if same_all else 1


if __name__ == "__main__":
    raise SystemExit(main())
