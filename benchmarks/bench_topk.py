"""Benchmark: the top-K detections of an object estimated one call each vs in one batched call
(``OneViewAll.estimate_many``: the hypotheses of all K detections in the same refiner and scorer
passes), on the images of the 6D-localization runs (``make bench`` runs it).

    python benchmarks/bench_topk.py [--images 6] [--k 3] [--mode standard] [--threads 1]
                                    [--detections FILE] [--device cpu] [--out results/bench_topk.md]

Data: LM-O dev (../shared) with its simulated CNOS detections (``--detections``: another file, for
instance the hard-cnos simulation that results/lmo-dev/run_matrix.sh writes) and the real LINEMOD
references; else the generated mini-split. For every target object of the first ``--images`` images with at least two
of its ``--k`` best detections usable, both ways are timed (one warm-up first, median of 3 rounds
in alternation) and their poses compared: the CPU default (one pass per detection) must give what
``estimate`` gives bit for bit; one stacked pass must give it to float32 rounding (the contract of
``estimate_many``, tests/core/test_pipeline.py: R within 1e-5, t within 1e-3 mm, the score within
1e-5 relative: a stacked pass reduces tensors of another shape, so the last bits may differ). The
command fails when either does not hold.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_pipeline import dataset_inputs  # noqa: E402  (the same inputs as the pipeline benchmark)

from bop_oneviewall.config import PipelineConfig  # noqa: E402
from bop_oneviewall.io import atomic_write_text  # noqa: E402
from bop_oneviewall.pipeline import STACKED_TOLERANCE, OneViewAll  # noqa: E402
from bop_toolkit_adapter.run import select_detections  # noqa: E402

SHARED = REPO.parent / "shared"


def groups(args):
    """[(label, reference, rgb, depth, K, [mask...], [bbox...])]: the usable top-K detections of
    each target object with two or more, and a description of the data."""
    data = "lmo" if (SHARED / "data" / "bop" / "lmo").is_dir() else "mini"
    ds, dets, refs, desc = dataset_inputs(data, args.detections if data == "lmo" else None)
    targets = defaultdict(dict)
    for tg in ds.targets():
        targets[(tg.scene_id, tg.im_id)][tg.obj_id] = tg.inst_count
    by_image = defaultdict(list)
    for d in dets:
        by_image[(d.scene_id, d.im_id)].append(d)
    out = []
    for key in sorted(targets)[: args.images]:
        sel, _ = select_detections(by_image.get(key, []), targets[key], args.k)
        scene = ds.scene(key[0])
        rgb, depth, K = scene.rgb(key[1]), scene.depth_mm(key[1]), scene.K(key[1])
        per_obj = defaultdict(list)
        for d in sel:
            if d.mask is not None and (d.mask & (depth > 0)).any():
                per_obj[int(d.obj_id)].append(d)
        for obj_id, ds_ in sorted(per_obj.items()):
            ref = refs.get(obj_id)
            if ref is None or len(ds_) < 2:
                continue
            out.append(
                (
                    f"{key[0]}/{key[1]} obj {obj_id}",
                    ref,
                    rgb,
                    depth,
                    K,
                    [d.mask for d in ds_],
                    [tuple(d.bbox) for d in ds_],
                )
            )
    return out, desc


R_TOL, T_TOL_MM, SCORE_RTOL = STACKED_TOLERANCE  # estimate_many's contract for a stacked pass


def _same(a, b) -> bool:
    """Bit for bit the same pose and score."""
    return np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and a.score == b.score


def _diffs(a, b) -> tuple[float, float, float]:
    """(max |dR|, max |dt| mm, |d score| relative) between two estimates."""
    return (
        float(np.abs(a.R - b.R).max()),
        float(np.abs(a.t - b.t).max()),
        abs(a.score - b.score) / max(1.0, abs(a.score)),
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", type=int, default=6)
    p.add_argument("--k", type=int, default=3)
    p.add_argument("--mode", default="standard")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--detections", default=None, help="LM-O detections file (default: the simulated CNOS ones)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", type=Path, default=REPO / "results" / "bench_topk.md")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    items, desc = groups(args)
    if not items:
        raise SystemExit("no object with two or more usable detections in these images")
    m = OneViewAll(PipelineConfig(mode=args.mode, device=args.device))
    mb = OneViewAll(PipelineConfig(mode=args.mode, device=args.device, max_batch_detections=8))
    _label, ref, rgb, depth, K, masks, boxes = items[0]
    mb.estimate_many(ref, rgb, depth, K, masks, boxes)  # warm-up
    t_one, t_auto, t_many, same = [], [], [], True  # same: the CPU default's pass, bit for bit
    worst = [0.0, 0.0, 0.0]  # the stacked pass: max |dR|, |dt| mm, relative |d score|
    for _ in range(args.rounds):
        a = c = b = 0.0
        for _label, ref, rgb, depth, K, masks, boxes in items:
            t0 = time.perf_counter()
            one = [m.estimate(ref, rgb, depth, K, mk, bbox=bx) for mk, bx in zip(masks, boxes)]
            t1 = time.perf_counter()
            auto = m.estimate_many(ref, rgb, depth, K, masks, boxes)
            t2 = time.perf_counter()
            many = mb.estimate_many(ref, rgb, depth, K, masks, boxes)
            t3 = time.perf_counter()
            a, c, b = a + (t1 - t0), c + (t2 - t1), b + (t3 - t2)
            same &= all(_same(x, z) for x, z in zip(one, auto))
            for x, y in zip(one, many):
                worst = [max(w, d) for w, d in zip(worst, _diffs(x, y))]
        t_one.append(a)
        t_auto.append(c)
        t_many.append(b)
    close = worst[0] <= R_TOL and worst[1] <= T_TOL_MM and worst[2] <= SCORE_RTOL
    n_det = sum(len(it[5]) for it in items)
    one_s, auto_s, many_s = statistics.median(t_one), statistics.median(t_auto), statistics.median(t_many)
    sizes = sorted(len(it[5]) for it in items)
    cmd = f"python benchmarks/bench_topk.py --images {args.images} --k {args.k} --mode {args.mode}"
    cmd += f" --threads {args.threads}"
    cmd += (f" --detections {args.detections}" if args.detections else "") + f" --device {args.device}"
    text = "\n".join(
        [
            f"# Top-K detections: one call each vs one batched call ({args.mode}, K = {args.k})",
            "",
            f"`{cmd}`; {desc}; torch {torch.__version__}, {args.threads} thread(s), device {args.device}; "
            f"median of {args.rounds} rounds.",
            "",
            "| objects | detections | detections per object | one `estimate` each (s) | `estimate_many`, "
            f"default on {args.device} (s) | `estimate_many`, one stacked pass (s) | stacked vs one each "
            "| default: identical poses and scores | stacked: max diff R / t (mm) / score (rel.) |",
            "|---|---|---|---|---|---|---|---|---|",
            f"| {len(items)} | {n_det} | {min(sizes)}-{max(sizes)} | {one_s:.2f} | {auto_s:.2f} | {many_s:.2f} | "
            f"{one_s / many_s:.2f}x | {'yes' if same else 'NO'} | {worst[0]:.1e} / {worst[1]:.1e} / {worst[2]:.1e}"
            f" ({'within' if close else 'OUTSIDE'} float32 rounding: {R_TOL:g} / {T_TOL_MM:g} / {SCORE_RTOL:g}) |",
            "",
            "One stacked pass: `max_batch_detections=8` (the CUDA default); the CPU default is one pass per",
            "detection (`max_batch_detections` None -> 1 on the CPU), chosen by this measurement.",
            "",
        ]
    )
    atomic_write_text(args.out, text)
    print(text)
    print(f"wrote {args.out}")
    return 0 if same and close else 1


if __name__ == "__main__":
    raise SystemExit(main())
