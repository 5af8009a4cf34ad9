"""Fixed facts of the mini-split: names, image size, camera, counts, sensor constants (mm)."""

from __future__ import annotations

import numpy as np

DATASET_NAME = "mini"
# bumped whenever the generated files change for a given seed (dataset_params.json "generator_version");
# a recorded accuracy baseline on the mini-split holds for one version
GENERATOR_VERSION = 1
DETECTIONS_NAME = "sim-cnos_mini-test.json"
HARD_DETECTIONS_NAME = "hard-cnos_mini-test.json"  # make_mini(..., hard_detections=True)
IM_WIDTH, IM_HEIGHT = 320, 240
# LM-O's Kinect intrinsics at half resolution (a realistic 320 x 240 camera)
MINI_K = np.array([[286.2057, 0.0, 162.63055], [0.0, 286.785215, 121.020495], [0.0, 0.0, 1.0]])
N_TEST_IMAGES = 8
N_TRAIN_IMAGES = 4
PLANE_HALF_SIZE_MM = 1500.0
MAX_DEPTH_MM = 4000.0
DISCONTINUITY_MM = 20.0
VISIB_TARGET_MIN = 0.1
