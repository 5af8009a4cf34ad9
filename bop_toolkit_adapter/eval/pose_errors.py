"""Raw errors of the pairs (scripts/eval_calc_errors.py of the toolkit), per object, batched:
MSSD (mm), MSPD (px, before the 640 / width factor), ADD(-S) = the toolkit's ``ad`` (ADI for the
dataset's symmetric objects, else ADD), ADD and ADI (mm); VSD (per tau) from :mod:`.vsd_stage`.
MSSD / ADD / ADI are +inf when ||te - tg|| >= diameter (the toolkit's ``spheres_overlap``); VSD is 1
when the projected bounding spheres do not overlap (``overlapping_sphere_projections``) or when the
toolkit's renderer draws nothing of the estimate (:func:`~..metrics.vsd.renders_empty`)."""

from __future__ import annotations

import math
import time
from collections import defaultdict
from typing import Sequence

import numpy as np
import torch

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..metrics import errors as perr
from ..metrics.symmetries import symmetry_transformations
from ..metrics.vsd import aabb_corners, renders_empty
from .constants import AD_THRESHOLD, MAX_SYM_DISC_STEP, VSD_TAUS
from .selection import Pairs
from .vsd_stage import vsd_errors


def _object_errors(dataset: BopDataset, pairs: Pairs, obj_id: int, sel: np.ndarray, errors, dev, err, timings):
    """Fill ``err[name][sel]`` for the non-VSD errors of the pairs ``sel`` (all of object ``obj_id``)."""
    t0 = time.perf_counter()
    info = dataset.models_info.get(int(obj_id))
    if info is None:
        raise BopInputError(f"object {obj_id} has no entry", dataset.models_dir(True) / "models_info.json")
    pts = torch.as_tensor(dataset.model(int(obj_id), eval_models=True).vertices, dtype=torch.float64, device=dev)
    Re, te, Rg, tg = (torch.as_tensor(a[sel], device=dev) for a in (pairs.R_e, pairs.t_e, pairs.R_g, pairs.t_g))
    ov = perr.spheres_overlap(te, tg, info.diameter).nonzero().squeeze(1)
    timings["loading"] += time.perf_counter() - t0
    cap = AD_THRESHOLD * info.diameter  # ADI only matters below the 0.1d threshold (and the AUC range)

    def with_inf(fn, name):
        t1 = time.perf_counter()
        v = torch.full((len(sel),), math.inf, dtype=torch.float64, device=dev)
        if ov.numel():
            v[ov] = fn(Re[ov], te[ov], Rg[ov], tg[ov])
        err[name][sel] = v.cpu().numpy()
        timings[name] += time.perf_counter() - t1

    symmetric = int(obj_id) in dataset.params.symmetric_obj_ids
    if "mssd" in errors or "mspd" in errors:
        sR, st = symmetry_transformations(info, MAX_SYM_DISC_STEP)
    if "mssd" in errors:
        with_inf(lambda a, b, c, d: perr.mssd(a, b, c, d, pts, sR, st), "mssd")
    if "mspd" in errors:
        t1 = time.perf_counter()
        Kp = torch.as_tensor(
            np.stack([dataset.scene(s).K(i) for s, i in zip(pairs.scene[sel], pairs.im[sel])]), device=dev
        )
        err["mspd"][sel] = perr.mspd(Re, te, Rg, tg, Kp, pts, sR, st).cpu().numpy()
        timings["mspd"] += time.perf_counter() - t1
    if "ad" in errors:
        # exact below the AUC range: most ADD(-S) errors are, so no approximate pre-test
        with_inf(
            (lambda a, b, c, d: perr.adi(a, b, c, d, pts))
            if symmetric
            else (lambda a, b, c, d: perr.add(a, b, c, d, pts)),
            "ad",
        )
    if "add" in errors:
        with_inf(lambda a, b, c, d: perr.add(a, b, c, d, pts), "add")
    if "adi" in errors:
        with_inf(lambda a, b, c, d: perr.adi(a, b, c, d, pts, max_error_mm=cap), "adi")


def vsd_candidates(dataset: BopDataset, pairs: Pairs) -> np.ndarray:
    """(P,) bool: pairs whose VSD needs rendering; the others are 1 for every tau (the projected
    bounding spheres do not overlap, or the toolkit's renderer draws nothing of the estimate)."""
    if len(pairs) == 0:
        return np.zeros(0, bool)
    radius = np.array([0.5 * dataset.models_info[int(o)].diameter for o in pairs.obj])
    ov = perr.sphere_projections_overlap(pairs.t_e, pairs.t_g, radius).numpy()
    for obj_id in np.unique(pairs.obj):
        so = np.nonzero(pairs.obj == obj_id)[0]
        corners = aabb_corners(dataset.model(int(obj_id), eval_models=True).vertices)
        ov[so] &= ~renders_empty(corners, pairs.R_e[so], pairs.t_e[so])
    return ov


def compute_errors(
    dataset: BopDataset,
    pairs: Pairs,
    errors: Sequence[str],
    device=None,
    progress: bool = False,
    timings: dict | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Raw errors of every pair: {name: (P,) or (P, n_tau) for "vsd"} and per-stage seconds.

    Each pair's errors depend on that pair alone (renders and windows are per pair), so any split of
    the pairs by image gives the same values (:mod:`.parallel`)."""
    dev = torch.device(device) if device is not None else torch.device("cpu")
    timings = timings if timings is not None else defaultdict(float)
    P = len(pairs)
    err = {name: np.full(P, np.inf) for name in errors if name != "vsd"}
    for obj_id in np.unique(pairs.obj) if P else []:
        _object_errors(dataset, pairs, int(obj_id), np.nonzero(pairs.obj == obj_id)[0], errors, dev, err, timings)
    if "vsd" in errors:
        v = np.ones((P, len(VSD_TAUS)))
        sel = np.nonzero(vsd_candidates(dataset, pairs))[0]
        v[sel] = vsd_errors(dataset, pairs, sel, dev, timings, progress)
        err["vsd"] = v
    return err, timings
