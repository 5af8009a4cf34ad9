"""The mini-split in the BOP-H3 model-free layout ("minih3"): onboarding videos instead of train.

BOP 2024's model-free track (BOP-H3: HOT3D, HOPEv2, HANDAL) onboards each object from reference
videos (docs/bop_datasets_format.md of the BOP toolkit): ``onboarding_static/obj_{id:06d}_{up,down}/``
(the object resting on its two sides, the camera moving around it, with GT poses) and
``onboarding_dynamic/obj_{id:06d}/`` (the object in hand). ``make_mini_h3(DIR, seed)`` writes::

    DIR/minih3/   camera.json dataset_params.json test_targets_bop19.json test_targets_bop24.json
                  models/ models_eval/          the mini-split's objects (for evaluation only)
                  test/000001/                  the mini-split's test scene (identical to make_mini's)
                  onboarding_static/obj_00000X_up/, obj_00000X_down/
                      rgb/ depth/ mask/ mask_visib/ scene_camera.json scene_gt.json scene_gt_info.json
    DIR/detections/sim-cnos_minih3-test.json     the mini-split's simulated detections

Each onboarding folder: ``n_frames`` views of the object alone on the plane ("up": resting on its
first rest side, "down": on its last), cameras 450-650 mm away at 20-65 deg elevation around it,
rendered and noised as the test images. Deterministic per seed (the test scene, detections and
models are those of ``make_mini(seed)``); published atomically like make_mini.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import torch

from ...formats.detections import write_detections
from .constants import DETECTIONS_NAME, IM_HEIGHT, IM_WIDTH, MINI_K
from .files import _write_json, _write_scene
from .generate import MiniSplit, _check_out_dir, _generate, _targets, write_dataset_files
from .meshes import make_objects
from .render import _render_scene
from .scene import _Placement, _rest_pose, _sample_cameras

H3_DATASET_NAME = "minih3"  # no '_': BOP result file names are METHOD_DATASET-SPLIT.csv
H3_DETECTIONS_NAME = DETECTIONS_NAME.replace("_mini-", f"_{H3_DATASET_NAME}-")
SIDES = ("up", "down")


def onboarding_folder_name(obj_id: int, side: str) -> str:
    """``obj_{id:06d}_{side}`` (static onboarding) as in BOP-H3."""
    return f"obj_{int(obj_id):06d}_{side}"


def _onboarding_images(obj, side_idx: int, seed: int, n_frames: int):
    """Rendered static-onboarding frames of one object on one side (its own seeded generator)."""
    rng = np.random.default_rng([int(seed), 100 + obj.obj_id, side_idx])
    down = 0 if side_idx == 0 else len(obj.rest_down) - 1
    R, t = _rest_pose(obj, rng, (0.0, 0.0), down)
    pl = [_Placement(obj, R, t)]
    cams = _sample_cameras(pl, rng, n_frames, (20.0, 65.0), (450.0, 650.0), 4, MINI_K, IM_WIDTH, IM_HEIGHT)
    return _render_scene(pl, cams, MINI_K, IM_WIDTH, IM_HEIGHT, [int(seed), 100 + obj.obj_id, side_idx, 1])


def make_mini_h3(out_dir, seed: int = 0, *, n_test: int = 8, n_frames: int = 6) -> MiniSplit:
    """Write the BOP-H3-layout mini-split under ``out_dir`` (see the module docstring); returns where.
    ``MiniSplit.root`` is ``out_dir / "minih3"``."""
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, n_test, max(int(n_frames), 0))
    objects = make_objects()
    scene_id = 1
    test_imgs, _, dets = _generate(objects, seed, n_test, 1, scene_id)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        onboarding = {
            (o.obj_id, s): _onboarding_images(o, i, seed, n_frames) for o in objects for i, s in enumerate(SIDES)
        }
    finally:
        torch.set_num_threads(threads)
    tmp = out_dir / f".make-mini-h3-tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    root = tmp / H3_DATASET_NAME
    try:
        write_dataset_files(root, objects, seed, {"layout": "bop-h3 (model-free: onboarding_static)"})
        _write_scene(root / "test" / f"{scene_id:06d}", test_imgs)
        for (obj_id, side), imgs in onboarding.items():
            _write_scene(root / "onboarding_static" / onboarding_folder_name(obj_id, side), imgs)
        targets = _targets(test_imgs, scene_id)
        _write_json(root / "test_targets_bop19.json", targets)
        _write_json(
            root / "test_targets_bop24.json", [{"im_id": i, "scene_id": scene_id} for i in range(len(test_imgs))]
        )
        write_detections(tmp / "detections" / H3_DETECTIONS_NAME, dets)
        final_root = out_dir / H3_DATASET_NAME
        if final_root.exists():
            shutil.rmtree(final_root)
        os.replace(root, final_root)
        (out_dir / "detections").mkdir(exist_ok=True)
        final_det = out_dir / "detections" / H3_DETECTIONS_NAME
        os.replace(tmp / "detections" / H3_DETECTIONS_NAME, final_det)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return MiniSplit(out_dir, final_root, final_det, len(test_imgs), len(targets), len(dets))
