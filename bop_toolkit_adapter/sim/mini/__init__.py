"""Deterministic mini BOP dataset ("mini"): the project's test data on a fresh machine.

``bop-oneviewall make-mini --out DIR --seed 0`` (or ``make_mini(DIR, seed=0)``) writes::

    DIR/mini/                         a complete BOP dataset root, dataset name "mini"
        camera.json  dataset_params.json  test_targets_bop19.json
        models/ models_eval/          obj_00000{1..4}.ply (mm, vertex colours, normals) + models_info.json
        test/000001/                  8 test images of one static scene (evaluated)
        train/000001/                 4 images where every object is well visible (reference frames
                                      for the run's automatic reference choice; never evaluated)
            scene_camera.json scene_gt.json scene_gt_info.json rgb/ depth/ mask/ mask_visib/
    DIR/detections/sim-cnos_mini-test.json   simulated CNOS detections (uncompressed RLE)
    DIR/detections/hard-cnos_mini-test.json  only with --hard-detections: harder CNOS-like detections
                                      (bop_toolkit_adapter.sim.detection_sim), the other files unchanged

Objects (model frame centred on the bounding-box centre, mm):
    1 truncated cone (r 40 -> 25, h 100), continuous symmetry about z (axis [0,0,1], offset 0);
      colours depend on the height only, so the symmetry also holds for the colour.
    2 box 120 x 70 x 35 with a 60 x 30 x 15 ridge on top: discrete symmetry Rz(180 deg) only;
      colours invariant under (x, y) -> (-x, -y), not under the box's other flips.
    3 L-shaped union of two boxes (140 x 40 x 40 and 40 x 80 x 40): no symmetry.
    4 capsule (r 25, length 130) with a 50 x 30 x 30 box on one side, off-centre: no symmetry.

Scenes: the objects rest on a support plane (world z = 0, analytic: intersected per pixel) at
random yaw and position; test cameras 500-800 mm away (elevation 30-60 deg); train cameras
550-700 mm away (elevation 35-55 deg, like the test views) on objects set apart, chosen so that
no object hides another (projected convex hulls apart). Images 320 x 240. Rendering uses
:func:`bop_oneviewall.render.render_mesh` with ``pixel_offset=0.5`` (the BOP toolkit's convention:
pixel (x, y) samples the image point (x + 0.5, y + 0.5)); masks and depth follow it.
Depth = noise-free z-buffer + a Kinect-like sensor model: axial noise sigma_z = 1.425e-3 z^2 (m),
rounded to 1 mm, pixels at depth discontinuities (a jump > 20 mm to a 4-neighbour that involves an
object) dropped with probability 0.5, 1 % of the pixels dropped at random, nothing beyond 4 m.
RGB = vertex colours x Lambertian shading (flat, face normals) + Gaussian noise (sigma 2.5 / 255).
mask_visib = the instance's pixels that are front-most among the objects (the plane never hides an
object); visib_fract = px_count_visib / px_count_all; bboxes as the toolkit's calc_gt_info
([x, y, x_max - x_min, y_max - y_min]); no object is cut by the image border, so bbox_obj is the
full projection. Targets: instances with visib_fract >= 0.1.

Everything is a function of ``seed``: the same seed gives byte-identical files on one machine, and
across CPUs files equal within float rounding (the generation runs on the CPU). The folder is
written under a temporary name and renamed when complete, so a partly written dataset never looks
complete.

Package layout (one job per file): ``constants`` (names, image size, camera), ``meshes`` (the four
objects), ``scene`` (resting poses, cameras), ``render`` (objects + plane, shading, masks, GT info),
``sensor`` (depth and RGB noise), ``simulated_detections`` (sim-cnos; hard-cnos via
:mod:`bop_toolkit_adapter.sim.detection_sim`), ``files`` (BOP JSON layout, PLY, PNG), ``generate``
(``make_mini``, atomic publication), ``cli`` (``bop-oneviewall make-mini``).
"""

from __future__ import annotations

from .cli import add_parser, main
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
from .files import write_ply
from .generate import MiniSplit, make_mini
from .meshes import MiniObject, make_objects

__all__ = [
    "MiniObject",
    "MiniSplit",
    "make_objects",
    "make_mini",
    "add_parser",
    "main",
    "IM_WIDTH",
    "IM_HEIGHT",
    "MINI_K",
    "DATASET_NAME",
    "DETECTIONS_NAME",
    "GENERATOR_VERSION",
    "HARD_DETECTIONS_NAME",
    "N_TEST_IMAGES",
    "N_TRAIN_IMAGES",
    "VISIB_TARGET_MIN",
    "write_ply",
]
