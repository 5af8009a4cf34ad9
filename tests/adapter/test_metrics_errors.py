"""Pose errors and symmetries against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bop_toolkit_adapter.formats.dataset import ModelInfo
from bop_toolkit_adapter.metrics import errors as E
from bop_toolkit_adapter.metrics.symmetries import axis_angle_matrix, symmetry_transformations

I3 = np.eye(3)
RZ180 = np.diag([-1.0, -1.0, 1.0])
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
# a "plus" of 4 points in the model's xy plane: symmetric under 180 deg about z
PLUS = np.array([[30.0, 0, 0], [-30.0, 0, 0], [0, 10.0, 0], [0, -10.0, 0]])
T0 = np.array([[0.0, 0.0, 1000.0]])


def test_translation_only():
    te = T0 + [3.0, 4.0, 0.0]
    for f in (E.add, E.adi):
        assert f(I3[None], te, I3[None], T0, PLUS).item() == pytest.approx(5.0, abs=1e-12)
    sR, st = I3[None], np.zeros((1, 3))
    assert E.mssd(I3[None], te, I3[None], T0, PLUS, sR, st).item() == pytest.approx(5.0, abs=1e-12)
    # every point moves by (3, 4) mm at z = 1000 mm: 500 * 5 / 1000 = 2.5 px
    assert E.mspd(I3[None], te, I3[None], T0, K, PLUS, sR, st).item() == pytest.approx(2.5, abs=1e-9)
    assert E.te(te, T0).item() == pytest.approx(5.0)
    assert E.re(I3[None], I3[None]).item() == 0.0


def test_symmetric_object_rotated_by_its_symmetry():
    sR, st = symmetry_transformations(
        ModelInfo(1, 60.0, None, (np.block([[RZ180, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]),))
    )
    assert sR.shape == (2, 3, 3)
    Re = RZ180[None]
    # ADD: corresponding points are 60, 60, 20, 20 mm apart; ADI: the set is unchanged
    assert E.add(Re, T0, I3[None], T0, PLUS).item() == pytest.approx(40.0)
    assert E.adi(Re, T0, I3[None], T0, PLUS).item() == pytest.approx(0.0, abs=1e-12)
    # MSSD / MSPD: 0 with the symmetry, max distance (60 mm / 30 px) without
    assert E.mssd(Re, T0, I3[None], T0, PLUS, sR, st).item() == pytest.approx(0.0, abs=1e-12)
    assert E.mssd(Re, T0, I3[None], T0, PLUS, sR[:1], st[:1]).item() == pytest.approx(60.0)
    assert E.mspd(Re, T0, I3[None], T0, K, PLUS, sR, st).item() == pytest.approx(0.0, abs=1e-9)
    assert E.mspd(Re, T0, I3[None], T0, K, PLUS, sR[:1], st[:1]).item() == pytest.approx(30.0)
    assert E.re(Re, I3[None]).item() == pytest.approx(180.0)


def test_adi_is_one_sided_mean_of_nearest_neighbours():
    gt = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    te = T0 + [1.0, 0, 0]  # est points (1, 0), (11, 0): GT (0,0) -> 1, GT (10,0) -> 1 (not 9)
    assert E.adi(I3[None], te, I3[None], T0, gt).item() == pytest.approx(1.0)
    te = T0 + [6.0, 0, 0]  # est (6, 0), (16, 0): GT (0,0) -> 6, GT (10,0) -> 4 (est pt 0), ADD 6
    assert E.adi(I3[None], te, I3[None], T0, gt).item() == pytest.approx(5.0)
    assert E.add(I3[None], te, I3[None], T0, gt).item() == pytest.approx(6.0)
    te = T0 + [-4.0, 3.0, 0]  # est points (-4, 3), (6, 3): GT (0,0) -> 5; GT (10,0) -> 5
    assert E.adi(I3[None], te, I3[None], T0, gt).item() == pytest.approx(5.0)
    assert E.add(I3[None], te, I3[None], T0, gt).item() == pytest.approx(5.0)


def test_batched_equals_single_and_numpy_equals_torch():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * 40
    Re = np.stack([axis_angle_matrix(a, rng.normal(size=3)) for a in rng.uniform(0, 3, 6)])
    Rg = np.stack([axis_angle_matrix(a, rng.normal(size=3)) for a in rng.uniform(0, 3, 6)])
    te = rng.normal(size=(6, 3)) * 20 + [0, 0, 900]
    tg = rng.normal(size=(6, 3)) * 20 + [0, 0, 900]
    sR, st = symmetry_transformations(
        ModelInfo(1, 100.0, None, (), ({"axis": np.array([0, 0, 1.0]), "offset": np.array([1.0, 2.0, 0])},))
    )
    batch = E.mssd(Re, te, Rg, tg, pts, sR, st).numpy()
    for i in range(6):  # the toolkit's loop: min over symmetries of the max vertex distance
        pe = pts @ Re[i].T + te[i]
        ref = min(
            np.linalg.norm(pe - (pts @ (Rg[i] @ sR[s]).T + Rg[i] @ st[s] + tg[i]), axis=1).max() for s in range(len(sR))
        )
        assert batch[i] == pytest.approx(ref, rel=1e-12)
    tt = [torch.as_tensor(x) for x in (Re, te, Rg, tg, pts)]
    assert torch.allclose(
        E.mspd(*tt[:4], torch.as_tensor(K), tt[4], sR, st), E.mspd(Re, te, Rg, tg, K, pts, sR, st), rtol=1e-12
    )
    assert E.add(*tt).dtype == torch.float64 and E.add(*tt).device.type == "cpu"
    # chunking does not change values
    old = E.CHUNK_ELEMS
    try:
        E.CHUNK_ELEMS = 500
        assert np.allclose(E.mssd(Re, te, Rg, tg, pts, sR, st).numpy(), batch, rtol=0, atol=0)
    finally:
        E.CHUNK_ELEMS = old


def test_continuous_symmetry_discretisation():
    info = ModelInfo(1, 100.0, None, (), ({"axis": np.array([0.0, 0.0, 2.0]), "offset": np.array([5.0, 0.0, 0.0])},))
    R, t = symmetry_transformations(info, 0.01)
    assert len(R) == math.ceil(math.pi / 0.01) == 315
    step = 2 * math.pi / 315
    assert np.allclose(R[1], axis_angle_matrix(step, [0, 0, 1]))
    assert np.allclose(t[1], -R[1] @ [5.0, 0, 0] + [5.0, 0, 0])
    # discrete x continuous: R = Rc Rd, t = Rc td + tc, continuous index fastest
    Rd = np.diag([1.0, -1.0, -1.0])
    info2 = ModelInfo(
        1,
        100.0,
        None,
        (np.block([[Rd, np.array([[0.0], [0.0], [7.0]])], [np.zeros((1, 3)), 1.0]]),),
        info.symmetries_continuous,
    )
    R2, t2 = symmetry_transformations(info2, 0.01)
    assert len(R2) == 630
    assert np.allclose(R2[315 + 4], R[4] @ Rd) and np.allclose(t2[315 + 4], R[4] @ [0, 0, 7.0] + t[4])
    # an object rotated about its axis by a multiple of the step has MSSD 0
    pts = np.array([[50.0, 0, 0], [0, 50.0, 10.0], [-50.0, 0, -10.0]])
    Re = axis_angle_matrix(20 * step, [0, 0, 1])[None]
    assert E.mssd(
        Re,
        T0,
        I3[None],
        T0,
        pts,
        *symmetry_transformations(
            ModelInfo(1, 100.0, None, (), ({"axis": np.array([0, 0, 1.0]), "offset": np.zeros(3)},))
        ),
    ).item() == pytest.approx(0.0, abs=1e-9)


def test_infinity_rules():
    d = 100.0
    tg = T0
    assert E.spheres_overlap(tg + [99.999, 0, 0], tg, d).item() is True
    assert E.spheres_overlap(tg + [100.0, 0, 0], tg, d).item() is False  # >= diameter: infinite error
    err = torch.tensor([1.0, 2.0], dtype=torch.float64)
    assert E.with_infinity(err, torch.tensor([True, False])).tolist() == [1.0, math.inf]
    # projected spheres: centres at z = 1000, radius 50: overlap iff |dx| / 1000 < 50 * 2 / 1000
    assert E.sphere_projections_overlap(tg + [99.9, 0, 0], tg, 50.0).item() is True
    assert E.sphere_projections_overlap(tg + [100.1, 0, 0], tg, 50.0).item() is False
    assert E.sphere_projections_overlap(np.array([[0.0, 0, 0]]), tg, 50.0).item() is False  # z = 0
    # per-pair radii
    assert E.sphere_projections_overlap(
        np.repeat(tg + [150.0, 0, 0], 2, 0), np.repeat(tg, 2, 0), np.array([50.0, 80.0])
    ).tolist() == [False, True]


def test_rotation_error_of_non_orthonormal_inputs_is_clipped():
    R = np.eye(3) * 1.001
    assert E.re(R[None], np.eye(3)[None]).item() == 0.0
    R90 = axis_angle_matrix(math.pi / 2, [1, 0, 0])
    assert E.re(R90[None], np.eye(3)[None]).item() == pytest.approx(90.0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (device follows the inputs)")
def test_cuda_matches_cpu():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * 30
    Re = np.stack([axis_angle_matrix(0.3, [1, 2, 3])] * 3)
    te = np.array([[1.0, 2, 900], [5, 0, 950], [0, 0, 1000]])
    cpu = E.adi(Re, te, np.stack([np.eye(3)] * 3), T0.repeat(3, 0), pts)
    gpu = E.adi(*(torch.as_tensor(x).cuda() for x in (Re, te, np.stack([np.eye(3)] * 3), T0.repeat(3, 0), pts)))
    assert gpu.device.type == "cuda" and torch.allclose(gpu.cpu(), cpu, rtol=1e-9)


def test_adi_tree_equals_brute_force_near_and_far():
    """The CPU path (one k-d tree, leaf-ordered bounded queries) gives the brute-force nearest
    distances: poses near the GT (a small bound), flipped ones and far ones (a loose bound)."""
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(1500, 3)) * [40.0, 25.0, 10.0]
    n = 12
    angles = np.r_[rng.uniform(0, 0.05, 4), rng.uniform(0.5, np.pi, 8)]
    Re = np.stack([axis_angle_matrix(a, ax) for a, ax in zip(angles, rng.normal(size=(n, 3)))])
    te = np.r_[rng.normal(size=(4, 3)), rng.normal(size=(8, 3)) * 60.0] + [0, 0, 800.0]
    Rg, tg = np.stack([np.eye(3)] * n), np.tile([0.0, 0.0, 800.0], (n, 1))
    got = E.adi(Re, te, Rg, tg, pts).numpy()
    est = np.einsum("nij,vj->nvi", Re, pts) + te[:, None]
    gt = pts[None] + tg[:, None]
    want = np.sqrt(((gt[:, :, None] - est[:, None]) ** 2).sum(-1)).min(-1).mean(-1)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
