"""CPU time per detection of each mode (process time, 1 thread by default) on LM-O targets with
GT masks, with the median wall-time split projection / refinement / scoring.

    nice .venv/bin/python experiments/timing.py --targets 10
    nice .venv/bin/python experiments/timing.py --targets 10 --threads 2 --prune on   # standard = 78 hypotheses
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bop_oneviewall.config import PipelineConfig  # noqa: E402
from bop_oneviewall.pipeline import OneViewAll  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from experiments.lmo_accuracy import SHARED, load_reference  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--targets", type=int, default=10)
    ap.add_argument("--modes", default="lightweight,standard,full")
    ap.add_argument("--set", action="append", default=[], help="config override key=value (tuples: a/b)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--prune", default=None, choices=["on", "off"], help="force upright pruning (default: the mode's)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each target (the median is over all)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ds = BopDataset("lmo", SHARED / "bop")
    sc = ds.scene(2)
    items = []
    for im in sc.im_ids[::9]:
        for g in sc.gt[im]:
            if (g.visib_fract or 0) > 0.3 and len(items) < args.targets:
                items.append((im, g))
    refs = {g.obj_id: load_reference(g.obj_id) for _, g in items}
    data = [(sc.rgb(im), sc.depth_mm(im), sc.K(im), sc.mask_visib(im, g.gt_id) > 0, refs[g.obj_id]) for im, g in items]
    for mode in args.modes.split(","):
        over = {}
        for kv in args.set:
            k, v = kv.split("=")
            d = getattr(PipelineConfig(), k)
            over[k] = tuple(float(x) for x in v.split("/")) if isinstance(d, tuple) else type(d)(v)
        if args.prune is not None:
            over["upright_pruning"] = args.prune == "on"
        m = OneViewAll(PipelineConfig(mode=mode, device="cpu", **over))
        m.estimate(data[0][4], *data[0][:3], data[0][3])  # warm-up
        cpu, wall, parts = [], [], []
        for rgb, depth, K, mask, ref in data * args.repeat:
            c, w = time.process_time(), time.perf_counter()
            e = m.estimate(ref, rgb, depth, K, mask)
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - w)
            parts.append([e.timings[k] for k in ("projection", "refinement", "scoring")])
        p = np.median(parts, 0)
        print(
            f"{mode:12s} N={e.n_hypotheses:3d} threads {args.threads}: CPU {np.mean(cpu):.3f} s/detection "
            f"(median {np.median(cpu):.3f}), wall {np.mean(wall):.3f} s (median {np.median(wall):.3f}); median wall "
            f"parts projection {p[0]:.3f} refinement {p[1]:.3f} scoring {p[2]:.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
