"""Convergence basin of the ICP refiner on LM-O targets: GT rotated by a fixed angle about random
axes (+ translation noise), refined, fraction with ADD(-S) < 0.1 d, per angle.

    nice .venv/bin/python experiments/basin.py --images 6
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
from bop_oneviewall.geometry import so3_exp  # noqa: E402
from bop_oneviewall.pipeline import OneViewAll  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from experiments.lmo_accuracy import SHARED, load_reference  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=6)
    ap.add_argument("--stride", type=int, default=17)
    ap.add_argument("--per", type=int, default=12)
    ap.add_argument("--angles", default="10,20,30,45,60,90")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--pt2pt", type=float, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    over = {}
    for kv in args.set:
        k, v = kv.split("=")
        d = getattr(PipelineConfig(), k)
        over[k] = tuple(float(x) for x in v.split("/")) if isinstance(d, tuple) else type(d)(v)
    cfg = PipelineConfig(device="cpu", **over)
    m = OneViewAll(cfg)
    if args.pt2pt is not None:
        m.refiner.pt2pt = args.pt2pt
    ds = BopDataset("lmo", SHARED / "bop")
    sc = ds.scene(2)
    targets = ds.targets()
    ims = sorted({t.im_id for t in targets})[:: args.stride][: args.images]
    angles = [float(a) for a in args.angles.split(",")]
    g = torch.Generator().manual_seed(0)
    res = {a: [] for a in angles}
    refs = {}
    t_ref = 0.0
    n_ref = 0
    for im in ims:
        rgb, depth, K = sc.rgb(im), sc.depth_mm(im), sc.K(im)
        for gt in sc.gt[im]:
            o = gt.obj_id
            if (gt.visib_fract or 0) < 0.3 or o not in ds.params.obj_ids:
                continue
            if o not in refs:
                refs[o] = load_reference(o)
            mask = sc.mask_visib(im, gt.gt_id) > 0
            ctx = m.context(refs[o], rgb, depth, K, mask)
            pts = torch.as_tensor(ds.model(o).vertices[::10], dtype=torch.float32)
            Rg = torch.as_tensor(gt.R, dtype=torch.float32)
            tg = torch.as_tensor(gt.t, dtype=torch.float32)
            ax = torch.randn(len(angles) * args.per, 3, generator=g)
            ax = ax / ax.norm(dim=-1, keepdim=True)
            ang = torch.tensor(angles).repeat_interleave(args.per)[:, None] * np.pi / 180
            R0 = so3_exp(ax * ang) @ Rg
            t0 = tg + torch.randn(len(ax), 3, generator=g) * 8.0
            s = time.perf_counter()
            R1, t1 = m.refiner.refine(ctx, R0, t0)
            t_ref += time.perf_counter() - s
            n_ref += len(ax)
            pe = torch.einsum("nij,pj->npi", R1, pts) + t1[:, None]
            pg = pts @ Rg.T + tg
            if o in (10, 11):
                err = torch.cdist(pg[None].expand(len(ax), -1, -1), pe).min(-1).values.mean(-1)
            else:
                err = (pe - pg).norm(dim=-1).mean(-1)
            ok = (err < 0.1 * ds.models_info[o].diameter).reshape(len(angles), args.per).float().mean(1)
            for a, v in zip(angles, ok):
                res[a].append(float(v))
    print(cfg)
    print("instances", len(res[angles[0]]), f"refine time per hypothesis {1000 * t_ref / max(n_ref, 1):.2f} ms")
    for a in angles:
        print(f"  {a:5.0f} deg: converged {np.mean(res[a]):.3f}")


if __name__ == "__main__":
    main()
