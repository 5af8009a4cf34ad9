"""``make_mini``: generate the whole mini-split (objects, scenes, renders, detections, files) and
publish it atomically (written under a temporary name, renamed when complete)."""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ...errors import BopInputError
from ...formats.detections import write_detections
from .constants import (
    DATASET_NAME,
    DETECTIONS_NAME,
    GENERATOR_VERSION,
    HARD_DETECTIONS_NAME,
    IM_HEIGHT,
    IM_WIDTH,
    MINI_K,
    N_TEST_IMAGES,
    N_TRAIN_IMAGES,
    VISIB_TARGET_MIN,
)
from .files import _models_info, _write_json, _write_scene, write_ply
from .meshes import make_objects
from .render import _render_scene
from .scene import _place_objects, _sample_cameras
from .simulated_detections import _simulate_detections
from .simulated_detections import hard_detections as _hard_detections


@dataclass(frozen=True)
class MiniSplit:
    """Where make_mini wrote things: ``bop_path`` (the folder that holds ``mini/``, pass it as
    --bop-path), ``root`` (= bop_path / "mini"), ``detections`` (the simulated CNOS file) and,
    when asked for, ``hard_detections`` (the hard-cnos file)."""

    bop_path: Path
    root: Path
    detections: Path
    n_test_images: int
    n_targets: int
    n_detections: int
    hard_detections: Path | None = None


def _check_out_dir(out_dir: Path, n_test: int, n_train: int) -> None:
    if n_test < 1 or n_train < 1:
        raise BopInputError("make-mini: n_test and n_train must be >= 1")
    if out_dir.exists() and not out_dir.is_dir():
        raise BopInputError("make-mini: --out must be a folder (it is a file)", out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BopInputError(f"make-mini: cannot create the output folder ({exc.strerror})", out_dir) from None
    if not os.access(out_dir, os.W_OK):
        raise BopInputError("make-mini: output folder is not writable", out_dir)


def _generate(objects, seed: int, n_test: int, n_train: int, scene_id: int):
    """Placements, cameras and renders of the test and train scenes, and the sim-cnos detections
    (each from its own seeded generator, in this order)."""
    K, W, H = MINI_K, IM_WIDTH, IM_HEIGHT
    obj_ids = [o.obj_id for o in objects]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic and polite on shared machines
    try:
        rng = np.random.default_rng([int(seed), 0])
        test_pl = _place_objects(objects, rng, radius_mm=80.0, gap_mm=4.0)
        test_cams = _sample_cameras(test_pl, rng, n_test, (30.0, 60.0), (500.0, 800.0), 4, K, W, H)
        test_imgs = _render_scene(test_pl, test_cams, K, W, H, [int(seed), 1])
        rng_t = np.random.default_rng([int(seed), 2])
        ring = [
            (150.0 * math.cos(a), 150.0 * math.sin(a)) for a in np.arange(len(objects)) * 2 * math.pi / len(objects)
        ]
        train_pl = _place_objects(objects, rng_t, 0.0, 4.0, fixed_xy=ring, down_first=True)
        train_cams = _sample_cameras(train_pl, rng_t, n_train, (35.0, 55.0), (550.0, 700.0), 4, K, W, H, separate=True)
        train_imgs = _render_scene(train_pl, train_cams, K, W, H, [int(seed), 3])
        dets = _simulate_detections(test_imgs, scene_id, obj_ids, np.random.default_rng([int(seed), 4]))
    finally:
        torch.set_num_threads(threads)
    return test_imgs, train_imgs, dets


def _targets(test_imgs, scene_id: int) -> list[dict]:
    """BOP19 targets: per image and object the number of instances with visib_fract >= 0.1."""
    targets = []
    for im_id, img in enumerate(test_imgs):
        count: dict[int, int] = {}
        for gt, info in zip(img.gts, img.info):
            if info["visib_fract"] >= VISIB_TARGET_MIN:
                count[gt["obj_id"]] = count.get(gt["obj_id"], 0) + 1
        targets += [
            {"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": scene_id} for o, c in sorted(count.items())
        ]
    return targets


def write_dataset_files(root: Path, objects, seed: int, extra_params: dict) -> None:
    """The dataset-level files of a mini layout: camera.json, dataset_params.json (``extra_params``
    last), models/ and models_eval/ (PLY + models_info.json)."""
    K, W, H = MINI_K, IM_WIDTH, IM_HEIGHT
    _write_json(
        root / "camera.json",
        {
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "depth_scale": 1.0,
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "height": H,
            "width": W,
        },
    )
    _write_json(
        root / "dataset_params.json",
        {
            "obj_ids": [o.obj_id for o in objects],
            "im_size": [W, H],
            "vsd_delta_mm": 15.0,
            "symmetric_obj_ids": [o.obj_id for o in objects if o.symmetries_discrete or o.symmetries_continuous],
            "seed": int(seed),
            **extra_params,
        },
    )
    minfo = _models_info(objects)
    for folder in ("models", "models_eval"):
        for o in objects:
            write_ply(root / folder / f"obj_{o.obj_id:06d}.ply", o)
        _write_json(root / folder / "models_info.json", minfo)


def _write_dataset(root: Path, objects, test_imgs, train_imgs, seed: int, scene_id: int) -> list[dict]:
    """All files of the dataset folder ``root``; returns the targets."""
    write_dataset_files(root, objects, seed, {"generator_version": GENERATOR_VERSION})
    _write_scene(root / "test" / f"{scene_id:06d}", test_imgs)
    _write_scene(root / "train" / f"{scene_id:06d}", train_imgs)
    targets = _targets(test_imgs, scene_id)
    _write_json(root / "test_targets_bop19.json", targets)
    return targets


def make_mini(
    out_dir, seed: int = 0, *, n_test: int = N_TEST_IMAGES, n_train: int = N_TRAIN_IMAGES, hard_detections: bool = False
) -> MiniSplit:
    """Generate the mini BOP dataset under ``out_dir`` (see the package docstring). Deterministic:
    the same ``seed`` gives byte-identical files on one machine (across CPUs: equal within float
    rounding, see tests/mini_fingerprint.py). Replaces an existing ``out_dir/mini`` and
    ``out_dir/detections/sim-cnos_mini-test.json`` only once the new ones are complete.

    ``hard_detections``: also write ``detections/hard-cnos_mini-test.json``
    (:mod:`bop_toolkit_adapter.sim.detection_sim`, seeded with ``seed``); the other files are the same
    with and without it."""
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, n_test, n_train)
    objects = make_objects()
    scene_id = 1
    test_imgs, train_imgs, dets = _generate(objects, seed, n_test, n_train, scene_id)
    hard = _hard_detections(test_imgs, scene_id, [o.obj_id for o in objects], seed) if hard_detections else None

    tmp = out_dir / f".make-mini-tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    root = tmp / DATASET_NAME
    final_hard = None
    try:
        targets = _write_dataset(root, objects, test_imgs, train_imgs, seed, scene_id)
        det_tmp = tmp / "detections" / DETECTIONS_NAME
        write_detections(det_tmp, dets)
        if hard is not None:
            write_detections(tmp / "detections" / HARD_DETECTIONS_NAME, [d.detection for d in hard])
        # publish: the dataset folder by rename (an old one is moved aside first), then the detections
        final_root = out_dir / DATASET_NAME
        old = out_dir / f".make-mini-old-{os.getpid()}"
        if final_root.exists():
            os.replace(final_root, old)
        os.replace(root, final_root)
        (out_dir / "detections").mkdir(exist_ok=True)
        final_det = out_dir / "detections" / DETECTIONS_NAME
        os.replace(det_tmp, final_det)
        if hard is not None:
            final_hard = out_dir / "detections" / HARD_DETECTIONS_NAME
            os.replace(tmp / "detections" / HARD_DETECTIONS_NAME, final_hard)
        if old.exists():
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return MiniSplit(out_dir, final_root, final_det, len(test_imgs), len(targets), len(dets), final_hard)
