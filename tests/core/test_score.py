"""bop_oneviewall.score: the geometric scorer ranks the true pose first and its terms react as
designed (synthetic renders)."""

import numpy as np
import pytest
import torch

from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.geometry import so3_exp
from bop_oneviewall.context import build_context
from bop_oneviewall.errors import BopInputError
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


def test_evidence_terms_tell_in_front_from_behind(setup):
    """score/evidence.py: at the true pose the projection fits the depth (fit high, free and occluded
    low, the silhouette on the mask); moved 30 mm towards the camera it is in seen-empty space (free);
    30 mm away, hidden behind the observed surface (occluded); the claims of two estimates of
    different objects on the same pixels overlap, of the same object never."""
    from bop_oneviewall.score.evidence import EVIDENCE_TERMS, claim_overlap, evidence_gate, evidence_terms

    ctx, Rg, tg, cfg = setup
    dz = torch.tensor([0.0, 0.0, 30.0])
    R = torch.stack([Rg, Rg, Rg])
    t = torch.stack([tg, tg - dz, tg + dz])
    ev = evidence_terms(ctx, R, t, full_claim=True)
    fit, free, occl = ev["fit"].tolist(), ev["free"].tolist(), ev["occluded"].tolist()
    assert fit[0] > 0.9 and free[0] < 0.05 and occl[0] < 0.05
    assert free[1] > 0.8 and fit[1] < 0.1
    assert occl[2] > 0.8 and fit[2] < 0.1
    assert ev["sil_iou"][0] > 0.7 and ev["cover"][0] > 0.7 and ev["color"][0] > 0.85
    assert ev["claim"].shape == (3, *ctx.depth_mm.shape) and int(ev["claim"][0].sum()) > 100
    # the gate: a monotone map of its inputs into (0, 1)
    zero = {f"evidence_w_{k}": 0.0 for k in ("pose", *EVIDENCE_TERMS)}
    g = evidence_gate(
        ev, torch.tensor([0.9, 0.2, 0.2]), cfg.replace(**{**zero, "evidence_w_fit": 4.0}, evidence_bias=-1.0)
    )
    assert (
        0.0 < float(g[1]) < float(g[0]) < 1.0 and abs(float(g[0]) - float(torch.sigmoid(-1 + 4 * ev["fit"][0]))) < 1e-6
    )
    claims = torch.stack([ev["claim"][0], ev["claim"][0], ev["claim"][2]])
    ov = claim_overlap(claims, [0.9, 0.5, 0.4], [1, 2, 1])
    assert ov.tolist()[:2] == [0.0, 1.0] and float(ov[2]) == 0.0  # same pixels, other object: all of it
    assert set(EVIDENCE_TERMS) <= set(ev)


def test_evidence_selection_in_the_pipeline(symmetric_reference):
    """selection="evidence": each PoseEstimate carries the gate of its chosen pose (the terms at that
    pose in the full image), one detection or a stacked pass of two alike (the default); "geometric"
    carries none."""
    from bop_oneviewall.pipeline import OneViewAll
    from bop_oneviewall.score.evidence import EVIDENCE_TERMS, evidence_gate, evidence_terms

    (rgb, depth, mask), _, _ = symmetric_query([0.3, -1.0, 0.7], 520.0, -15.0)
    cfg = PipelineConfig(mode="lightweight", device="cpu", max_batch_detections=2)
    assert cfg.selection == "evidence"  # the default
    m = OneViewAll(cfg)
    torch.manual_seed(0)
    est = m.estimate(symmetric_reference, rgb, depth, K_Q, mask)
    assert est.gate is not None and 0.5 < est.gate < 1.0 and set(est.evidence) == set(EVIDENCE_TERMS)
    ctx = m.context(symmetric_reference, rgb, depth, K_Q, mask)
    R = torch.as_tensor(est.R, dtype=torch.float32)[None]
    t = torch.as_tensor(est.t, dtype=torch.float32)[None]
    g = evidence_gate(evidence_terms(ctx, R, t), torch.tensor([est.score]), cfg)
    assert abs(float(g[0]) - est.gate) < 1e-4
    half = mask.copy()
    half[:, : mask.shape[1] // 2] = False
    torch.manual_seed(0)
    both = m.estimate_many(symmetric_reference, rgb, depth, K_Q, [mask, half])
    assert abs(both[0].gate - est.gate) < 1e-3 and both[1].gate is not None
    assert (
        OneViewAll(PipelineConfig(mode="lightweight", device="cpu", selection="geometric"))
        .estimate(symmetric_reference, rgb, depth, K_Q, mask)
        .gate
        is None
    )
    with pytest.raises(BopInputError, match="selection"):
        PipelineConfig(selection="best")
