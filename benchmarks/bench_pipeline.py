"""Per-detection latency of OneViewAll for the three modes, split into projection / refinement / scoring.

    python benchmarks/bench_pipeline.py [--n-detections 8] [--threads 2] [--modes lightweight,standard,full]
                                        [--data lmo|mini] [--device cpu] [--out results/bench_pipeline.md]

Data: the LM-O dev split in ../shared (simulated CNOS detections, real LINEMOD references) when present,
else the generated mini-split (references from its train split). The detections are the top-scored
detection of each BOP19 target object of the first images, in order, until ``--n-detections``.
One warm-up estimate per mode is not counted. Times are wall-clock seconds from
``PoseEstimate.timings`` (projection = hypothesis generation + context building; refinement;
scoring) and the total wall time of ``OneViewAll.estimate``. Writes a Markdown table (and a JSON
next to it) with the machine, torch version, thread count and the command.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import shlex
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bop_oneviewall.config import PipelineConfig  # noqa: E402
from bop_oneviewall.io import atomic_write_json, atomic_write_text  # noqa: E402
from bop_oneviewall.pipeline import OneViewAll  # noqa: E402
from bop_oneviewall.runtime import tune_malloc  # noqa: E402
from bop_toolkit_adapter.formats.dataset import BopDataset  # noqa: E402
from bop_toolkit_adapter.formats.detections import load_detections  # noqa: E402
from bop_toolkit_adapter.references.provider import ReferenceProvider  # noqa: E402
from bop_toolkit_adapter.run import select_detections  # noqa: E402

SHARED = Path(os.environ.get("BOP_ONEVIEWALL_SHARED", REPO.parent / "shared")).resolve()


def dataset_inputs(data: str, detections=None):
    """(dataset, detections, reference provider, description) of the benchmarks: LM-O dev
    (``data`` "lmo": ../shared, the simulated CNOS detections or the file ``detections``, the real
    LINEMOD references) or the generated mini-split (its detections, references from its train split)."""
    if data == "lmo":
        bop = SHARED / "data" / "bop"
        ds = BopDataset("lmo", bop)
        det_path = Path(detections or bop / "detections" / "sim-cnos_lmo-test.json")
        dets = load_detections(det_path)
        refs = ReferenceProvider(str(SHARED / "data" / "references" / "linemod_real"), ds)
        what = "simulated CNOS detections" if detections is None else f"detections {det_path.name}"
        return ds, dets, refs, f"LM-O dev (../shared), {what}, real LINEMOD references"
    from bop_toolkit_adapter.sim.mini import make_mini

    m = make_mini(Path(tempfile.mkdtemp(prefix="bench_mini_")), seed=0)
    ds = BopDataset("mini", m.bop_path)
    desc = "generated mini-split (seed 0), its simulated detections, references from its train split"
    return ds, load_detections(m.detections), ReferenceProvider("auto", ds), desc


def load_inputs(data: str, n: int):
    """[(reference, rgb, depth_mm, K, mask, bbox, label)] for n detections, and a description."""
    ds, dets, refs, desc = dataset_inputs(data)
    targets = defaultdict(dict)
    for tg in ds.targets():
        targets[(tg.scene_id, tg.im_id)][tg.obj_id] = 1
    by_image = defaultdict(list)
    for d in dets:
        by_image[(d.scene_id, d.im_id)].append(d)
    items = []
    for key in sorted(targets):
        sel, _ = select_detections(by_image.get(key, []), targets[key])
        if not sel:
            continue
        scene = ds.scene(key[0])
        rgb, depth, K = scene.rgb(key[1]), scene.depth_mm(key[1]), scene.K(key[1])
        for d in sel:
            ref = refs.get(d.obj_id)
            if ref is None or d.mask is None or not (d.mask & (depth > 0)).any():
                continue
            items.append((ref, rgb, depth, K, d.mask, tuple(d.bbox), f"{key[0]}/{key[1]}/obj{d.obj_id}"))
            if len(items) >= n:
                return items, desc
    return items, desc


def bench(items, modes, device=None, log=print):
    rows = {}
    for mode in modes:
        base, _, opt = mode.partition("+")  # "standard+pruned": the mode with upright pruning forced on
        extra = {"upright_pruning": True} if opt == "pruned" else {}
        est = OneViewAll(PipelineConfig(mode=base, device=device, **extra))
        torch.manual_seed(0)
        est.estimate(*items[0][:5], bbox=items[0][5])  # warm-up
        t = defaultdict(list)
        nh = 0
        for ref, rgb, depth, K, mask, bbox, _label in items:
            torch.manual_seed(0)
            t0 = time.perf_counter()
            e = est.estimate(ref, rgb, depth, K, mask, bbox=bbox)
            t["total"].append(time.perf_counter() - t0)
            for k in ("projection", "refinement", "scoring"):
                t[k].append(float(e.timings.get(k, float("nan"))))
            nh = int(e.n_hypotheses)
        rows[mode] = {
            "n_hypotheses": nh,
            "n_detections": len(items),
            **{f"median_{k}_ms": 1000 * float(np.median(v)) for k, v in t.items()},
            "p90_total_ms": 1000 * float(np.percentile(t["total"], 90)),
            "config": dataclasses.asdict(est.config),
        }  # every constant of the method
        r = rows[mode]
        log(
            f"{mode}: N={nh} median {r['median_total_ms']:.0f} ms (projection {r['median_projection_ms']:.0f}, "
            f"refinement {r['median_refinement_ms']:.0f}, scoring {r['median_scoring_ms']:.0f}) over {len(items)}"
        )
    return rows


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}; {os.cpu_count()} logical CPUs; torch {torch.__version__}, {torch.get_num_threads()} threads"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n-detections", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--modes",
        default="lightweight,standard+pruned,standard,full",
        help="comma-separated modes; MODE+pruned forces upright pruning on",
    )
    p.add_argument("--data", choices=["lmo", "mini"], default=None, help="default: lmo when ../shared is present")
    p.add_argument("--device", default=None)
    p.add_argument("--out", type=Path, default=REPO / "results" / "bench_pipeline.md")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    tune_malloc()  # as the commands do (bop_oneviewall/runtime.py): the allocator keeps freed memory
    data = args.data or ("lmo" if (SHARED / "data" / "bop" / "lmo").is_dir() else "mini")
    items, desc = load_inputs(data, args.n_detections)
    if not items:
        print("error: no usable detections", file=sys.stderr)
        return 2
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    rows = bench(items, modes, args.device)
    command = "python benchmarks/bench_pipeline.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    dev = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    lines = [
        "# OneViewAll latency per detection",
        "",
        f"Data: {desc}; {len(items)} detections ({', '.join(i[6] for i in items)}).",
        "",
        f"Machine: {machine()}; device {dev}.",
        "",
        f"Command: `{command}`",
        "",
        "Median wall-clock time per detection (ms); one warm-up estimate per mode not counted; "
        "projection = hypotheses + context (crop, splat inputs), refinement = ICP iterations over all "
        "hypotheses, scoring = geometric score + selection.",
        "",
        "| mode | hypotheses | total | projection | refinement | scoring | p90 total |",
        "|---|---|---|---|---|---|---|",
    ]
    for mode, r in rows.items():
        lines.append(
            f"| {mode} | {r['n_hypotheses']} | {r['median_total_ms']:.0f} | {r['median_projection_ms']:.0f} | "
            f"{r['median_refinement_ms']:.0f} | {r['median_scoring_ms']:.0f} | {r['p90_total_ms']:.0f} |"
        )
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    atomic_write_json(
        args.out.with_suffix(".json"),
        {
            "data": desc,
            "machine": machine(),
            "device": dev,
            "command": command,
            "detections": [i[6] for i in items],
            "modes": rows,
        },
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
