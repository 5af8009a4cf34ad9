"""Bit-for-bit regression of the method core: run OneViewAll on a few detections of the mini split
(generated) and of LM-O (../shared, when present) in lightweight and standard modes, and save
every returned array (best R, t, score and all refined hypotheses with their scores, plus one
tracking call) to an .npz; ``--compare`` checks a new run against a saved one with exact equality.

Usage (CPU, a few minutes)::

    python benchmarks/core_regress.py --save /tmp/wt10-before.npz
    python benchmarks/core_regress.py --compare /tmp/wt10-before.npz

This is a refactoring tool (it compares two versions of the code on one machine), not a test of
accuracy. The adapter is used only to read the inputs.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.networks import RefineNet, ScoreNet
from bop_oneviewall.pipeline import OneViewAll
from bop_oneviewall.weights import save_checkpoint, small_folder_name
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.formats.detections import load_detections
from bop_toolkit_adapter.references.provider import ReferenceProvider
from bop_toolkit_adapter.sim.mini import make_mini

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
MODES = ("lightweight", "standard")


def _cases(dataset: BopDataset, det_path: Path, references: str, n_dets: int):
    """The first n_dets detections (top score per object and image) of the first target images."""
    targets = defaultdict(set)
    for tg in dataset.targets():
        targets[(tg.scene_id, tg.im_id)].add(tg.obj_id)
    dets = sorted(load_detections(det_path), key=lambda d: (d.scene_id, d.im_id, d.obj_id, -d.score))
    keys = sorted(targets)
    refs = ReferenceProvider(references, dataset, exclude_images=keys, device="cpu")
    seen, out = set(), []
    for d in dets:
        k = (d.scene_id, d.im_id, d.obj_id)
        if k in seen or d.obj_id not in targets.get((d.scene_id, d.im_id), ()):
            continue
        seen.add(k)
        ref = refs.get(d.obj_id)
        if ref is None or d.mask is None:
            continue
        out.append((k, d, ref))
        if len(out) >= n_dets:
            break
    return out


def _small_weights(folder: Path) -> str:
    """Seeded small-width (0.125) refiner and scorer weights, for the learned path."""
    torch.manual_seed(3)
    save_checkpoint(folder / small_folder_name("refine", 0.125) / "model_best.pth", RefineNet(0.125), "refine")
    save_checkpoint(folder / small_folder_name("score", 0.125) / "model_best.pth", ScoreNet(0.125), "score")
    return str(folder)


def _render_cases() -> dict[str, np.ndarray]:
    """render_mesh on a small coloured mesh through every path of the rasteriser: batched and single
    poses, per-pose windows, near-plane clipping, textures, float64, chunking of poses and pairs."""
    import trimesh

    from bop_oneviewall.render import render_mesh

    sph = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    box = trimesh.creation.box(extents=(60.0, 30.0, 90.0))
    box.apply_translation((30.0, 10.0, -10.0))
    m = trimesh.util.concatenate([sph, box])
    V, F = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    g = np.random.default_rng(0)
    col = g.random((len(V), 3))
    uv = g.random((len(V), 2))
    tex = g.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    K = np.array([[300.0, 0.0, 80.0], [0.0, 310.0, 60.0], [0.0, 0.0, 1.0]])
    R = np.stack([cv for cv in (np.eye(3), _rot(0.3, -0.2, 0.5), _rot(-1.0, 0.4, 2.0))])
    t = np.array([[0.0, 0.0, 400.0], [20.0, -10.0, 300.0], [-5.0, 5.0, 35.0]])  # the last crosses z = near
    bbox = np.array([[10, 5, 150, 110], [0, 0, 160, 120], [40, 30, 100, 90]])
    out = {}
    cases = {
        "batch": dict(vertex_colors=col.astype(np.float32)),
        "bbox_faces": dict(vertex_colors=col.astype(np.float32), bbox=bbox, return_face_id=True, near=5.0),
        "texture": dict(uv=uv.astype(np.float32), texture=tex, pixel_offset=0.0),
        "chunked": dict(vertex_colors=col.astype(np.float32), max_pairs=4096, max_faces_per_chunk=3000),
    }
    for name, kw in cases.items():
        r = render_mesh(V.astype(np.float32), F, K, R, t, 120, 160, **kw)
        out[f"render/{name}/depth"] = r.depth.numpy()
        out[f"render/{name}/rgb"] = r.rgb.numpy()
        if r.face_id is not None:
            out[f"render/{name}/face_id"] = r.face_id.numpy()
    for b in range(3):  # single poses (their own code path), float64, with and without a window
        r = render_mesh(V, F, K, R[b], t[b], 120, 160, vertex_colors=col, bbox=bbox[b] if b else None, near=5.0)
        out[f"render/single{b}/depth"], out[f"render/single{b}/rgb"] = r.depth.numpy(), r.rgb.numpy()
    return out


def _rot(a: float, b: float, c: float) -> np.ndarray:
    from bop_oneviewall.geometry import so3_exp

    return so3_exp(torch.tensor([a, b, c], dtype=torch.float64)).numpy()


def collect(n_mini: int = 3, n_lmo: int = 3) -> dict[str, np.ndarray]:
    torch.set_num_threads(1)
    arrays: dict[str, np.ndarray] = _render_cases()
    weights = _small_weights(Path("/tmp/wt10-regress-weights"))
    configs = {mode: PipelineConfig(mode=mode, device="cpu") for mode in MODES}
    configs["learned"] = PipelineConfig(
        mode="lightweight", refiner="learned", scorer="learned", weights_dir=weights, device="cpu", iterations=2
    )
    mini = make_mini(Path("/tmp/wt10-regress-mini"), seed=0)
    sets = [("mini", BopDataset("mini", mini.bop_path), mini.detections, "auto", n_mini)]
    lmo_dets = SHARED / "data" / "bop" / "detections" / "sim-cnos_lmo-test.json"
    if lmo_dets.is_file():
        sets.append(
            (
                "lmo",
                BopDataset("lmo", SHARED / "data" / "bop"),
                lmo_dets,
                str(SHARED / "data" / "references" / "linemod_real"),
                n_lmo,
            )
        )
    else:
        print("../shared absent: mini split only", file=sys.stderr)
    for name, ds, det_path, refs, n in sets:
        for (scene_id, im_id, obj_id), det, ref in _cases(ds, det_path, refs, n):
            scene = ds.scene(scene_id)
            rgb, depth, K = scene.rgb(im_id), scene.depth_mm(im_id), scene.K(im_id)
            mask = np.asarray(det.mask).astype(bool)
            bbox = tuple(det.bbox) if det.bbox is not None else None
            for mode, cfg in configs.items():
                m = OneViewAll(cfg)
                est = m.estimate(ref, rgb, depth, K, mask, bbox=bbox, keep_all=True)
                key = f"{name}/{scene_id}/{im_id}/{obj_id}/{mode}"
                for f in ("R", "t", "R_all", "t_all", "scores_all"):
                    arrays[f"{key}/{f}"] = np.asarray(getattr(est, f))
                arrays[f"{key}/score"] = np.asarray(est.score)
                if mode == "standard":
                    tr = m.track(ref, rgb, depth, K, est.R, est.t + np.array([3.0, -2.0, 4.0]))
                    arrays[f"{key}/track_R"], arrays[f"{key}/track_t"] = tr.R, tr.t
                    arrays[f"{key}/track_score"] = np.asarray(tr.score)
                print(key, f"score {est.score:.6f}", file=sys.stderr)
    return arrays


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", type=Path)
    g.add_argument("--compare", type=Path)
    args = p.parse_args(argv)
    arrays = collect()
    if args.save:
        np.savez(args.save, **arrays)
        print(f"saved {len(arrays)} arrays to {args.save}")
        return 0
    ref = dict(np.load(args.compare))
    bad = sorted(set(ref) ^ set(arrays))
    bad += [
        k
        for k in sorted(set(ref) & set(arrays))
        if ref[k].shape != arrays[k].shape or not np.array_equal(ref[k], arrays[k])
    ]
    for k in bad:
        print("DIFFERS:", k)
    print(f"{len(arrays)} arrays compared, {len(bad)} differ")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
