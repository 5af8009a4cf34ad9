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


def test_estimate_runs_in_inference_mode_and_caches_normal_tensors(data, monkeypatch):
    """estimate runs under torch.inference_mode (no autograd bookkeeping), but what it caches (the
    rotation lattice on the estimator, the module-level skew basis) stays a normal tensor: usable in
    autograd afterwards (training in the same process)."""
    import bop_oneviewall.geometry as geometry
    from bop_oneviewall.geometry import skew

    monkeypatch.setattr(geometry, "_SKEW_BASIS", {})  # made afresh inside the estimate below
    ref, (rgb, depth, mask), _Rq, _tq = data
    m = OneViewAll(PipelineConfig(mode="lightweight", device="cpu"))
    seen = []
    solve = m._solve
    monkeypatch.setattr(m, "_solve", lambda *a, **k: seen.append(torch.is_inference_mode_enabled()) or solve(*a, **k))
    m.estimate(ref, rgb, depth, K_Q, mask)
    assert seen == [True] and not torch.is_inference_mode_enabled()
    R = m.hypotheses(torch.device("cpu"))
    assert not R.is_inference()
    w = torch.zeros(3, dtype=R.dtype, requires_grad=True)
    (R @ w).sum().backward()  # an inference tensor here would raise (it cannot be saved for backward)
    assert torch.allclose(w.grad, R.sum((0, 1)), atol=1e-4)
    assert geometry._SKEW_BASIS and not any(B.is_inference() for B in geometry._SKEW_BASIS.values())
    v = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    skew(v)[0, 1].backward()  # [v]_x[0, 1] = -v_z
    assert v.grad.tolist() == [0.0, 0.0, -1.0]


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


def _three_masks(mask):
    """The true detection, a partial one (its left 60 %) and a dilated, shifted one: three
    detections of one object in one image, as top-K detection keeps them."""
    ys, xs = np.nonzero(mask)
    partial = mask & (np.arange(mask.shape[1])[None] < xs.min() + 0.6 * (xs.max() - xs.min()))
    shifted = np.zeros_like(mask)
    shifted[ys.min() + 4 : ys.max() + 8, xs.min() + 6 : xs.max() + 10] = True
    return [mask, partial, shifted]


# The stacked pass computes every hypothesis independently, but on tensors of another shape: torch's
# float32 reductions (sums in the ICP normal equations, the scorer's means) then take another vector
# path (AVX-512 vs AVX2 vs NEON, loop tails at other offsets), so the last bits may differ between the
# two calls on some CPUs (measured on an AMD EPYC, AVX2: 1.2e-7 in R, 1.5e-5 mm in t). The contract is
# "equal to float32 rounding, the same hypothesis selected": R within 1e-5, t within 1e-3 mm (a wrong
# selection differs by degrees / millimetres), the score within 1e-5 relative.
R_TOL, T_TOL_MM, SCORE_RTOL = 1e-5, 1e-3, 1e-5


def _same_estimate(a, b) -> bool:
    return (
        np.allclose(a.R, b.R, rtol=0.0, atol=R_TOL)
        and np.allclose(a.t, b.t, rtol=0.0, atol=T_TOL_MM)
        and abs(a.score - b.score) <= SCORE_RTOL * max(1.0, abs(a.score))
    )


@pytest.mark.float_sensitive
@pytest.mark.parametrize("mode", ["lightweight", pytest.param("standard", marks=pytest.mark.slow)])
def test_estimate_many_equals_one_call_per_detection(data, mode, monkeypatch):
    """The hypotheses of several detections in one batched pass (stacked contexts, per-detection
    pruning, polish and selection) give each detection what estimate() gives it alone."""
    import bop_oneviewall.pipeline as pipeline_mod

    stacked = []
    real_stack = pipeline_mod.stack_contexts
    monkeypatch.setattr(pipeline_mod, "stack_contexts", lambda c: stacked.append(len(c)) or real_stack(c))
    ref, (rgb, depth, mask), Rq, tq = data
    masks = _three_masks(mask)
    m = OneViewAll(PipelineConfig(mode=mode, device="cpu", max_batch_detections=8))
    one = [m.estimate(ref, rgb, depth, K_Q, k) for k in masks]
    many = m.estimate_many(ref, rgb, depth, K_Q, masks)
    assert len(many) == 3 and stacked == [3]  # one pass of three
    for a, b in zip(one, many):  # equal to float32 rounding (see R_TOL above)
        assert b.n_hypotheses == a.n_hypotheses
        assert _same_estimate(a, b), (a.R - b.R, a.t - b.t, a.score - b.score)
    # the poses differ between the detections (they are not one result copied)
    assert np.linalg.norm(one[0].t - one[2].t) > 0.5 or one[0].score != one[2].score
    # the true detection is found (the batched path is not only consistent but right; standard
    # mode, as test_estimate_finds_the_pose: lightweight's 14 hypotheses miss this object)
    if mode == "standard":
        assert float(rotation_angle_deg(torch.as_tensor(many[0].R), torch.as_tensor(Rq))) < 2.0
        assert np.linalg.norm(many[0].t - tq) < 3.0
    # passes of at most two detections (3 = 2 + 1): the same results
    m2 = OneViewAll(PipelineConfig(mode=mode, device="cpu", max_batch_detections=2))
    for a, b in zip(many, m2.estimate_many(ref, rgb, depth, K_Q, masks)):
        assert _same_estimate(a, b)
    assert stacked == [3, 2]  # the second call: a pass of two, then one detection alone
    # the CPU default: one pass per detection (measured faster there), the same poses
    auto = OneViewAll(PipelineConfig(mode=mode, device="cpu")).estimate_many(ref, rgb, depth, K_Q, masks)
    assert stacked == [3, 2]
    # one detection per pass is exactly what estimate() computes: bit for bit on any machine
    assert all(np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and a.score == b.score for a, b in zip(one, auto))


def test_estimate_many_edge_cases(data):
    ref, (rgb, depth, mask), _, _ = data
    m = OneViewAll(PipelineConfig(mode="lightweight", device="cpu", max_batch_detections=8))
    assert m.estimate_many(ref, rgb, depth, K_Q, []) == []
    one = m.estimate_many(ref, rgb, depth, K_Q, [mask])[0]
    ref_est = m.estimate(ref, rgb, depth, K_Q, mask)
    assert np.array_equal(one.R, ref_est.R) and one.score == ref_est.score
    with pytest.raises(BopInputError, match="empty"):
        m.estimate_many(ref, rgb, depth, K_Q, [mask, np.zeros_like(mask)])
    with pytest.raises(BopInputError, match="max_batch_detections"):
        PipelineConfig(max_batch_detections=0)
    with pytest.raises(BopInputError, match="2 masks but 1 boxes"):
        m.estimate_many(ref, rgb, depth, K_Q, [mask, mask], bboxes=[None])


def test_refit_with_the_predicted_mask_recovers_from_a_partial_mask(data):
    """A detection mask cut in half (as a real proposal can be): the pose found with it is refined
    again against the mask that pose predicts (config.mask_refit), which holds the whole object."""
    ref, (rgb, depth, mask), Rq, tq = data
    depth = np.where(depth > 0, depth, 800.0).astype(np.float32)  # a wall behind the object
    xs = np.nonzero(mask)[1]
    half = mask & (np.arange(mask.shape[1])[None, :] < np.quantile(xs, 0.5))
    errs = {}
    for refit in (False, True):
        cfg = PipelineConfig(mode="lightweight", device="cpu", mask_refit=refit)
        est = OneViewAll(cfg).estimate(ref, rgb, depth, K_Q, half)
        errs[refit] = (
            float(rotation_angle_deg(torch.as_tensor(est.R), torch.as_tensor(Rq))),
            np.linalg.norm(est.t - tq),
        )
    # measured: without 0.1 deg / 1.2 mm, with 0.02 deg / 0.06 mm
    assert errs[True][1] < 0.5 and errs[True][0] < 0.5
    assert errs[True][1] < 0.5 * errs[False][1]
