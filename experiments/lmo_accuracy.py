"""Quick accuracy loop on LM-O scene 2 (DEV split) with the real LINEMOD single-view references.

For every BOP19 target (image, object) the highest-scoring detection of that object (sim-CNOS, or
the GT visible mask with --gt-masks) is run through OneViewAll; errors vs GT: ADD (ADD-S for the
symmetric objects 10, 11), rotation (deg), translation (mm); recall ADD(-S) < 0.1 d.
Writes a BOP CSV (--csv) for the official-style scorers.

    nice .venv/bin/python experiments/lmo_accuracy.py --images 20 --mode standard
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bop_oneviewall.config import PipelineConfig  # noqa: E402
from bop_oneviewall.pipeline import OneViewAll  # noqa: E402
from bop_oneviewall.reference import Reference  # noqa: E402
from bop_toolkit_adapter.errors import BopInputError  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.formats.detections import detections_by_image, load_detections  # noqa: E402
from bop_toolkit_adapter.metrics.errors import add, adi, re  # noqa: E402
from bop_toolkit_adapter.references.provider import load_single_frame  # noqa: E402

#: ../shared/data next to the repository (override with $BOP_ONEVIEWALL_SHARED, the folder holding data/)
SHARED = Path(os.environ.get("BOP_ONEVIEWALL_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data"


def load_reference(obj_id: int, **kw) -> Reference:
    """The real LINEMOD single-frame reference of ``obj_id`` (the adapter's folder reader)."""
    frame = load_single_frame(SHARED / "references" / "linemod_real" / f"obj_{obj_id:06d}", obj_id=obj_id)
    return frame.to_reference(**kw)


def add_err(R_e, t_e, R_g, t_g, pts, sym) -> float:
    """ADD (mm), or ADD-S (ADI) for a symmetric object: the bundled BOP scorers' definitions."""
    return float((adi if sym else add)(R_e, t_e, R_g, t_g, pts)[0])


def rot_err(R_e, R_g) -> float:
    """Rotation error (deg), the bundled BOP scorers' ``re``."""
    return float(re(R_e, R_g)[0])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=20, help="first N images of the split (every k-th)")
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--mode", default="standard")
    ap.add_argument("--prune", default=None, choices=[None, "on", "off"])
    ap.add_argument("--gt-masks", action="store_true")
    ap.add_argument("--objects", default=None, help="comma list")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--set", action="append", default=[], help="config override key=value")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--diag", action="store_true", help="oracle best-of-N and scores at GT")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    over = {}
    for kv in args.set:
        k, v = kv.split("=")
        over[k] = type(getattr(PipelineConfig(), k))(v) if getattr(PipelineConfig(), k) is not None else v
    cfg = PipelineConfig(
        mode=args.mode, device="cpu", upright_pruning=None if args.prune is None else args.prune == "on", **over
    )
    method = OneViewAll(cfg)
    ds = BopDataset("lmo", SHARED / "bop")
    scene = ds.scene(2)
    targets = ds.targets()
    im_ids = sorted({t.im_id for t in targets})[:: args.stride][: args.images]
    objs = None if args.objects is None else {int(o) for o in args.objects.split(",")}
    dets = detections_by_image(load_detections(SHARED / "bop" / "detections" / "sim-cnos_lmo-test.json"))
    refs = {}
    models = {}
    rows, csv_rows = [], []
    for im in im_ids:
        rgb, depth, K = scene.rgb(im), scene.depth_mm(im), scene.K(im)
        gts = scene.gt[im]
        for tg in [t for t in targets if t.im_id == im]:
            if objs and tg.obj_id not in objs:
                continue
            o = tg.obj_id
            gt = [g for g in gts if g.obj_id == o][0]
            if args.gt_masks:
                mask = scene.mask_visib(im, gt.gt_id) > 0
            else:
                cand = [d for d in dets.get((2, im), []) if d.obj_id == o]
                if not cand:
                    rows.append(dict(im=im, obj=o, miss=True))
                    continue
                d = max(cand, key=lambda d: d.score)
                mask, _score = d.mask, d.score
            if o not in refs:
                refs[o] = load_reference(o)
                models[o] = ds.model(o).vertices
                models[o] = models[o][
                    np.random.default_rng(0).choice(len(models[o]), min(2000, len(models[o])), replace=False)
                ]
            try:
                est = method.estimate(refs[o], rgb, depth, K, mask, keep_all=args.diag)
            except BopInputError as e:
                rows.append(dict(im=im, obj=o, miss=True, why=str(e)))
                continue
            diam = ds.models_info[o].diameter
            sym = o in (10, 11)
            e_add = add_err(est.R, est.t, gt.R, gt.t, models[o], sym)
            r = dict(
                im=im,
                obj=o,
                add=e_add,
                ok=e_add < 0.1 * diam,
                re=rot_err(est.R, gt.R),
                te=float(np.linalg.norm(est.t - gt.t)),
                time=est.time,
                score=est.score,
            )
            if args.diag:
                errs = [add_err(Ra, ta, gt.R, gt.t, models[o], sym) for Ra, ta in zip(est.R_all, est.t_all)]
                r["oracle_ok"] = min(errs) < 0.1 * diam
                ctx = method.context(refs[o], rgb, depth, K, mask)
                Rg = torch.as_tensor(gt.R, dtype=torch.float32)[None]
                tg_ = torch.as_tensor(gt.t, dtype=torch.float32)[None]
                Rr, tr = method.refiner.refine(ctx, Rg, tg_)
                r["gt_score"] = float(method.scorer.score(ctx, Rg, tg_)[0])
                r["gtref_score"] = float(method.scorer.score(ctx, Rr, tr)[0])
                r["gtref_ok"] = (
                    add_err(Rr[0].double().numpy(), tr[0].double().numpy(), gt.R, gt.t, models[o], sym) < 0.1 * diam
                )
            rows.append(r)
            csv_rows.append((2, im, o, est.score, est.R, est.t, est.time))
            if args.verbose:
                extra = ""
                if args.diag:
                    extra = f" | oracle {'ok' if r['oracle_ok'] else '--'} score {est.score:.3f} gt {r['gt_score']:.3f} gtref {r['gtref_score']:.3f} ({'ok' if r['gtref_ok'] else '--'})"
                print(
                    f"im {im:4d} obj {o:2d} add {e_add:7.1f} ({'ok' if r['ok'] else '--'}) re {r['re']:6.1f} te {r['te']:6.1f} t {est.time:.2f}s"
                    + extra,
                    flush=True,
                )
    done = [r for r in rows if not r.get("miss")]
    print(f"config: {cfg}")
    print(
        f"targets {len(rows)} run {len(done)}; ADD(-S)<0.1d recall (of run) {np.mean([r['ok'] for r in done]):.3f}; "
        f"of all targets {sum(r['ok'] for r in done) / max(len(rows), 1):.3f}"
    )
    print(
        f"median re {np.median([r['re'] for r in done]):.1f} deg, median te {np.median([r['te'] for r in done]):.1f} mm, "
        f"mean time {np.mean([r['time'] for r in done]):.3f} s"
    )
    if args.diag:
        print(
            f"oracle best-of-N recall {np.mean([r['oracle_ok'] for r in done]):.3f}; GT refined stays ok {np.mean([r['gtref_ok'] for r in done]):.3f}; "
            f"chosen score >= GT-refined score in {np.mean([r['score'] >= r['gtref_score'] - 1e-6 for r in done]):.3f}"
        )
    for o in sorted({r["obj"] for r in done}):
        rr = [r for r in done if r["obj"] == o]
        print(
            f"  obj {o:2d}: n {len(rr):3d} recall {np.mean([r['ok'] for r in rr]):.2f} med re {np.median([r['re'] for r in rr]):6.1f} med te {np.median([r['te'] for r in rr]):6.1f}"
        )
    if args.csv:
        per_image = {}
        for _, im, _, _, _, _, tm in csv_rows:  # BOP: one time per image (sum of its estimates)
            per_image[im] = per_image.get(im, 0.0) + tm
        with open(args.csv, "w") as f:
            f.write("scene_id,im_id,obj_id,score,R,t,time\n")
            for s, im, o, sc, R, t, _ in csv_rows:
                tm = per_image[im]
                f.write(
                    f"{s},{im},{o},{sc},{' '.join(f'{v:.8f}' for v in R.reshape(-1))},{' '.join(f'{v:.4f}' for v in t)},{tm}\n"
                )


if __name__ == "__main__":
    main()
