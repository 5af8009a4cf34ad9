"""The CSV score of an estimate: the detector's score combined with the method's pose score.

The geometric scorer's score (bop_oneviewall/score/geometric.py: inlier - violation - 0.5 outside
+ 0.3 colour x inlier) is made of fractions (of the detection's pixels with depth, of the projected
pixels), so it does not grow with the mask's size; on LM-O (standard mode, real LINEMOD
references, 414 estimates of sim-cnos and hard-cnos detections) it lies in [-0.14, 1.07] (5th-95th
percentile 0.02-0.90). It is calibrated by clipping into [0, 1] (a monotone map: the order of the
detections of one object is kept, nothing negative reaches a product).

    score = det_score ** DET_EXPONENT * clip(pose_score, 0, 1)

A lower-scored detection of an object wins when its pose explains the image better by more than
the cube of the ratio of detector scores: (d0 / d1) ** 3 < p1 / p0. The exponent was chosen on 20
LM-O dev images: 1 (the plain product) gains as much on the hard detections but lets a low-scored
false positive of the mild set (d 0.47, p 0.90) beat the true instance (d 0.67, p 0.38); 3 keeps
every choice of the mild set. results/lmo-dev/exponent_sweep.md checks it on 20 other images with
another draw of the hard detections (e = 3 stays above K = 1 there; e = 1 would gain more there,
and still lose the mild set). The toolkit keeps the
``inst_count`` best-scored estimates per target (BOP19) or ranks all of them (BOP24), so this score
is what picks among the K detections of an object.

With ``--selection evidence`` (PipelineConfig.selection) the pose factor is the evidence gate
instead, g in (0, 1) (bop_oneviewall/score/evidence.py: the chosen pose against the depth and colour
of the whole image around it, a logistic function fitted to predict each estimate's own BOP recall):

    score = det_score ** DET_EXPONENT * clip(g, 0, 1)

still never above det_score ** 3 (the pruning's bound). results/lmo-dev/selection.md has how it was
fitted and what it gives held out (hard-cnos, 20 held-out images, standard: AR 0.608 -> 0.634, best-of-K
0.646; sim-cnos and seg-grabcut unchanged; lightweight slightly down on 10 images), which is why the
default stays "geometric".
"""

from __future__ import annotations

import numpy as np

#: detections estimated per target object (at least its inst_count): the default of
#: ``--detections-per-object`` (K = 2 and 3 gave the same AR on LM-O dev; 3 covers two false
#: positives above the truth at 14 % more estimates on the hard detections)
DEFAULT_DETECTIONS_PER_OBJECT = 3
#: exponent of the detector's score in the combined score
DET_EXPONENT = 3.0


def score_formula(selection: str = "geometric", config=None) -> str:
    """The formula as recorded in the run fingerprint ("det_score**3 * clip(pose_score, 0, 1)"),
    made from ``DET_EXPONENT`` when called: a change of the exponent refuses to resume an older cache.
    ``selection`` "evidence": "det_score**3 * evidence_gate" (the gate's weights are in the config
    record of the fingerprint)."""
    if selection == "evidence":
        return f"det_score**{DET_EXPONENT:g} * evidence_gate"
    return f"det_score**{DET_EXPONENT:g} * clip(pose_score, 0, 1)"


def calibrated_pose_score(pose_score: float) -> float:
    """The method's pose score mapped into [0, 1] (clip; NaN -> 0)."""
    p = float(pose_score)
    return float(np.clip(p, 0.0, 1.0)) if np.isfinite(p) else 0.0


def combined_score(det_score: float, pose_score: float, gate: float | None = None) -> float:
    """The CSV score of an estimate (module docstring): det_score ** 3 * clip(pose_score, 0, 1), or,
    with the evidence selection (``gate`` given: bop_oneviewall/score/evidence.py, in (0, 1)),
    det_score ** 3 * clip(gate, 0, 1) (NaN -> 0).

    Example:
        >>> round(combined_score(0.9, 0.5), 4), combined_score(0.9, -0.2), combined_score(0.5, 1.4)
        (0.3645, 0.0, 0.125)
        >>> round(combined_score(0.9, 0.5, gate=0.8), 4)
        0.5832
    """
    d = float(np.clip(float(det_score), 0.0, 1.0))
    return d**DET_EXPONENT * calibrated_pose_score(pose_score if gate is None else gate)


def score_upper_bound(det_score: float) -> float:
    """The largest CSV score a detection with detector score ``det_score`` can get, whatever its pose:
    ``combined_score(det_score, p) <= score_upper_bound(det_score)`` for every ``p`` (exact in floats:
    the calibrated pose score is in [0, 1], and a float product by a factor <= 1 does not exceed the
    other factor). The pruning of detections that cannot be kept relies on it; NaN gives NaN (never
    pruned).

    Example:
        >>> score_upper_bound(0.9) == combined_score(0.9, 1.0) >= combined_score(0.9, 0.7)
        True
    """
    d = float(np.clip(float(det_score), 0.0, 1.0))
    return d**DET_EXPONENT
