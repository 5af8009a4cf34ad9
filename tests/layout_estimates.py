"""Perturbed pose estimates of a synthetic BOP set, for the differential tests against the official
toolkit (tests/data/make_layout_toolkit_scores.py writes them once to tests/data/; the tests read that
CSV, so they do not depend on regenerating it).

Per target and GT instance a handful of estimates at graded errors (small / medium / large rotation
and translation offsets, a symmetry-equivalent pose of the symmetric objects, a far-off one) with
scores that make the toolkit's top-``inst_count`` selection matter; per image two VSD edge cases (an
object half out of view, one brought closer); plus rows the toolkit ignores: an object of the
dataset absent from the targets and an obj_id not of the dataset (99). float64 numpy only, from one
seeded generator."""

from __future__ import annotations

import math

import numpy as np

from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.formats.submission import Estimate


def _rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    th = math.radians(deg)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def perturbed_estimates(ds: BopDataset, seed: int, foreign_obj_id: int = 99) -> list[Estimate]:
    rng = np.random.default_rng(seed)
    targets = ds.targets()
    target_objs = {t.obj_id for t in targets}
    absent = [o for o in ds.params.obj_ids if o not in target_objs]
    out = []
    images = sorted({(t.scene_id, t.im_id) for t in targets})
    for scene_id, im_id in images:
        t_img = round(float(rng.uniform(0.2, 0.9)), 3)
        objs = sorted({t.obj_id for t in targets if (t.scene_id, t.im_id) == (scene_id, im_id)})
        for g in ds.scene(scene_id).gt[im_id]:
            if g.obj_id not in objs:
                continue
            info = ds.models_info[g.obj_id]
            d = info.diameter
            levels = [(1.0, 0.01), (6.0, 0.04), (15.0, 0.12), (40.0, 0.3)]
            for deg, frac in levels:
                if rng.uniform() < 0.2:  # some are missing
                    continue
                R = _rot(rng.normal(size=3), deg * rng.uniform(0.3, 1.0)) @ g.R
                t = g.t + rng.normal(size=3) * frac * d / math.sqrt(3)
                out.append(Estimate(scene_id, im_id, g.obj_id, float(rng.uniform(0.1, 1.0)), R, t, t_img))
            if info.symmetries_continuous or info.symmetries_discrete:  # a symmetry-equivalent pose
                axis = np.asarray(info.symmetries_continuous[0]["axis"]) if info.symmetries_continuous else None
                S = (
                    _rot(axis, float(rng.uniform(0, 360)))
                    if axis is not None
                    else np.asarray(info.symmetries_discrete[0], np.float64).reshape(4, 4)[:3, :3]
                )
                R = g.R @ S @ _rot(rng.normal(size=3), 2.0)
                out.append(Estimate(scene_id, im_id, g.obj_id, float(rng.uniform(0.5, 1.0)), R, g.t + 1.0, t_img))
        # VSD edge cases, best-scored so that they are the ones scored: the first GT's pose moved so that
        # its centre projects onto the right image border (the object half out of view), the second's
        # brought to 0.6 of its distance (larger, in front of the others)
        K = ds.scene(scene_id).K(im_id)
        W = ds.params.im_size[0]
        g_in = [g for g in ds.scene(scene_id).gt[im_id] if g.obj_id in objs]
        if g_in:
            g = g_in[0]
            t = np.array([(W - K[0, 2]) / K[0, 0] * g.t[2], g.t[1], g.t[2]])
            out.append(Estimate(scene_id, im_id, g.obj_id, 2.0, g.R, t, t_img))
        if len(g_in) > 1:
            g = g_in[1]
            out.append(Estimate(scene_id, im_id, g.obj_id, 2.0, g.R, 0.6 * g.t, t_img))
        R0 = _rot([0, 0, 1], 30.0)
        if absent:
            out.append(Estimate(scene_id, im_id, absent[0], 0.9, R0, np.array([0.0, 0.0, 700.0]), t_img))
        out.append(Estimate(scene_id, im_id, foreign_obj_id, 0.95, R0, np.array([10.0, 0.0, 700.0]), t_img))
    return out
