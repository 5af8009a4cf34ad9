"""bop_oneviewall.observation: the typed query frame, detection and reference view. The typed calls
(OneViewAll.estimate_observation / estimate_detections, ReferenceView.to_reference) give exactly what
the array calls give on a synthetic scene; a wrong shape or type is a BopInputError naming the field."""

import dataclasses

import numpy as np
import pytest
import torch

from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.errors import BopInputError
from bop_oneviewall.observation import QueryDetection, QueryFrame, ReferenceView, check_detections
from bop_oneviewall.pipeline import OneViewAll
from bop_oneviewall.reference import Reference

from synthetic_objects import K_QUERY as K_Q, K_SYN, SYMMETRIC_X, render_view, symmetric_query, view_pose


@pytest.fixture(scope="module")
def scene(symmetric_reference):
    (rgb, depth, mask), Rq, tq = symmetric_query([0.1, -1.0, 0.5], 520.0, 70.0, shift_mm=(-20.0, 10.0, 0.0))
    return symmetric_reference, rgb, depth, mask, Rq, tq


def _same(a, b):
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and a.score == b.score
    assert a.n_hypotheses == b.n_hypotheses


def test_estimate_observation_is_estimate(scene):
    ref, rgb, depth, mask, _, tq = scene
    m = OneViewAll(PipelineConfig(mode="lightweight", device="cpu"))
    frame, det = QueryFrame(rgb, depth, K_Q), QueryDetection(mask, score=0.7)
    new = m.estimate_observation(ref, frame, det)
    _same(new, m.estimate(ref, rgb, depth, K_Q, mask))
    assert new.n_hypotheses == 14 and abs(new.t[2] - tq[2]) < 50.0  # a pose of the object (mm), not a default
    # a given box is passed on; the frame and the detection as torch tensors give the same pose
    ys, xs = np.nonzero(mask)
    box = (float(xs.min()) - 3, float(ys.min()) - 2, float(xs.max() - xs.min()) + 7, float(ys.max() - ys.min()) + 5)
    boxed = m.estimate_observation(ref, frame.to("cpu"), QueryDetection(mask, box).to("cpu"))
    _same(boxed, m.estimate(ref, rgb, depth, K_Q, mask, bbox=box))
    assert not np.array_equal(boxed.t, new.t)  # the box changes the working window, so the result


def test_estimate_detections_is_estimate_many(scene):
    ref, rgb, depth, mask, _, _ = scene
    ys, xs = np.nonzero(mask)
    partial = mask & (np.arange(mask.shape[1])[None] < xs.min() + 0.6 * (xs.max() - xs.min()))
    cfg = PipelineConfig(mode="lightweight", device="cpu", max_batch_detections=2)
    m = OneViewAll(cfg)
    dets = [QueryDetection(mask, score=0.9), QueryDetection(partial, score=0.4)]
    new = m.estimate_detections(ref, QueryFrame(rgb, depth, K_Q), dets)
    old = m.estimate_many(ref, rgb, depth, K_Q, [mask, partial])
    assert len(new) == len(old) == 2
    for a, b in zip(new, old):
        _same(a, b)
    assert not np.array_equal(new[0].t, new[1].t)


def test_reference_view_is_from_rgbd():
    Rr, tr = view_pose([0.5, -1.0, 0.8])
    rgb, depth, mask = render_view(SYMMETRIC_X, Rr, tr)
    view = ReferenceView(rgb, depth, mask, K_SYN, Rr, tr, obj_id=5)
    new, old = view.to_reference(), Reference.from_rgbd(rgb, depth, mask, K_SYN, Rr, tr, obj_id=5)
    assert torch.equal(new.points_obj, old.points_obj) and torch.equal(new.colors, old.colors)
    assert new.size_mm == old.size_mm and new.symmetry_plane == old.symmetry_plane == "x" and new.obj_id == 5
    moved = view.to("cpu")
    assert (
        isinstance(moved.depth_mm, torch.Tensor) and moved.mask.dtype == torch.bool and moved.rgb.dtype == torch.uint8
    )
    assert torch.equal(moved.to_reference(symmetry_plane=None).points_obj, old.points_obj)


def test_frame_and_detection_are_frozen_and_keep_the_arrays():
    depth = np.ones((4, 5), np.float32)
    frame = QueryFrame(np.zeros((4, 5), np.uint8), depth, np.eye(3))
    assert frame.depth_mm is depth and frame.hw == (4, 5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        frame.K = np.eye(3)
    det = QueryDetection(depth > 0, bbox=[1, 2, 3, 0], score=np.float32(0.5))
    assert det.bbox == (1.0, 2.0, 3.0, 0.0) and det.score == 0.5 and type(det.score) is float
    t = frame.to("cpu")
    assert t.rgb.dtype == torch.uint8 and t.depth_mm.dtype == torch.float32 and torch.equal(t.K, torch.eye(3))


H, W = 6, 8
RGB, DEPTH, K = np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32), np.eye(3)
MASK = np.ones((H, W), bool)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: QueryFrame(RGB, DEPTH[None], K), r"^QueryFrame.depth_mm must have shape \(H, W\), got \(1, 6, 8\)$"),
        (
            lambda: QueryFrame(RGB[:, :5], DEPTH, K),
            r"^QueryFrame.rgb must have shape .* with H=6, W=8, got \(6, 5, 3\)$",
        ),
        (lambda: QueryFrame(RGB[..., :2], DEPTH, K), r"^QueryFrame.rgb must have shape \(H, W, 3\) .*got \(6, 8, 2\)$"),
        (lambda: QueryFrame(RGB / 255.0, DEPTH, K), r"^QueryFrame.rgb must be uint8 .*got float64$"),
        (lambda: QueryFrame(RGB, DEPTH, K.ravel()), r"^QueryFrame.K must have shape \(3, 3\), got \(9,\)$"),
        (lambda: QueryFrame(RGB, DEPTH > 0, K), r"^QueryFrame.depth_mm must be a real-valued array .*got bool$"),
        (lambda: QueryDetection(MASK[None]), r"^QueryDetection.mask must have shape \(H, W\), got \(1, 6, 8\)$"),
        (lambda: QueryDetection(MASK.astype(np.uint8)), r"^QueryDetection.mask must be bool, got uint8"),
        (lambda: QueryDetection(MASK, bbox=(1, 2, 3)), r"^QueryDetection.bbox must be \(x, y, w, h\)"),
        (lambda: QueryDetection(MASK, bbox=(1, 2, float("nan"), 3)), r"^QueryDetection.bbox must be"),
        (lambda: QueryDetection(MASK, bbox=(1, 2, -3, 3)), r"^QueryDetection.bbox has a negative width"),
        (lambda: QueryDetection(MASK, score=float("inf")), r"^QueryDetection.score must be a finite number"),
        (lambda: QueryDetection(MASK, score="high"), r"^QueryDetection.score must be a finite number"),
        (
            lambda: ReferenceView(RGB, DEPTH, MASK[:3], K, np.eye(3), np.zeros(3)),
            r"^ReferenceView.mask must have shape \(H, W\) with H=6, W=8, got \(3, 8\)$",
        ),
        (
            lambda: ReferenceView(RGB, DEPTH, MASK, K, np.eye(3)[:2], np.zeros(3)),
            r"^ReferenceView.R_m2c must have shape \(3, 3\), got \(2, 3\)$",
        ),
        (
            lambda: ReferenceView(RGB, DEPTH, MASK, K, np.eye(3), np.zeros((3, 1))),
            r"^ReferenceView.t_m2c must have shape \(3,\), got \(3, 1\)$",
        ),
        (
            lambda: ReferenceView(RGB, DEPTH, MASK * 1.0, K, np.eye(3), np.zeros(3)),
            r"^ReferenceView.mask must be bool, got float64",
        ),
        (
            lambda: check_detections(QueryFrame(RGB, DEPTH, K), [QueryDetection(MASK), QueryDetection(MASK[:, :7])]),
            r"^detections\[1\]: QueryDetection.mask must have shape \(H, W\) with H=6, W=8, got \(6, 7\)$",
        ),
        (lambda: check_detections(QueryFrame(RGB, DEPTH, K), [MASK]), r"^detections\[0\] must be a QueryDetection"),
    ],
)
def test_wrong_input_names_the_field(make, message):
    with pytest.raises(BopInputError, match=message):
        make()


def test_typed_calls_check_the_detection_against_the_frame(scene):
    ref, rgb, depth, mask, _, _ = scene
    m = OneViewAll(PipelineConfig(mode="lightweight", device="cpu"))
    frame = QueryFrame(rgb, depth, K_Q)
    with pytest.raises(BopInputError, match=r"^detections\[0\]: QueryDetection.mask must have shape"):
        m.estimate_observation(ref, frame, QueryDetection(mask[:-1]))
    with pytest.raises(BopInputError, match=r"^detections\[1\]: QueryDetection.mask"):
        m.estimate_detections(ref, frame, [QueryDetection(mask), QueryDetection(mask[:, :-1])])
    with pytest.raises(BopInputError, match="empty"):  # the old call's checks still apply
        m.estimate_observation(ref, frame, QueryDetection(np.zeros_like(mask)))
