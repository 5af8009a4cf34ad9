"""bop_oneviewall.score: the geometric scorer ranks the true pose first and its terms react as
designed (synthetic renders)."""

import numpy as np
import pytest
import torch

from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.geometry import so3_exp
from bop_oneviewall.context import build_context
from bop_oneviewall.score import Scorer, make_scorer
from bop_oneviewall.score.geometric import GeometricScorer

from synthetic_objects import K_QUERY as K_Q, symmetric_query


@pytest.fixture(scope="module")
def setup(symmetric_reference):
    ref = symmetric_reference
    q, Rq, tq = symmetric_query([0.3, -1.0, 0.7], 520.0, -15.0)
    cfg = PipelineConfig(device="cpu")
    ctx = build_context(ref, q[0], q[1], K_Q, q[2], config=cfg)
    return ctx, torch.as_tensor(Rq, dtype=torch.float32), torch.as_tensor(tq, dtype=torch.float32), cfg


def test_true_pose_scores_best(setup):
    ctx, Rg, tg, cfg = setup
    sc = make_scorer(cfg)
    assert isinstance(sc, Scorer) and isinstance(sc, GeometricScorer)
    g = torch.Generator().manual_seed(0)
    ax = torch.randn(12, 3, generator=g)
    ax = ax / ax.norm(dim=-1, keepdim=True)
    ang = torch.tensor([5.0, 10, 20, 45, 90, 180] * 2)[:, None] * np.pi / 180
    R = torch.cat([Rg[None], so3_exp(ax * ang) @ Rg])
    t = torch.cat([tg[None], tg + torch.randn(12, 3, generator=g) * 3])
    s = sc.score(ctx, R, t)
    assert s.shape == (13,)
    assert int(s.argmax()) == 0
    # deterministic
    assert torch.equal(s, sc.score(ctx, R, t))


def test_terms_react_as_designed(setup):
    ctx, Rg, tg, cfg = setup
    sc = GeometricScorer(cfg)
    ray = tg / tg.norm()
    shifts = torch.stack([torch.zeros(3), -40 * ray, torch.tensor([60.0, 0, 0])])
    R = Rg.expand(3, 3, 3)
    T = sc.terms(ctx, R, tg + shifts)
    # at the true pose: most observed pixels explained, nothing in front of the observation
    assert float(T["inlier"][0]) > 0.6
    assert float(T["violation"][0]) < 0.02
    assert float(T["outside"][0]) < 0.05
    assert float(T["iou"][0]) > 0.6
    assert float(T["color"][0]) > 0.85
    # 40 mm toward the camera: the projection floats in front of the observed surface
    assert float(T["violation"][1]) > 0.5
    assert float(T["inlier"][1]) < 0.1
    # 60 mm sideways: the projection spills out of the detection
    assert float(T["outside"][2]) > 0.3
    assert float(T["iou"][2]) < float(T["iou"][0])
