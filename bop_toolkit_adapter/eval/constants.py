"""Thresholds and names of the BOP19 protocol, built exactly as the toolkit builds them
(scripts/eval_bop19_pose.py: np.arange floats, e.g. 0.15000000000000002)."""

from __future__ import annotations

import numpy as np

VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # misalignment tolerance, fraction of the diameter
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # fraction of the diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5).astype(np.float64)  # px at 640 px image width
AD_THRESHOLD = 0.1  # fraction of the diameter (ADD(-S), ADD, ADI 0.1d)
MAX_SYM_DISC_STEP = 0.01  # rad, continuous symmetries
AUC_MAX_MM = 100.0  # ADD(-S) AUC range 0-10 cm

ALL_ERRORS = ("vsd", "mssd", "mspd", "ad", "add", "adi")
DEFAULT_ERRORS = ("vsd", "mssd", "mspd", "ad")

OBJECT_NAMES = {
    "lm": {
        1: "ape",
        2: "benchvise",
        3: "bowl",
        4: "camera",
        5: "can",
        6: "cat",
        7: "cup",
        8: "driller",
        9: "duck",
        10: "eggbox",
        11: "glue",
        12: "holepuncher",
        13: "iron",
        14: "lamp",
        15: "phone",
    },
}
OBJECT_NAMES["lmo"] = {k: v for k, v in OBJECT_NAMES["lm"].items() if k in (1, 5, 6, 8, 9, 10, 11, 12)}


# the scores a summary shows first (summary.md's table, the eval command's output)
HEADLINE_KEYS = (
    "bop19_average_recall_vsd",
    "bop19_average_recall_mssd",
    "bop19_average_recall_mspd",
    "bop19_average_recall",
    "add_s_0.1d",
    "add_s_auc",
)
