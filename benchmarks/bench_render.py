"""Per-render time of bop_oneviewall.render on LM-O models, 640x480, at GT poses of scene 2.

    .venv/bin/python benchmarks/bench_render.py [--objs 1 5] [--reps 20] [--batch 16] [--device cpu]

Prints wall-clock and process CPU time per render (the machine may be shared: CPU time is the
steadier number), single-pose calls (prepared mesh) and one batched call of --batch poses.
Needs the shared LM-O data (BOP_ONEVIEWALL_SHARED or ../shared).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bop_oneviewall.render import prepare_mesh, render_mesh  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objs", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    shared = Path(os.environ.get("BOP_ONEVIEWALL_SHARED", REPO.parent / "shared"))
    ds = BopDataset("lmo", shared / "data" / "bop")
    sc = ds.scene(2)
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    for obj_id in args.objs:
        poses = [(im, g) for im in sc.im_ids for g in sc.gt[im] if g.obj_id == obj_id]
        model = ds.model(obj_id)
        mesh = prepare_mesh(model.vertices, model.faces, device=dev)
        Ks = np.stack([sc.K(im) for im, _ in poses])
        Rs = np.stack([g.R for _, g in poses])
        ts = np.stack([g.t for _, g in poses])
        n = min(args.reps, len(poses))
        for i in range(3):  # warm-up
            render_mesh(mesh, None, Ks[i], Rs[i : i + 1], ts[i : i + 1], 480, 640)
        sync()
        w0, c0 = time.perf_counter(), time.process_time()
        px = 0
        each = []
        for i in range(n):
            a = time.perf_counter()
            out = render_mesh(mesh, None, Ks[i], Rs[i : i + 1], ts[i : i + 1], 480, 640)
            sync()
            each.append(time.perf_counter() - a)
            px += int((out.depth > 0).sum())
        w1, c1 = time.perf_counter(), time.process_time()
        nb = min(args.batch, len(poses))
        out = render_mesh(mesh, None, Ks[:nb], Rs[:nb], ts[:nb], 480, 640)
        sync()
        w2, c2 = time.perf_counter(), time.process_time()
        print(
            f"obj {obj_id:2d}: {model.faces.shape[0]} faces, {px / n:.0f} px/render | single: "
            f"{(w1 - w0) / n * 1e3:.2f} ms wall (min {min(each) * 1e3:.2f}), {(c1 - c0) / n * 1e3:.2f} ms cpu "
            f"| batch {nb}: "
            f"{(w2 - w1) / nb * 1e3:.2f} ms wall, {(c2 - c1) / nb * 1e3:.2f} ms cpu per render "
            f"({args.device}, {args.threads} thread(s))"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
