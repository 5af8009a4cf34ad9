"""Rendering of one scene: the objects (one batched :func:`bop_oneviewall.render.render_mesh` call
per object for all cameras), the analytic support plane, flat Lambertian shading, masks, visible
masks and the GT info entries; the sensor noise is :mod:`.sensor`'s."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bop_oneviewall.render import render_mesh

from .constants import PLANE_HALF_SIZE_MM
from .sensor import kinect_depth, noisy_rgb


def _plane_render(R_w2c, t_w2c, K, H, W, offset=0.5):
    """Analytic support plane (world z = 0, |x|, |y| <= PLANE_HALF_SIZE_MM): (H,W) z mm (0 = none)
    and (H,W,3) albedo in [0, 1] (a low-contrast 40 mm checker with a soft stripe)."""
    n_c = R_w2c[:, 2]
    d = float(n_c @ t_w2c)
    xs, ys = np.meshgrid(np.arange(W) + offset, np.arange(H) + offset)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # (H,W,3), z = 1
    denom = rays @ n_c
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.abs(denom) > 1e-12, d / denom, 0.0)
    z = np.where(z > 0, z, 0.0)
    Pw = (rays * z[..., None] - t_w2c) @ R_w2c  # R^T (P_c - t)
    inside = (np.abs(Pw[..., 0]) <= PLANE_HALF_SIZE_MM) & (np.abs(Pw[..., 1]) <= PLANE_HALF_SIZE_MM) & (z > 0)
    z = np.where(inside, z, 0.0)
    check = ((np.floor(Pw[..., 0] / 40.0) + np.floor(Pw[..., 1] / 40.0)) % 2).astype(np.float64)
    stripe = 0.5 + 0.5 * np.sin(Pw[..., 0] / 23.0 + 0.4 * np.sin(Pw[..., 1] / 57.0))
    g = 0.5 + 0.06 * check + 0.04 * stripe
    albedo = np.stack([g * 1.05, g, g * 0.88], -1)
    return z, np.clip(albedo, 0, 1) * inside[..., None]


@dataclass
class _ImageGT:
    rgb: np.ndarray  # (H,W,3) uint8
    depth: np.ndarray  # (H,W) uint16 mm
    masks: list  # per instance (H,W) bool
    masks_visib: list
    info: list  # scene_gt_info entries
    gts: list  # scene_gt entries
    cam: dict  # scene_camera entry


def _render_objects(placements, Rw, tw, K, W, H):
    """Per object, for all B cameras at once: model-to-camera poses, depth (B,H,W) mm, albedo
    (B,H,W,3), camera-frame face normal of the visible face (B,H,W,3) and mask (B,H,W)."""
    B = len(Rw)
    depths, albedos, normals, masks = [], [], [], []
    poses = []
    for p in placements:
        R = Rw @ p.R_m2w  # (B,3,3) model-to-camera
        t = np.einsum("bij,j->bi", Rw, p.t_m2w) + tw
        poses.append((R, t))
        out = render_mesh(
            torch.as_tensor(p.obj.vertices),
            torch.as_tensor(p.obj.faces),
            torch.as_tensor(K),
            torch.as_tensor(R),
            torch.as_tensor(t),
            H,
            W,
            vertex_colors=torch.as_tensor(p.obj.colors),
            pixel_offset=0.5,
            device="cpu",
            dtype=torch.float64,
            return_face_id=True,
        )
        depth = out.depth.numpy()
        fid = out.face_id.numpy()
        # flat shading: the visible face's normal in the camera frame
        tri = p.obj.vertices[p.obj.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.linalg.norm(fn, axis=1, keepdims=True) + 1e-12
        n_cam = np.einsum("bij,fj->bfi", R, fn)  # (B,F,3)
        nb = np.zeros((B, H, W, 3))
        valid = fid >= 0
        bidx = np.nonzero(valid)[0]
        nb[valid] = n_cam[bidx, fid[valid]]
        depths.append(depth)
        albedos.append(out.rgb.numpy())
        normals.append(nb)
        masks.append(depth > 0)
    return poses, depths, albedos, normals, masks


def _render_scene(placements, cams, K, W, H, rng_seed, light_w=(0.35, -0.45, 0.82)):
    """Render all images of one scene; one render_mesh call per object for all cameras."""
    B = len(cams)
    Rw = np.stack([c[0] for c in cams])
    tw = np.stack([c[1] for c in cams])
    poses, depths, albedos, normals, masks = _render_objects(placements, Rw, tw, K, W, H)
    images = []
    light_w = np.asarray(light_w, float) / np.linalg.norm(light_w)
    n_obj = len(placements)
    for b in range(B):
        Rb, tb = cams[b]
        zp, albp = _plane_render(Rb, tb, K, H, W)
        zo = np.stack([d[b] for d in depths])  # (n_obj,H,W)
        zo_inf = np.where(zo > 0, zo, np.inf)
        front = np.argmin(zo_inf, 0)
        any_obj = np.isfinite(zo_inf).any(0)
        label = np.where(any_obj, front, np.where(zp > 0, n_obj, -1))  # object index, n_obj = plane, -1 = none
        z = np.where(any_obj, np.take_along_axis(zo, front[None], 0)[0], zp)
        # albedo and normal of the front surface
        alb = np.where((label == n_obj)[..., None], albp, 0.0)
        nrm = np.zeros((H, W, 3))
        nrm[label == n_obj] = Rb[:, 2]
        for i in range(n_obj):
            sel = label == i
            alb[sel] = albedos[i][b][sel]
            nrm[sel] = normals[i][b][sel]
        # face the camera (two-sided), Lambert with a world light + ambient
        xs, ys = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        view = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
        flip = (nrm * view).sum(-1) > 0
        nrm[flip] *= -1
        lc = Rb @ light_w
        shade = 0.4 + 0.6 * np.clip(nrm @ lc, 0.0, 1.0)
        rng = np.random.default_rng(rng_seed + [b])
        rgb = alb * shade[..., None] * 255.0
        rgb[label < 0] = 28.0
        rgb = noisy_rgb(rgb, rng)
        depth_u16 = kinect_depth(z, (label >= 0) & (label < n_obj), rng)
        masks_b, visib_b, info, gts = [], [], [], []
        for i, p in enumerate(placements):
            m = masks[i][b]
            mv = m & (label == i)
            masks_b.append(m)
            visib_b.append(mv)
            n_all = int(m.sum())
            n_vis = int(mv.sum())
            info.append(
                {
                    "bbox_obj": _calc_bbox(m),
                    "bbox_visib": _calc_bbox(mv),
                    "px_count_all": n_all,
                    "px_count_valid": int((m & (depth_u16 > 0)).sum()),
                    "px_count_visib": n_vis,
                    "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
                }
            )
            R, t = poses[i][0][b], poses[i][1][b]
            gts.append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": p.obj.obj_id})
        cam = {
            "cam_K": K.reshape(-1).tolist(),
            "depth_scale": 1.0,
            "cam_R_w2c": Rb.reshape(-1).tolist(),
            "cam_t_w2c": tb.tolist(),
        }
        images.append(_ImageGT(rgb, depth_u16, masks_b, visib_b, info, gts, cam))
    return images


def _calc_bbox(mask):
    """[x, y, x_max - x_min, y_max - y_min] (the toolkit's calc_2d_bbox), [-1]*4 when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]
