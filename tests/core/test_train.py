"""train/: synthetic pairs, the paper's losses, the training loop (loss goes down, resume is exact,
checkpoints load as learned modules), the train CLI."""

from __future__ import annotations

import math

import pytest
import torch

from bop_oneviewall.geometry import rotation_angle_deg, so3_exp
from bop_oneviewall.refine.learned import ROT_NORMALIZER_RAD, LearnedRefiner
from bop_oneviewall.score.learned import LearnedScorer
from bop_oneviewall.train.losses import conf_loss, pose_energy, refine_loss
from bop_oneviewall.train.loop import TrainConfig, evaluate_refiner, split_meshes, train
from bop_oneviewall.train.synth import SynthConfig, load_mesh_folder, make_sample, pose_errors, procedural_meshes
from bop_oneviewall.weights import load_network
from bop_oneviewall.errors import BopInputError

torch.set_num_threads(1)
SMALL = dict(
    n_meshes=4, width=0.125, objects_per_step=2, hyp_per_object=2, n_val=2, height=120, width_px=160, focal_px=190.0
)


# ---------------------------------------------------------------- losses


def test_refine_loss_is_zero_for_the_exact_update_and_grows_with_error():
    g = torch.Generator().manual_seed(0)
    R_gt = so3_exp(torch.randn(4, 3, generator=g))
    t_gt = torch.randn(4, 3, generator=g) * 20 + torch.tensor([0, 0, 800.0])
    w = torch.randn(4, 3, generator=g)
    w = w / w.norm(dim=1, keepdim=True) * 0.2  # 11.5 deg < 20 deg: reachable
    R = so3_exp(w) @ R_gt
    t = t_gt + torch.randn(4, 3, generator=g) * 5
    D = 150.0
    # dR = Rodrigues(tanh(rot) 20deg)^T must equal R* R^T = Rodrigues(-w)... -> tanh(rot) 20deg = w
    rot = torch.atanh(w / ROT_NORMALIZER_RAD)
    trans = (t_gt - t) / (D / 2)
    assert float(refine_loss(trans, rot, R, t, R_gt, t_gt, D)) < 1e-5
    worse = float(refine_loss(trans + 0.1, rot, R, t, R_gt, t_gt, D))
    assert worse == pytest.approx(0.1 * math.sqrt(3), rel=1e-4)
    # applying the exact outputs with the refiner's update rule lands on the GT
    from bop_oneviewall.refine.learned import apply_update

    R2, t2 = apply_update(R, t, trans, rot, D)
    assert float(rotation_angle_deg(R2, R_gt).max()) < 1e-2
    torch.testing.assert_close(t2, t_gt, atol=1e-3, rtol=0)


def test_conf_loss_targets():
    E = torch.tensor([[0.0, 0.1, 0.5, 1.0]])
    sigma = 0.1
    p = torch.softmax(-E / sigma, -1)
    entropy = float(-(p * p.log()).sum())
    # the optimum is logits = -E / sigma (+ any constant): loss = entropy of the targets
    assert float(conf_loss(-E / sigma + 3.0, E, sigma)) == pytest.approx(entropy, rel=1e-5)
    assert float(conf_loss(torch.zeros(1, 4), E, sigma)) > entropy + 0.1
    assert float(conf_loss(E / sigma, E, sigma)) > float(conf_loss(torch.zeros(1, 4), E, sigma))


def test_pose_energy_units():
    R = so3_exp(torch.tensor([[0.0, 0.0, 0.3]]))
    E = pose_energy(R, torch.tensor([[0.0, 0.0, 820.0]]), torch.eye(3)[None], torch.tensor([[0.0, 0.0, 800.0]]), 200.0)
    assert float(E) == pytest.approx(0.3 + 20 / 200, rel=1e-5)


# ---------------------------------------------------------------- synthetic pairs


def test_sample_is_deterministic_and_perturbations_bounded():
    mesh = procedural_meshes(3, seed=1)[2]
    cfg = SynthConfig(height=120, width=160, focal_px=190.0, rot_deg=15.0, trans_frac=0.1)
    a = make_sample(mesh, 16, 5, cfg)
    b = make_sample(mesh, 16, 5, cfg)
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.R, b.R) and torch.equal(a.points_obj, b.points_obj)
    er, et = pose_errors(a.R, a.t, a.R_gt, a.t_gt)
    assert float(er.max()) <= 15.0 + 1e-3 and float(er.max()) > 3.0
    assert float(et.max()) <= 0.1 * mesh.diameter_mm + 1e-3
    # the reference points, moved to the GT pose, lie on the query's depth (same object, same frame)
    pts_cam = a.points_obj @ a.R_gt.T + a.t_gt
    uv = pts_cam @ a.K.T
    u = (uv[:, 0] / uv[:, 2]).round().long()
    v = (uv[:, 1] / uv[:, 2]).round().long()
    ok = (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
    z = a.depth_mm[v[ok], u[ok]]
    front = (z - pts_cam[ok, 2]).abs() < 0.02 * mesh.diameter_mm
    assert float(front.float().mean()) > 0.3  # visible part matches (the rest is hidden from the query)
    assert 0.6 * mesh.diameter_mm < a.size_mm < 1.2 * mesh.diameter_mm


def test_load_mesh_folder_units_and_errors(tmp_path):
    import trimesh

    trimesh.creation.box(extents=(0.1, 0.05, 0.02)).export(tmp_path / "metres.ply")  # GSO-like, metres
    (tmp_path / "sub").mkdir()
    trimesh.creation.icosphere(subdivisions=1, radius=60.0).export(tmp_path / "sub" / "mm.obj")
    meshes = load_mesh_folder(tmp_path, seed=0, diameter_range=(100.0, 100.0))
    by = {m.name: m for m in meshes}
    assert by["metres"].diameter_mm == pytest.approx(100.0, rel=1e-3)  # rescaled
    assert by["mm"].diameter_mm == pytest.approx(120.0, rel=0.02)  # kept (already mm)
    for m in meshes:
        c = (m.vertices.max(0).values + m.vertices.min(0).values) / 2
        assert float(c.abs().max()) < 1e-3 and m.colors.shape == m.vertices.shape
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no meshes here")
    with pytest.raises(BopInputError, match="no readable mesh"):
        load_mesh_folder(tmp_path / "empty")
    with pytest.raises(BopInputError, match="does not exist"):
        load_mesh_folder(tmp_path / "nope")


def test_held_out_meshes_are_disjoint():
    tr, va = split_meshes(TrainConfig(n_meshes=10, val_fraction=0.2))
    assert len(va) == 2 and not {m.name for m in tr} & {m.name for m in va}


# ---------------------------------------------------------------- training loop


@pytest.mark.slow
def test_short_cpu_training_reduces_the_loss(tmp_path):
    """20 CPU steps (small-width refiner, Adam) over a pool of 2 synthetic batches: the training loss
    falls well below its start (the untrained, zero-initialised refiner = 'leave the pose as is')."""
    cfg = TrainConfig(kind="refine", out_dir=str(tmp_path), steps=20, val_every=10, lr=1e-3, seed=0, pool=2, **SMALL)
    res = train(cfg, log=lambda *_: None)
    h = res["history"]
    val = [r["val_loss"] for r in h if "val_loss" in r]
    assert len(val) == 3 and all(math.isfinite(v) for v in val)  # steps 0, 10, 20 on held-out meshes
    tl = [r["train_loss"] for r in h if "train_loss" in r]
    assert sum(tl[-4:]) / 4 < 0.8 * sum(tl[:4]) / 4
    run = res["run_dir"]
    assert run.name == "oneviewall-refine-w0.125"
    for f in ("model_best.pth", "model_last.pth", "config.yml", "log.jsonl", "learning_curve.png"):
        assert (run / f).is_file(), f
    # the run folder is a weights folder for the learned refiner
    ref = LearnedRefiner.from_weights(tmp_path, "cpu")
    assert ref.net.width == 0.125 and not ref.net.training
    ev = evaluate_refiner(
        ref.net, split_meshes(cfg)[1], n_samples=1, seed=0, iterations=2, hyp_per_object=2, synth=cfg.synth
    )
    assert ev["rot_deg"].shape == (3, 2) and torch.isfinite(ev["trans_mm"]).all()


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path):
    common = dict(kind="refine", steps=4, val_every=2, lr=1e-3, seed=3, **{**SMALL, "objects_per_step": 1})
    full = train(TrainConfig(out_dir=str(tmp_path / "a"), **common), log=lambda *_: None)
    train(TrainConfig(out_dir=str(tmp_path / "b"), **{**common, "steps": 2}), log=lambda *_: None)
    resumed = train(TrainConfig(out_dir=str(tmp_path / "b"), **common), resume=True, log=lambda *_: None)
    assert [r["step"] for r in resumed["history"]] == [r["step"] for r in full["history"]]
    a = torch.load(full["run_dir"] / "model_last.pth", weights_only=True)["model"]
    b = torch.load(resumed["run_dir"] / "model_last.pth", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5, msg=k)
    # a score run whose folder holds a refine checkpoint refuses to resume from it
    import shutil

    dst = tmp_path / "b" / "oneviewall-score-w0.125"
    dst.mkdir()
    shutil.copy(resumed["run_dir"] / "model_last.pth", dst / "model_last.pth")
    with pytest.raises(BopInputError, match="cannot resume"):
        train(TrainConfig(out_dir=str(tmp_path / "b"), **{**common, "kind": "score"}), resume=True, log=lambda *_: None)


@pytest.mark.slow
def test_score_training_step_and_checkpoint(tmp_path):
    cfg = TrainConfig(
        kind="score",
        out_dir=str(tmp_path),
        steps=2,
        val_every=2,
        lr=1e-3,
        **{**SMALL, "hyp_per_object": 4, "objects_per_step": 1},
    )
    res = train(cfg, log=lambda *_: None)
    h = res["history"]
    # step 0: validation only; steps 1 and 2: a training loss each, step 2 also validated
    assert [r["step"] for r in h] == [0, 1, 2]
    assert "train_loss" not in h[0] and "val_loss" in h[0] and "val_loss" in h[2]
    tl = [r["train_loss"] for r in h[1:]]
    # a soft cross-entropy over 4 hypotheses; the untrained scorer's head is zero-initialised, so its
    # logits are uniform and the loss is log 4 whatever the targets (measured 1.3863 and 1.3864; it
    # leaves log 4 from the fourth step on, 1.17 after 12 steps on one batch)
    assert tl == pytest.approx([math.log(4.0)] * 2, abs=1e-3)
    sc = LearnedScorer.from_weights(tmp_path, "cpu")
    assert sc.net.width == 0.125
    net = load_network("score", tmp_path)
    assert not net.training


@pytest.mark.slow
def test_train_cli(tmp_path, capsys):
    from bop_toolkit_adapter.cli import main

    rc = main(
        [
            "train",
            "refine",
            "--out",
            str(tmp_path),
            "--steps",
            "1",
            "--val-every",
            "1",
            "--n-meshes",
            "3",
            "--objects-per-step",
            "1",
            "--hyp-per-object",
            "1",
            "--n-val",
            "1",
        ]
    )
    assert rc == 0
    assert (tmp_path / "oneviewall-refine-w0.125" / "model_best.pth").is_file()
    assert "checkpoints in" in capsys.readouterr().out
    assert main(["train", "eval-refine", "--weights", str(tmp_path / "nope")]) == 2  # clear error, no traceback


def test_refine_loss_gradient_is_finite_at_zero_outputs():
    """Zero-initialised heads output rot = 0 exactly: Rodrigues' gradient must stay finite there."""
    from bop_oneviewall.train.losses import SMALL_ANGLE_RAD

    rodrigues = lambda w: so3_exp(w, small_angle_rad=SMALL_ANGLE_RAD)  # the loss's Rodrigues
    rot = torch.zeros(3, 3, requires_grad=True)
    trans = torch.zeros(3, 3, requires_grad=True)
    R = so3_exp(torch.tensor([[0.1, 0.0, 0.0], [0.0, -0.2, 0.0], [0.05, 0.05, 0.05]]))
    loss = refine_loss(trans, rot, R, torch.zeros(3, 3), torch.eye(3).expand(3, 3, 3), torch.ones(3, 3), 100.0)
    loss.backward()
    assert torch.isfinite(rot.grad).all() and float(rot.grad.abs().sum()) > 0
    w = torch.tensor([[0.3, -0.2, 0.1], [1e-5, 0.0, 0.0]])
    torch.testing.assert_close(rodrigues(w), so3_exp(w), atol=1e-6, rtol=1e-6)
    # and the value at a 5e-4 rad rotation (series region) is the float64 truth
    w = torch.tensor([[5e-4, 0.0, 0.0]])
    truth = so3_exp(w.double())
    torch.testing.assert_close(rodrigues(w).double(), truth, atol=1e-7, rtol=0)
