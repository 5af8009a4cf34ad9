"""bop_oneviewall.pipeline: the user API end to end on synthetic renders (estimate, track),
determinism, timings, bad inputs."""

import numpy as np
import pytest
import torch

from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.geometry import rotation_angle_deg, so3_exp
from bop_oneviewall.pipeline import OneViewAll, PoseEstimate
from bop_oneviewall.errors import BopInputError

from synthetic_objects import K_QUERY as K_Q, symmetric_query


@pytest.fixture(scope="module")
def data(symmetric_reference):
    q, Rq, tq = symmetric_query([0.1, -1.0, 0.5], 520.0, 70.0, shift_mm=(-20.0, 10.0, 0.0))
    return symmetric_reference, q, Rq, tq


def test_estimate_finds_the_pose(data):
    ref, (rgb, depth, mask), Rq, tq = data
    m = OneViewAll(PipelineConfig(mode="standard", device="cpu"))
    est = m.estimate(ref, rgb, depth, K_Q, mask)
    assert isinstance(est, PoseEstimate)
    assert est.n_hypotheses == 240
    assert set(est.timings) == {"projection", "refinement", "scoring"} and est.time > 0
    assert float(rotation_angle_deg(torch.as_tensor(est.R), torch.as_tensor(Rq))) < 2.0
    assert np.linalg.norm(est.t - tq) < 3.0
    assert est.R.shape == (3, 3) and est.t.shape == (3,)
    # the same input twice gives the same output
    est2 = m.estimate(ref, rgb, depth, K_Q, mask)
    assert np.array_equal(est.R, est2.R) and np.array_equal(est.t, est2.t) and est.score == est2.score


def test_track_refines_from_previous_pose(data):
    ref, (rgb, depth, mask), Rq, tq = data
    m = OneViewAll(PipelineConfig(device="cpu"))
    R_prev = (so3_exp(torch.tensor([0.05, -0.08, 0.04], dtype=torch.float64)) @ torch.as_tensor(Rq)).numpy()
    t_prev = tq + np.array([6.0, -4.0, 8.0])
    est = m.track(ref, rgb, depth, K_Q, R_prev, t_prev)  # no mask: the previous projection
    assert est.n_hypotheses == 1
    assert float(rotation_angle_deg(torch.as_tensor(est.R), torch.as_tensor(Rq))) < 1.0
    assert np.linalg.norm(est.t - tq) < 2.0
    est_m = m.track(ref, rgb, depth, K_Q, R_prev, t_prev, mask=mask)
    assert float(rotation_angle_deg(torch.as_tensor(est_m.R), torch.as_tensor(Rq))) < 1.0


def test_bad_inputs_raise_bop_input_error(data):
    ref, (rgb, depth, mask), _, _ = data
    m = OneViewAll(PipelineConfig(mode="lightweight", device="cpu"))
    with pytest.raises(BopInputError, match="empty"):
        m.estimate(ref, rgb, depth, K_Q, np.zeros_like(mask))
    with pytest.raises(BopInputError, match="no valid depth"):
        m.estimate(ref, rgb, np.where(mask, 0, depth).astype(np.float32), K_Q, mask)
    with pytest.raises(BopInputError, match="mode"):
        PipelineConfig(mode="huge")
    with pytest.raises(BopInputError, match="refiner"):
        PipelineConfig(refiner="magic")
