"""A small synthetic BOP dataset for the scorer tests (boxes as models, 64 x 48 images), and an
independent, direct implementation of the toolkit's VSD (pose_error.vsd, bop19 visibility, step
cost, full-image renders, the vispy renderer's empty render when the model box reaches z <= 0) to
check the scorer's windowed / skipped / cached / parallel path against."""

from __future__ import annotations

import json
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
import trimesh

from bop_oneviewall.render import render_mesh
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.metrics.symmetries import axis_angle_matrix

K = np.array([[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]])
W, H = 64, 48
EXTENTS = {1: (40.0, 30.0, 20.0), 2: (30.0, 20.0, 16.0)}
TAUS = np.arange(0.05, 0.51, 0.05)


def rot(deg: float, axis) -> np.ndarray:
    return axis_angle_matrix(math.radians(deg), axis)


def make_dataset(root: Path, gt: dict, targets: list, depth_noise_mm: float = 0.0, seed: int = 0) -> BopDataset:
    """gt: im_id -> [(obj_id, R, t mm, visib_fract)]; targets: [(im_id, obj_id, inst_count)] of scene 1.
    The test depth is the GT scene rendered (nearest surface) plus noise, with an occluder strip."""
    ds_root = root / "synth"
    scene = ds_root / "test" / "000001"
    (scene / "depth").mkdir(parents=True)
    (ds_root / "models_eval").mkdir()
    info = {}
    meshes = {}
    for obj_id, ext in EXTENTS.items():
        mesh = trimesh.creation.box(extents=ext)
        mesh.export(ds_root / "models_eval" / f"obj_{obj_id:06d}.ply", encoding="binary")
        meshes[obj_id] = (np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int64))
        info[str(obj_id)] = {"diameter": float(np.linalg.norm(ext))}
    info["2"]["symmetries_discrete"] = [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]
    (ds_root / "models_eval" / "models_info.json").write_text(json.dumps(info))
    (ds_root / "dataset_params.json").write_text(
        json.dumps({"obj_ids": [1, 2], "im_size": [W, H], "vsd_delta_mm": 15, "symmetric_obj_ids": [2]})
    )
    rng = np.random.default_rng(seed)
    cam, gts, gti = {}, {}, {}
    for im_id, insts in gt.items():
        cam[str(im_id)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0}
        gts[str(im_id)] = [
            {"obj_id": o, "cam_R_m2c": np.asarray(R).reshape(-1).tolist(), "cam_t_m2c": list(t)} for o, R, t, _ in insts
        ]
        gti[str(im_id)] = [{"visib_fract": v} for *_, v in insts]
        depth = np.zeros((H, W))
        for o, R, t, _ in insts:
            v, f = meshes[o]
            d = render_mesh(v, f, K, np.asarray(R, np.float32)[None], np.asarray(t, np.float32)[None], H, W).depth[0]
            d = d.numpy().astype(np.float64)
            depth = np.where((d > 0) & ((depth == 0) | (d < depth)), d, depth)
        depth = np.where(depth > 0, depth + rng.normal(0, depth_noise_mm, depth.shape) if depth_noise_mm else depth, 0)
        depth[:, 40:46] = np.where(depth[:, 40:46] > 0, depth[:, 40:46] - 60.0, 0)  # an occluder strip
        depth[5:9, :] = 0  # missing measurements
        iio.imwrite(scene / "depth" / f"{im_id:06d}.png", np.clip(np.round(depth), 0, 65535).astype(np.uint16))
    (scene / "scene_camera.json").write_text(json.dumps(cam))
    (scene / "scene_gt.json").write_text(json.dumps(gts))
    (scene / "scene_gt_info.json").write_text(json.dumps(gti))
    (ds_root / "test_targets_bop19.json").write_text(
        json.dumps([{"scene_id": 1, "im_id": i, "obj_id": o, "inst_count": n} for i, o, n in targets])
    )
    return BopDataset("synth", root)


def _dist(depth: np.ndarray) -> np.ndarray:
    """misc.depth_im_to_dist_im_fast: pixel x at u = x."""
    xs, ys = np.meshgrid(np.arange(W), np.arange(H))
    pre_x, pre_y = (xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]
    return np.sqrt(np.multiply(pre_x, depth) ** 2 + np.multiply(pre_y, depth) ** 2 + depth.astype(np.float64) ** 2)


def reference_vsd(dataset: BopDataset, obj_id: int, R_e, t_e, R_g, t_g, im_id: int) -> list[float]:
    """VSD for one pair straight from the toolkit's definitions (eval_calc_errors.py + pose_error.vsd)."""
    diameter = dataset.models_info[obj_id].diameter
    t_e, t_g = np.asarray(t_e, float), np.asarray(t_g, float)
    # misc.overlapping_sphere_projections
    if t_e[2] == 0 or t_g[2] == 0:
        return [1.0] * len(TAUS)
    if not np.linalg.norm(t_e[:2] / t_e[2] - t_g[:2] / t_g[2]) < 0.5 * diameter * (1 / t_e[2] + 1 / t_g[2]):
        return [1.0] * len(TAUS)
    model = dataset.model(obj_id, eval_models=True)
    lo, hi = model.vertices.min(0), model.vertices.max(0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def render(R, t):
        if (corners @ np.asarray(R)[2] + t[2]).min() <= 0:  # renderer_vispy: clip volume [near, far] is empty
            return np.zeros((H, W))
        near = min(1.0, 0.5 * (corners @ np.asarray(R)[2] + t[2]).min())
        # renderer_vispy on Mesa llvmpipe: vertices snapped to 1/256 pixel, the nearest face at the pixel
        # centre, depth through the 16-bit depth buffer between the model box's near and far planes
        z = (
            render_mesh(
                model.vertices.astype(np.float64),
                model.faces,
                K,
                np.asarray(R, np.float64)[None],
                np.asarray(t, np.float64)[None],
                H,
                W,
                pixel_offset=0.5,
                near=near,
                subpixel_bits=8,
                dtype=torch.float64,
            )
            .depth[0]
            .numpy()
        )
        r32 = np.asarray(R, np.float32).astype(np.float64)
        zc = np.einsum("j,cj->c", r32[2], corners) + np.float64(np.float32(t[2]))
        n, f = zc.min(), zc.max()
        with np.errstate(divide="ignore"):
            q = np.round(np.clip(f / (f - n) * (1 - n / z), 0, 1) * 65535)
        d = (q.astype(np.float32) / np.float32(65535)).astype(np.float64)
        return np.where((z > 0) & (q < 65535), (n * f / (n - f)) / (d + f / (n - f)), 0.0)

    d_test = _dist(dataset.scene(1).depth_mm(im_id))
    d_est, d_gt = _dist(render(R_e, t_e)), _dist(render(R_g, t_g))
    visib_gt = (((d_gt.astype(np.float32) - d_test.astype(np.float32)) <= 15) | (d_test == 0)) & (d_gt > 0)
    visib_est = (((d_est.astype(np.float32) - d_test.astype(np.float32)) <= 15) | (d_test == 0)) & (d_est > 0)
    visib_est |= visib_gt & (d_est > 0)
    inter, union = visib_gt & visib_est, visib_gt | visib_est
    if union.sum() == 0:
        return [1.0] * len(TAUS)
    dists = np.abs(d_gt[inter] - d_est[inter]) / diameter
    return [((dists >= tau).sum() + union.sum() - inter.sum()) / float(union.sum()) for tau in TAUS]
