"""bop_oneviewall.config: PipelineConfig is the complete record of the method's constants, and those
fields are live (changing one changes what the refiner / scorer / pipeline do)."""

import dataclasses

import pytest
import torch

from bop_oneviewall.config import MODES, PipelineConfig
from bop_oneviewall.context import build_context
from bop_oneviewall.errors import BopInputError
from bop_oneviewall.geometry import so3_exp
from bop_oneviewall.pipeline import OneViewAll
from bop_oneviewall.refine.icp import ICPRefiner
from bop_oneviewall.score.geometric import GeometricScorer

from synthetic_objects import K_QUERY as K_Q, symmetric_query


#: every field of PipelineConfig with its default: the method's constants as published / as they were
#: before they moved into the config. A new field must be added here (the test below fails until it is).
DEFAULTS = {
    "mode": "standard",
    "refine": True,
    "iterations": 3,
    "refiner": "icp",
    "scorer": "geometric",
    "mirror_fusion": "auto",
    "upright_pruning": None,
    "device": None,
    "seed": 0,
    "weights_dir": None,
    "max_reference_points": 2500,
    "work_size": 96,
    "crop_scale": 1.3,
    "coarse_size": 48,
    "coarse_points": 500,
    "coarse_steps": 5,
    "coarse_radius": (0.4, 0.1),
    "keep_frac": 0.125,
    "keep_min": 6,
    "coarse_early_steps": 2,
    "coarse_early_keep_frac": 0.4,
    "fine_early_steps": 3,
    "fine_early_keep": 10,
    "fine_steps": 6,
    "fine_points": 1500,
    "fine_radius": (0.12, 0.03),
    "polish_k": 3,
    "polish_steps": 10,
    "polish_radius": (0.1, 0.03),
    "track_polish_steps": 12,
    "max_batch_detections": None,
    "score_inlier_frac": 0.05,
    "depth_radius_correction": 0.5,
    "icp_point_to_point_weight": 0.05,
    "icp_visibility_frac": 0.03,
    "icp_visibility_min_mm": 3.0,
    "icp_max_step_deg": 15.0,
    "icp_max_translation_frac": 0.3,
    "icp_mask_dilation_px": 2,
    "icp_search_stride_px": (1, 2),
    "icp_coarse_search_last_steps": 2,
    "icp_damping_rel": 0.001,
    "icp_damping_abs": 1e-06,
    "icp_min_pairs": 12,
    "score_w_violation": 1.0,
    "score_w_outside": 0.5,
    "score_w_color": 0.3,
    "score_min_inlier_mm": 5.0,
    "score_mask_dilation_px": 2,
    "mask_gate_frac": 0.7,
    "mask_gate_min_drop": 0.1,
    "mask_plane_cut": True,
    "mask_plane_tol_frac": 0.02,
    "mask_plane_min_mm": 4.0,
    "mask_plane_window": 2.0,
    "mask_plane_min_cut": 0.1,
    "mask_refit": True,
    "mask_refit_frac": 0.1,
    "mask_refit_stage": "track",
    "upright_tau": 0.35,
    "self_check_threshold": 0.3,
    "reference_edge_jump_mm": 15.0,
    "reference_outlier_n_mad": 4.0,
    "reference_min_points": 30,
    "reference_size_n_sigma": 3.0,
    "normals_max_jump_mm": 20.0,
    "splat_lambda": 1.0,
    "splat_near_mm": 1.0,
    "selection": "evidence",
    "evidence_bias": -9.5834,
    "evidence_w_pose": 2.6936,
    "evidence_w_fit": 0.0,
    "evidence_w_free": 0.0,
    "evidence_w_occluded": -4.4583,
    "evidence_w_sil_iou": 2.3933,
    "evidence_w_cover": 0.0,
    "evidence_w_color": 8.9446,
}


def test_asdict_is_the_complete_record_with_the_published_defaults():
    d = dataclasses.asdict(PipelineConfig())
    assert [f.name for f in dataclasses.fields(PipelineConfig)] == list(DEFAULTS)  # every field, none extra
    assert d == DEFAULTS
    # every field is plain data (the record serialises)
    assert all(isinstance(v, (int, float, str, bool, tuple, type(None))) for v in d.values())


def _documented_fields() -> dict[str, bool]:
    """Field -> documented: named as ``name:`` in the class docstring, or under a ``#:`` comment
    (a comment documents the consecutive fields below it)."""
    import ast
    import inspect

    from bop_oneviewall import config as config_mod

    src = inspect.getsource(config_mod)
    cls = next(n for n in ast.parse(src).body if isinstance(n, ast.ClassDef) and n.name == "PipelineConfig")
    doc = ast.get_docstring(cls) or ""
    lines = src.splitlines()
    field_lines = {n.lineno for n in cls.body if isinstance(n, ast.AnnAssign)}
    out = {}
    for n in cls.body:
        if not isinstance(n, ast.AnnAssign):
            continue
        name = n.target.id
        ln = n.lineno - 1
        while ln in field_lines:  # the fields of a group share the comment above the first one
            ln -= 1
        out[name] = f"{name}:" in doc or lines[ln - 1].strip().startswith("#:")
    return out


def test_every_field_is_documented():
    documented = _documented_fields()
    assert set(documented) == set(DEFAULTS)
    assert [k for k, ok in documented.items() if not ok] == []


def test_validation_names_the_field():
    with pytest.raises(BopInputError, match="refine"):
        PipelineConfig(refine="yes")
    with pytest.raises(BopInputError, match="iterations"):
        PipelineConfig(iterations=-1)
    assert PipelineConfig().replace(mode="full").mode_spec is MODES["full"]


@pytest.fixture(scope="module")
def scene(symmetric_reference):
    q, Rq, tq = symmetric_query([0.3, -1.0, 0.7], 520.0, -15.0)
    return symmetric_reference, q, torch.as_tensor(Rq, dtype=torch.float32), torch.as_tensor(tq, dtype=torch.float32)


def test_icp_and_scorer_read_their_constants_from_the_config(scene):
    ref, (rgb, depth, mask), Rg, tg = scene
    cfg = PipelineConfig(device="cpu")
    ctx = build_context(ref, rgb, depth, K_Q, mask, config=cfg)
    R0 = so3_exp(torch.tensor([[0.1, -0.05, 0.08]])) @ Rg
    t0 = tg[None] + torch.tensor([[4.0, -3.0, 5.0]])
    R1, t1 = ICPRefiner(cfg).refine(ctx, R0, t0, stage="fine")
    assert float((t1 - tg).norm()) < float((t0 - tg).norm())  # the default moves toward the truth
    # no hypothesis ever has 10^9 pairs: every step keeps its pose
    Rn, tn = ICPRefiner(cfg.replace(icp_min_pairs=10**9)).refine(ctx, R0, t0, stage="fine")
    assert torch.equal(Rn, R0) and torch.equal(tn, t0)
    # a zero translation clamp: the translation moves only with the rotation about the centre
    _, tz = ICPRefiner(cfg.replace(icp_max_translation_frac=0.0, icp_max_step_deg=0.0)).refine(
        ctx, R0, t0, stage="fine"
    )
    torch.testing.assert_close(tz, t0)
    sc = GeometricScorer(cfg)
    terms = sc.terms(ctx, R0, t0)
    for w in ("score_w_violation", "score_w_outside", "score_w_color"):
        s2 = GeometricScorer(cfg.replace(**{w: 0.0})).combine(terms)
        key = {"score_w_violation": "violation", "score_w_outside": "outside", "score_w_color": "color"}[w]
        extra = terms["inlier"] if key == "color" else 1.0
        torch.testing.assert_close(
            sc.combine(terms) - s2, getattr(sc, w[6:]) * terms[key] * extra * (1 if key == "color" else -1)
        )
    # an argument to the constructor still overrides the field
    assert GeometricScorer(cfg, w_color=0.7).w_color == 0.7 and ICPRefiner(cfg, max_step_deg=3.0).max_step_deg == 3.0


def test_refine_false_scores_the_lattice(scene):
    ref, (rgb, depth, mask), _, _ = scene
    m = OneViewAll(PipelineConfig(mode="lightweight", device="cpu", refine=False))
    est = m.estimate(ref, rgb, depth, K_Q, mask, keep_all=True)
    ctx = m.context(ref, rgb, depth, K_Q, mask)
    R0, t0 = m.initial_poses(ctx)
    assert torch.equal(torch.as_tensor(est.R_all), R0) and torch.equal(torch.as_tensor(est.t_all), t0)


def test_overrides_from_the_command_line_are_typed_and_named_when_wrong():
    from bop_oneviewall.config import parse_overrides

    got = parse_overrides(["mask_gate_frac=1", "mask_refit=False", "coarse_radius=[0.5, 0.1]", "device=cpu"])
    assert got == {"mask_gate_frac": 1.0, "mask_refit": False, "coarse_radius": (0.5, 0.1), "device": "cpu"}
    assert type(got["mask_gate_frac"]) is float
    assert PipelineConfig(**got).coarse_radius == (0.5, 0.1)
    for item, msg in (
        ("nope=1", "no field 'nope'"),
        ("keep_frac", "expected FIELD=VALUE"),
        ("keep_min=0.5", "keep_min expects a int"),
        ("mask_refit=yes", "mask_refit expects a bool"),
    ):
        with pytest.raises(BopInputError, match=msg):
            parse_overrides([item])
