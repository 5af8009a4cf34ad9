"""crops.py, refine/learned.py, score/learned.py: crop geometry, the checkpoint's update rule, grouped
scoring with top-half re-scoring, memory batching, and the learned path of the pipeline end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bop_oneviewall.crops import (
    QueryCrops,
    crop_transform_intrinsics,
    crop_windows,
    normalize_xyz,
    query_xyz_map,
    warp_to_crops,
)
from bop_oneviewall.geometry import so3_exp
from bop_oneviewall.networks import RefineNet, ScoreNet
from bop_oneviewall.refine.learned import (
    ROT_NORMALIZER_RAD,
    LearnedRefiner,
    apply_update,
    batch_size_for,
    context_arrays,
)
from bop_oneviewall.score.learned import LearnedScorer, rescore_top_half
from bop_oneviewall.weights import save_checkpoint, small_folder_name, write_fixture_weights
from bop_oneviewall.errors import BopInputError

torch.set_num_threads(1)
K = torch.tensor([[500.0, 0.0, 160.0], [0.0, 510.0, 120.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------- crops


def test_crop_window_on_axis():
    t = torch.tensor([[0.0, 0.0, 1000.0]])
    tf = crop_windows(K, t, diameter_mm=100.0, crop_ratio=1.2, out_size=160)
    # r = 60 mm -> largest offset = fy * 60 / 1000 = 30.6 px; window [120-30.6, 120+30.6] rounded
    half = 510 * 60 / 1000
    left, right = round(160 - half), round(160 + half)
    top, bottom = round(120 - half), round(120 + half)
    assert float(tf[0, 0, 0]) == pytest.approx(160 / (right - left))
    assert float(tf[0, 1, 1]) == pytest.approx(160 / (bottom - top))
    assert float(tf[0, 0, 2]) == pytest.approx(-left * 160 / (right - left))
    assert float(tf[0, 1, 2]) == pytest.approx(-top * 160 / (bottom - top))


def test_crop_intrinsics_project_into_the_crop():
    g = torch.Generator().manual_seed(0)
    t = torch.randn(5, 3, generator=g) * 40 + torch.tensor([0.0, 0.0, 700.0])
    tf = crop_windows(K, t, 120.0)
    Kc = crop_transform_intrinsics(K, tf)
    X = torch.randn(5, 3, generator=g) * 30 + t
    uv = X @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    via_tf = (tf @ torch.cat([uv, torch.ones(5, 1)], 1)[..., None])[..., 0][:, :2]
    direct = (Kc @ X[..., None])[..., 0]
    torch.testing.assert_close(direct[:, :2] / direct[:, 2:], via_tf, atol=1e-3, rtol=1e-5)
    # the projection of t lands at the crop centre (up to the integer rounding of the window)
    c = (Kc @ t[..., None])[..., 0]
    assert torch.all(((c[:, :2] / c[:, 2:]) - 80).abs() < 3.0)


def test_bilinear_warp_reproduces_a_linear_image_and_nearest_picks_pixels():
    H, W = 240, 320
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    img = torch.stack([u, v, 3 * u - 2 * v + 7], -1)  # linear in (u, v)
    t = torch.tensor([[0.0, 0.0, 900.0], [30.0, -20.0, 1200.0]])
    tf = crop_windows(K, t, 80.0)
    out = warp_to_crops(img, tf, 64, "bilinear")  # (2,3,64,64)
    inv = torch.linalg.inv(tf)
    ys, xs = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    src = torch.einsum("nij,hwj->nhwi", inv, torch.stack([xs, ys, torch.ones_like(xs)], -1))
    su, sv = src[..., 0] / src[..., 2], src[..., 1] / src[..., 2]
    torch.testing.assert_close(out[:, 0], su, atol=1e-3, rtol=0)
    torch.testing.assert_close(out[:, 2], 3 * su - 2 * sv + 7, atol=2e-3, rtol=0)
    near = warp_to_crops(img, tf, 64, "nearest")
    torch.testing.assert_close(near[:, 0], torch.round(su), atol=0, rtol=0)
    # outside the image: zeros
    far = crop_windows(K, torch.tensor([[5000.0, 0.0, 1000.0]]), 80.0)
    assert float(warp_to_crops(img, far, 16, "bilinear").abs().max()) == 0.0


def test_normalize_xyz_per_channel_invalidation():
    xyz = torch.zeros(1, 3, 1, 4)
    xyz[0, :, 0, 0] = torch.tensor([10.0, -20.0, 1000.0])  # fine
    xyz[0, :, 0, 1] = torch.tensor([10.0, 20.0, 0.5])  # z < 1 mm -> all channels 0
    xyz[0, :, 0, 2] = torch.tensor([150.0, 0.0, 1000.0])  # x beyond 2 radii -> only x zeroed
    xyz[0, :, 0, 3] = torch.tensor([0.0, 0.0, 1000.0 + 99.0])  # z within bound
    t = torch.tensor([[0.0, 0.0, 1000.0]])
    out = normalize_xyz(xyz, t, 100.0, z_min_mm=1.0)
    torch.testing.assert_close(out[0, :, 0, 0], torch.tensor([0.2, -0.4, 0.0]))
    assert torch.all(out[0, :, 0, 1] == 0)
    torch.testing.assert_close(out[0, :, 0, 2], torch.tensor([0.0, 0.0, 0.0]))
    torch.testing.assert_close(out[0, :, 0, 3], torch.tensor([0.0, 0.0, 1.98]))
    out_s = normalize_xyz(xyz, t, 100.0, z_min_mm=100.0)  # scorer threshold: 0.5 mm is invalid too
    assert torch.all(out_s[0, :, 0, 1] == 0)


def test_query_crop_xyz_is_consistent_with_k_crop():
    """A crop of the back-projected depth of a tilted plane: every crop pixel's XYZ projects with
    K_crop to within one source pixel (nearest sampling) of that crop pixel."""
    H, W = 240, 320
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    depth = 800 + 0.3 * (u - 160) + 0.2 * (v - 120)
    xyz = query_xyz_map(depth, K)
    t = torch.tensor([[10.0, 5.0, 800.0]])
    qc = QueryCrops.build(torch.zeros(H, W, 3, dtype=torch.uint8), xyz, K, t, 150.0)
    X = qc.xyz[0].permute(1, 2, 0).reshape(-1, 3)
    p = X @ qc.K_crop[0].T
    p = p[:, :2] / p[:, 2:]
    ys, xs = torch.meshgrid(torch.arange(160.0), torch.arange(160.0), indexing="ij")
    err = (p - torch.stack([xs, ys], -1).reshape(-1, 2)).abs().max()
    scale = float(qc.tf[0, 0, 0])  # crop px per image px
    assert float(err) <= 0.5 * scale + 1e-3


# ---------------------------------------------------------------- update rule, batching


class _ConstRefine(torch.nn.Module):
    """Stands in for RefineNet: constant outputs, to check the update rule and the iteration loop."""

    def __init__(self, trans, rot):
        super().__init__()
        self.p = torch.nn.Parameter(torch.zeros(1))
        self.trans, self.rot = torch.tensor(trans), torch.tensor(rot)
        self.calls = []

    def forward(self, A, B):
        self.calls.append(A.shape[0])
        n = A.shape[0]
        return {"trans": self.trans.expand(n, 3), "rot": self.rot.expand(n, 3)}


def test_apply_update_rule_values():
    R = so3_exp(torch.tensor([[0.1, 0.2, -0.3]]))
    t = torch.tensor([[5.0, -3.0, 700.0]])
    trans = torch.tensor([[0.1, -0.2, 0.05]])
    rot = torch.tensor([[0.5, 0.0, -1.0]])
    R2, t2 = apply_update(R, t, trans, rot, 200.0)
    torch.testing.assert_close(t2, t + trans * 100.0)
    w = torch.tanh(rot) * math.radians(20)
    torch.testing.assert_close(R2, so3_exp(w).transpose(1, 2) @ R)
    assert ROT_NORMALIZER_RAD == pytest.approx(0.349066, abs=1e-6)


def _synthetic_query(seed=0, n_hyp=6):
    from bop_oneviewall.train.synth import SynthConfig, make_sample, procedural_meshes

    mesh = procedural_meshes(2, seed=seed)[1]
    return make_sample(mesh, n_hyp, seed, SynthConfig(height=120, width=160, focal_px=190.0))


def _arrays(s):
    return dict(points_obj=s.points_obj, colors=s.colors, rgb=s.rgb, xyz_map=s.xyz, K=s.K, diameter_mm=s.size_mm)


def test_refiner_iterations_and_chunking_with_constant_network():
    s = _synthetic_query(0, n_hyp=5)
    net = _ConstRefine([0.01, 0.02, -0.01], [0.1, -0.05, 0.2])
    ref = LearnedRefiner(net, iterations=3, max_batch=2)
    R, t = ref.refine_arrays(R=s.R, t=s.t, **_arrays(s))
    assert net.calls == [2, 2, 1] * 3  # 3 iterations, batches of 2
    dR = so3_exp(torch.tanh(torch.tensor([0.1, -0.05, 0.2])) * ROT_NORMALIZER_RAD).T
    torch.testing.assert_close(R, dR @ dR @ dR @ s.R, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(t, s.t + 3 * torch.tensor([0.01, 0.02, -0.01]) * s.size_mm / 2, atol=1e-3, rtol=1e-6)


def test_oracle_outputs_move_a_perturbed_pose_to_the_truth():
    """With outputs that encode the exact correction (known 'weights': trans = (t* - t) / (D/2),
    rot = atanh(log(R R*^T) / 20 deg)), one iteration of the refiner lands on the ground truth, and
    halving those outputs (trans) halves the translation error: the update rule moves toward the truth."""
    from bop_oneviewall.geometry import rotation_angle_deg, so3_log

    s = _synthetic_query(3, n_hyp=1)
    R0, t0 = s.R, s.t
    assert float(rotation_angle_deg(R0[0], s.R_gt)) > 1.0 and float((t0[0] - s.t_gt).norm()) > 1.0
    half = s.size_mm / 2
    trans = ((s.t_gt - t0[0]) / half).tolist()
    w = so3_log(R0[0].double() @ s.R_gt.double().T)  # dR^T = R* R^T  <=>  dR = R R*^T
    rot = torch.atanh(w / ROT_NORMALIZER_RAD).float().tolist()
    R1, t1 = LearnedRefiner(_ConstRefine(trans, rot), iterations=1).refine_arrays(R=R0, t=t0, **_arrays(s))
    assert float(rotation_angle_deg(R1[0], s.R_gt)) < 0.05
    torch.testing.assert_close(t1[0], s.t_gt, atol=1e-3, rtol=0)
    Rh, th = LearnedRefiner(_ConstRefine([v / 2 for v in trans], [0.0, 0.0, 0.0]), iterations=1).refine_arrays(
        R=R0, t=t0, **_arrays(s)
    )
    torch.testing.assert_close(Rh, R0)  # rot = 0: no rotation
    assert float((th[0] - s.t_gt).norm()) == pytest.approx(0.5 * float((t0[0] - s.t_gt).norm()), rel=1e-4)


def test_centring_keeps_the_callers_object_frame():
    """With a centre c the network works on t_c = t + R c; a pure translation update gives the same
    t shift whatever c is, and a rotation update rotates about the centre (t - t_c moves with R)."""
    s = _synthetic_query(1, n_hyp=3)
    c = torch.tensor([10.0, -5.0, 3.0])
    net = _ConstRefine([0.02, 0.0, 0.0], [0.0, 0.0, 0.3])
    R1, t1 = LearnedRefiner(net, iterations=1).refine_arrays(R=s.R, t=s.t, center_obj=c, **_arrays(s))
    dR = so3_exp(torch.tensor([0.0, 0.0, math.tanh(0.3) * ROT_NORMALIZER_RAD])).T
    tc = s.t + (s.R @ c)
    want_t = (tc + torch.tensor([0.02, 0.0, 0.0]) * s.size_mm / 2) - (dR @ s.R @ c)
    torch.testing.assert_close(t1, want_t, atol=1e-3, rtol=1e-6)


def test_small_network_batched_equals_one_batch_refine_and_score():
    s = _synthetic_query(2, n_hyp=6)
    torch.manual_seed(0)
    rnet, snet = RefineNet(width=0.125).eval(), ScoreNet(width=0.125).eval()
    a = _arrays(s)
    R1, t1 = LearnedRefiner(rnet, iterations=2, max_batch=6).refine_arrays(R=s.R, t=s.t, **a)
    R2, t2 = LearnedRefiner(rnet, iterations=2, max_batch=4).refine_arrays(R=s.R, t=s.t, **a)
    torch.testing.assert_close(R1, R2, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(t1, t2, atol=1e-3, rtol=1e-6)
    assert not torch.allclose(t1, s.t)  # the network did move the poses
    s1 = LearnedScorer(snet, max_batch=6).score_arrays(R=s.R, t=s.t, **a)
    s2 = LearnedScorer(snet, max_batch=2).score_arrays(R=s.R, t=s.t, **a)
    torch.testing.assert_close(s1, s2, atol=1e-4, rtol=1e-4)
    assert s1.shape == (6,) and torch.isfinite(s1).all()


def test_batch_size_by_memory():
    cpu = torch.device("cpu")
    assert batch_size_for(240, cpu, None, 1.0, memory_budget_mb=24 * 50) == 50
    assert batch_size_for(240, cpu, None, 1.0, memory_budget_mb=1e9) == 240
    assert batch_size_for(240, cpu, None, 1.0, memory_budget_mb=1.0) == 1
    assert batch_size_for(10, cpu, None, 1.0, max_batch=4) == 4


def test_rescore_top_half():
    feat = torch.arange(40, dtype=torch.float32)[:, None]  # feature = index
    calls = []

    def group_fn(f):
        calls.append(f.shape[0])
        n = f.shape[0]
        # first pass prefers high indices; in the second pass (a smaller group) the order flips
        return f[:, 0] if n == 40 else -f[:, 0]

    s = rescore_top_half(feat, group_fn, rescore_above=32)
    assert calls == [40, 20]
    top = set(range(20, 40))
    ranked = torch.argsort(s, descending=True).tolist()
    assert set(ranked[:20]) == top  # the re-scored half stays above the rest
    assert ranked[0] == 20  # ... in the order of the second pass
    assert ranked[20:] == list(range(19, -1, -1))  # the rest in first-pass order
    calls.clear()
    s_small = rescore_top_half(feat[:32], lambda f: f[:, 0], rescore_above=32)
    assert torch.equal(s_small, feat[:32, 0])


# ---------------------------------------------------------------- pipeline wiring


def _write_small_weights(tmp_path):
    torch.manual_seed(3)
    save_checkpoint(tmp_path / small_folder_name("refine", 0.125) / "model_best.pth", RefineNet(0.125), "refine")
    save_checkpoint(tmp_path / small_folder_name("score", 0.125) / "model_best.pth", ScoreNet(0.125), "score")


def test_pipeline_learned_without_weights_fails_clearly(tmp_path, monkeypatch):
    from bop_oneviewall.config import PipelineConfig
    from bop_oneviewall.pipeline import OneViewAll

    monkeypatch.delenv("BOP_ONEVIEWALL_WEIGHTS", raising=False)
    with pytest.raises(BopInputError, match="FoundationPose"):
        OneViewAll(PipelineConfig(refiner="learned"))
    with pytest.raises(BopInputError, match="2024-01-11-20-02-45/model_best.pth"):
        OneViewAll(PipelineConfig(scorer="learned", weights_dir=str(tmp_path)))


@pytest.mark.slow
def test_pipeline_estimate_with_learned_modules(tmp_path):
    """OneViewAll with refiner/scorer 'learned' built by the pipeline's own make_refiner/make_scorer
    from a weights folder; the QueryContext path (context_arrays) feeds them."""
    from bop_oneviewall.config import PipelineConfig
    from bop_oneviewall.pipeline import OneViewAll

    _write_small_weights(tmp_path)
    s = _synthetic_query(3)
    cfg = PipelineConfig(
        mode="lightweight", refiner="learned", scorer="learned", weights_dir=str(tmp_path), device="cpu", iterations=1
    )
    ova = OneViewAll(cfg)
    assert isinstance(ova.refiner, LearnedRefiner) and isinstance(ova.scorer, LearnedScorer)
    est = ova.estimate(s.reference, s.rgb, s.depth_mm, s.K, s.mask, keep_all=True)
    assert est.n_hypotheses == 14 and est.scores_all.shape == (14,)
    assert abs(est.score - est.scores_all.max()) < 1e-6
    assert abs(abs(float(torch.det(torch.as_tensor(est.R)))) - 1) < 1e-4
    ctx = ova.context(s.reference, s.rgb, s.depth_mm, s.K, s.mask)
    a = context_arrays(ctx, torch.device("cpu"))
    assert a["points_obj"].shape == ctx.points_obj.shape and a["diameter_mm"] == pytest.approx(ctx.size_mm)


@pytest.mark.slow
def test_pipeline_estimate_many_with_learned_modules(tmp_path):
    """Several detections through the learned refiner and scorer in one stacked pass: the network
    crops of all hypotheses share the batches, the hierarchical scoring stays within each
    detection, so every detection gets what estimate() gives it alone."""
    from bop_oneviewall.config import PipelineConfig
    from bop_oneviewall.pipeline import OneViewAll

    _write_small_weights(tmp_path)
    s = _synthetic_query(3)
    cfg = dict(mode="lightweight", refiner="learned", scorer="learned", weights_dir=str(tmp_path), device="cpu")
    ova = OneViewAll(PipelineConfig(**cfg, iterations=1, max_batch_detections=8))
    m = np.asarray(s.mask, bool)
    ys, xs = np.nonzero(m)
    partial = m & (np.arange(m.shape[1])[None] < np.median(xs))
    masks = [m, partial]
    one = [ova.estimate(s.reference, s.rgb, s.depth_mm, s.K, k) for k in masks]
    many = ova.estimate_many(s.reference, s.rgb, s.depth_mm, s.K, masks)
    for a, b in zip(one, many):
        np.testing.assert_allclose(b.R, a.R, atol=1e-5)
        np.testing.assert_allclose(b.t, a.t, atol=1e-3)
        assert b.score == pytest.approx(a.score, abs=1e-5)


@pytest.mark.slow
@pytest.mark.shared
def test_standin_weights_end_to_end(tmp_path, shared_dir):
    """The fixture's stand-in weights (full width) through the pipeline; accuracy is not expected."""
    from bop_oneviewall.config import PipelineConfig
    from bop_oneviewall.pipeline import OneViewAll

    fx = shared_dir / "fixtures" / "foundationpose_format"
    if not fx.exists():
        pytest.skip(f"needs {fx}")
    paths = write_fixture_weights(fx, tmp_path)
    assert paths["refine"].parent.name == "2023-10-28-18-33-37"
    s = _synthetic_query(4)
    cfg = PipelineConfig(
        mode="lightweight", refiner="learned", scorer="learned", weights_dir=str(tmp_path), device="cpu", iterations=1
    )
    ova = OneViewAll(cfg)
    est = ova.estimate(s.reference, s.rgb, s.depth_mm, s.K, s.mask, keep_all=True)
    assert est.n_hypotheses == 14
    # the learned path is: all 14 lattice poses refined in one call (no stages), scored, argmax
    ctx = ova.context(s.reference, s.rgb, s.depth_mm, s.K, s.mask)
    R0, t0 = ova.initial_poses(ctx)
    R1, t1 = ova.refiner.refine(ctx, R0, t0)
    sc = ova.scorer.score(ctx, R1, t1)
    torch.testing.assert_close(torch.as_tensor(est.t_all), t1, atol=1e-4, rtol=0)
    torch.testing.assert_close(torch.as_tensor(est.scores_all), sc, atol=1e-5, rtol=1e-5)
    best = int(torch.argmax(sc))
    torch.testing.assert_close(torch.as_tensor(est.t, dtype=torch.float32), t1[best], atol=1e-4, rtol=0)
    assert not torch.allclose(t1, t0)  # the stand-in network does move the poses


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu_fp32():
    s = _synthetic_query(5, n_hyp=3)
    torch.manual_seed(0)
    net = RefineNet(width=0.125).eval()
    R1, t1 = LearnedRefiner(net, iterations=1, amp=None).refine_arrays(R=s.R, t=s.t, **_arrays(s))
    R2, t2 = LearnedRefiner(net.cuda(), iterations=1, amp=None).refine_arrays(R=s.R, t=s.t, **_arrays(s))
    assert t2.device.type == "cuda"
    torch.testing.assert_close(t2.cpu(), t1, atol=1e-2, rtol=1e-4)


@pytest.mark.slow
def test_bench_gpu_runs_on_cpu_with_tiny_settings(tmp_path):
    """benchmarks/bench_gpu.py (prepared for a GPU session) runs end to end on CPU; a small memory
    budget splits the N hypotheses into several network batches (batching by memory)."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_gpu.py"
    spec = importlib.util.spec_from_file_location("bench_gpu", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "bench.json"
    rc = mod.main(
        [
            "--device",
            "cpu",
            "--width",
            "0.125",
            "--modes",
            "lightweight",
            "--amp",
            "off",
            "--repeats",
            "1",
            "--warmup",
            "0",
            "--iterations",
            "1",
            "--height",
            "120",
            "--width-px",
            "160",
            "--memory-budget-mb",
            "12",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    rep = json.loads(out.read_text())
    r = rep["results"][0]
    assert r["n_hypotheses"] == 14 and r["latency_ms_median"] > 0
    assert r["refine_batch"] == 4 and r["score_batch"] == 4  # 12 MB / (24 MB * 0.125) pairs per batch
    assert set(r["parts_ms_median"]) == {"projection", "refinement", "scoring"}
