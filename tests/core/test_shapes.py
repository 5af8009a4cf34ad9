"""Shape checks at the core's tensor entry points: a wrong shape is one BopInputError (a ValueError)
naming the argument, the shape expected and the shape given -- before any arithmetic runs."""

import numpy as np
import pytest
import torch

from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.context import build_context
from bop_oneviewall.errors import BopInputError
from bop_oneviewall.geometry import backproject
from bop_oneviewall.pipeline import OneViewAll
from bop_oneviewall.projection import splat, transform_points
from bop_oneviewall.reference import Reference
from bop_oneviewall.refine import ICPRefiner
from bop_oneviewall.score import GeometricScorer
from bop_oneviewall.shapes import check_poses, check_shape

K = np.array([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])
DEPTH = np.zeros((64, 64), np.float32)
DEPTH[20:45, 20:45] = 500.0
RGB = np.full((64, 64, 3), 128, np.uint8)
MASK = DEPTH > 0


@pytest.fixture(scope="module")
def plate():
    torch.set_num_threads(1)
    return Reference.from_rgbd(RGB, DEPTH, MASK, K, np.eye(3), [0.0, 0.0, 500.0])


def test_check_shape_binds_names_and_accepts_alternatives():
    sizes = check_shape(torch.zeros(2, 5, 3), "N P 3", "points")
    assert sizes == {"N": 2, "P": 5}
    assert check_shape(torch.zeros(7, 2, 5, 3), "* P 3", "points") == {"P": 5}
    assert check_shape(np.zeros(9), ("3 3", "9"), "K") == {}
    want = r"^colors must have shape \(P, C\) with P=5 or \(N, P, C\) with N=2, P=5, got \(4, 3\)$"
    with pytest.raises(ValueError, match=want):
        check_shape(torch.zeros(4, 3), ("P C", "N P C"), "colors", sizes)
    with pytest.raises(BopInputError, match=r"R must have shape \(N, 3, 3\), got \(3, 3\)"):
        check_shape(torch.eye(3), "N 3 3", "R")
    with pytest.raises(BopInputError, match=r"^poses: t must have shape \(N, 3\) with N=2, got \(3, 3\)"):
        check_poses(torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3))


@pytest.mark.parametrize(
    "arg, value, message",
    [
        ("rgb", np.zeros((64, 64, 4), np.uint8), r"reference rgb must have shape \(H, W, 3\) with H=64, W=64 or"),
        ("depth_mm", DEPTH[..., None], r"reference depth_mm must have shape \(H, W\), got \(64, 64, 1\)"),
        ("mask", np.ones((64, 63), bool), r"reference mask must have shape \(H, W\) with H=64, W=64 or"),
        ("K", np.eye(4), r"reference K must have shape \(3, 3\) or \(9,\), got \(4, 4\)"),
        ("R_m2c", np.eye(3)[:2], r"reference R_m2c must have shape \(3, 3\) or \(9,\), got \(2, 3\)"),
        ("t_m2c", [0.0, 500.0], r"reference t_m2c must have shape \(3,\) or \(3, 1\) or \(1, 3\), got \(2,\)"),
    ],
)
def test_reference_from_rgbd_names_the_bad_argument(arg, value, message):
    kw = dict(rgb=RGB, depth_mm=DEPTH, mask=MASK, K=K, R_m2c=np.eye(3), t_m2c=[0.0, 0.0, 500.0])
    kw[arg] = value
    with pytest.raises(BopInputError, match=message):
        Reference.from_rgbd(**kw)


@pytest.mark.parametrize(
    "arg, value, message",
    [
        ("rgb", np.zeros((64, 64, 2), np.uint8), r"^rgb must have shape \(H, W, 3\) with H=64, W=64 or \(H, W\)"),
        ("depth_mm", DEPTH[None], r"^depth_mm must have shape \(H, W\), got \(1, 64, 64\)"),
        ("mask", MASK[:, :32], r"^mask \(the detection\) must have shape \(H, W\) with H=64, W=64, got \(64, 32\)"),
        ("K", K[:2], r"^K must have shape \(3, 3\) or \(9,\), got \(2, 3\)"),
    ],
)
def test_estimate_names_the_bad_argument(plate, arg, value, message):
    kw = dict(rgb=RGB, depth_mm=DEPTH, K=K, mask=MASK)
    kw[arg] = value
    m = OneViewAll(PipelineConfig(mode="lightweight", device="cpu"))
    with pytest.raises(BopInputError, match=message):
        m.estimate(plate, **kw)
    with pytest.raises(BopInputError, match=message):
        m.estimate_many(plate, kw["rgb"], kw["depth_mm"], kw["K"], [kw["mask"]])


def test_track_refiners_scorers_and_kernels_check_their_poses(plate):
    m = OneViewAll(PipelineConfig(mode="lightweight", device="cpu"))
    with pytest.raises(BopInputError, match=r"^t_prev must have shape \(3,\) or \(1, 3\) or \(3, 1\), got \(2,\)"):
        m.track(plate, RGB, DEPTH, K, np.eye(3), [0.0, 1.0])
    ctx = build_context(plate, RGB, DEPTH, K, MASK, config=m.config, device="cpu")
    R, t = torch.eye(3).expand(4, 3, 3), torch.zeros(3, 3)
    with pytest.raises(BopInputError, match=r"^ICPRefiner.refine: t must have shape \(N, 3\) with N=4, got \(3, 3\)"):
        ICPRefiner(m.config).refine(ctx, R, t, stage="coarse")
    with pytest.raises(BopInputError, match=r"^GeometricScorer.score: R must have shape \(N, 3, 3\), got \(3, 3\)"):
        GeometricScorer(m.config).score(ctx, torch.eye(3), torch.zeros(1, 3))
    with pytest.raises(BopInputError, match=r"^points_obj must have shape \(P, 3\), got \(5, 2\)"):
        transform_points(torch.zeros(5, 2), R, torch.zeros(4, 3))
    with pytest.raises(BopInputError, match=r"^K must have shape \(3, 3\) or \(N, 3, 3\) with N=1, got \(2, 3, 3\)"):
        splat(torch.zeros(1, 5, 3), None, torch.eye(3).expand(2, 3, 3), 8, 8)
    with pytest.raises(BopInputError, match=r"^K must have shape \(3, 3\), got \(9,\)"):
        backproject(torch.zeros(4, 4), torch.zeros(9))
