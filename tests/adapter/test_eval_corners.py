"""The scorer on generated corners (seeded): projections partly or fully outside the image, behind
the camera, z from 5 mm to 20 m, random and symmetric-equivalent rotations, tied scores, duplicates,
estimates of images / objects outside the targets, one-pixel objects. Each test asserts what the
toolkit's definitions give there (tests/eval_synth.reference_vsd, pose_matching.match_poses), not only
that nothing raised; and the same scores for any number of workers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bop_toolkit_adapter.eval.pose_errors import compute_errors
from bop_toolkit_adapter.eval.selection import build_groups
from bop_toolkit_adapter.eval.api import GT_RENDER_CACHE, evaluate
from bop_toolkit_adapter.formats.submission import Estimate
from eval_synth import make_dataset, reference_vsd, rot

GT = {  # im_id -> [(obj_id, R, t mm, visib_fract)]
    0: [
        (1, rot(20, [1, 1, 0]), [-15.0, 0.0, 400.0], 0.9),
        (2, rot(-30, [0, 1, 1]), [20.0, 5.0, 420.0], 0.8),
        (1, rot(50, [0, 0, 1]), [5.0, -15.0, 450.0], 0.3),
    ],
    1: [(1, rot(10, [0, 1, 0]), [90.0, 40.0, 380.0], 0.7), (2, rot(70, [1, 0, 1]), [-100.0, -60.0, 390.0], 0.5)],
    2: [(1, np.eye(3), [0.0, 0.0, 400.0], 0.9)],
}
TARGETS = [(0, 1, 1), (0, 2, 1), (1, 1, 1), (1, 2, 1)]  # image 2 is not a target
ALL = "targets_all.json"


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    d = make_dataset(tmp_path_factory.mktemp("corners"), GT, TARGETS, depth_noise_mm=3.0)
    # every estimate kept and every instance valid: all pairs are scored
    (d.root / ALL).write_text(
        json.dumps([{"scene_id": 1, "im_id": i, "obj_id": o, "inst_count": 99} for i, o, _ in TARGETS])
    )
    return d


def _corner_estimates(seed: int, n: int = 60) -> list[Estimate]:
    """Estimates near each GT and at the corners: off-image, behind / at the camera, 5 mm to 20 m."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        im_id = int(rng.choice([0, 1]))
        o, Rg, tg, _ = GT[im_id][int(rng.integers(len(GT[im_id])))]
        kind = rng.integers(5)
        R = (
            Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            if kind == 0
            else Rg @ rot(float(rng.uniform(0, 8)), rng.normal(size=3))
        )
        t = np.array(tg, float) + rng.normal(0, 6, 3)
        if kind == 1:  # anywhere from well left / above to well right / below the image, at 1/3x .. 3x depth
            z = tg[2] * float(rng.choice([0.3, 1.0, 3.0]))
            u, v = rng.uniform(-40, 104), rng.uniform(-40, 88)
            t = np.array([(u - 32) * z / 100, (v - 24) * z / 100, z])
        elif kind == 2:  # extreme depth along the GT ray: 5 mm .. 20 m, or behind the camera
            t = np.array(tg, float) * float(rng.choice([0.0125, 0.03, 0.05, 0.5, 12.0, 50.0, -1.0, -0.02]))
        elif kind == 3:  # the symmetric twin of the GT (object 2) or a flip (object 1)
            R = Rg @ np.diag([-1.0, -1.0, 1.0])
        out.append(Estimate(1, im_id, o, float(np.round(rng.uniform(0, 1), 1)), R, t, 0.5))
    # near the camera, beside the GT: the projected spheres overlap but the boxes are disjoint (the
    # windows that once sent the hopeless-pair test's index out of range)
    out += [
        Estimate(1, 1, 2, 0.3, rot(90, [0, 1, 0]), [-25.6 + dx, -15.4 + dy, 100.0], 0.5)
        for dx, dy in ((22.0, 0.0), (24.0, 0.0), (0.0, 22.0))
    ]
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_vsd_equals_the_toolkit_definition_on_corners(ds, seed):
    """Windowed renders, the hopeless-pair skip and the GT cache give exactly the errors of the
    direct definition (full-image renders) on every pair, including VSD = 1 where nothing of the
    estimate can be drawn (behind the camera, box through the camera plane, outside the image)."""
    ests = _corner_estimates(seed)
    groups, pairs = build_groups(ds, ests, ds.targets(ALL))
    GT_RENDER_CACHE.clear()
    err, _ = compute_errors(ds, pairs, ("vsd",))
    want = np.array(
        [
            reference_vsd(
                ds, int(pairs.obj[p]), pairs.R_e[p], pairs.t_e[p], pairs.R_g[p], pairs.t_g[p], int(pairs.im[p])
            )
            for p in range(len(pairs))
        ]
    )
    assert len(pairs) == sum(sum(g[0] == e.obj_id for g in GT[e.im_id]) for e in ests)  # every (estimate, GT)
    np.testing.assert_array_equal(err["vsd"], want)
    assert (want < 1).any(axis=1).sum() >= 10 and (want < 0.5).any(axis=1).sum() >= 3  # not only VSD = 1
    behind = pairs.t_e[:, 2] <= 0
    assert (err["vsd"][behind] == 1.0).all()


def test_every_estimate_at_a_corner_scores_without_error(ds):
    """All kinds at once with many estimates per target (tied scores): scored, recalls in [0, 1]."""
    ests = [e for s in range(4) for e in _corner_estimates(10 + s, 80)]
    s = evaluate(ds, ests, None, errors=("vsd", "mssd", "mspd", "ad", "add", "adi"), progress=False)
    assert s["n_targets"] == 4 and s["n_estimates"] == 332 and s["n_estimates_scored"] == 4
    for k in ("bop19_average_recall", "add_s_0.1d", "add_0.1d", "adi_0.1d"):
        assert 0.0 <= s[k] <= 1.0


def _single(ds, est, errors=("vsd", "mssd", "mspd", "ad")):
    return evaluate(ds, [est], None, errors=errors, progress=False)


@pytest.mark.parametrize("t", [[0.0, 0.0, -400.0], [-15.0, 0.0, 10.0], [-15.0, 0.0, 0.0], [-15.0, 0.0, 5.0]])
def test_behind_or_through_the_camera_is_never_correct(ds, t):
    """Behind the camera, or with the model box through the camera plane (z 0..10 mm for a 20 mm box):
    the toolkit's renderer draws nothing (VSD 1), MSSD / ADD infinite (centres >= a diameter apart)."""
    R = GT[0][0][1]
    s = _single(ds, Estimate(1, 0, 1, 1.0, R, t, 0.5))
    assert s["per_object"]["1"]["AR_VSD"] == 0.0 and s["per_object"]["1"]["AR_MSSD"] == 0.0
    assert s["per_object"]["1"]["add_s_0.1d"] == 0.0


def test_ground_truth_far_and_near_is_exact_and_one_pixel_objects_score(ds):
    """The GT pose itself is correct everywhere (object 1 has two targets: recall 1/2); the same object
    20 m away (under one pixel) is scored (VSD 1: the spheres' projections do not overlap)."""
    o, R, t, _ = GT[0][0]
    s = _single(ds, Estimate(1, 0, o, 1.0, R, t, 0.5))
    assert s["per_object"]["1"]["AR"] == 0.5 and s["per_object"]["1"]["add_s_0.1d"] == 0.5
    assert s["recalls"]["vsd"] == [0.25] * 100  # 1 of the 4 targets at every tau and threshold
    far = _single(ds, Estimate(1, 0, o, 1.0, R, np.array(t) * 50.0, 0.5))
    assert far["per_object"]["1"]["AR"] == 0.0


def test_ties_duplicates_and_rows_outside_the_targets(ds):
    """Ties keep file order (the toolkit's stable sorted(..., reverse=True)); an exact duplicate is
    one more estimate (kept only within inst_count); rows of non-target images, objects or scenes
    change nothing."""
    o, R, t, _ = GT[0][0]
    good = Estimate(1, 0, o, 0.5, R, t, 0.5)
    bad = Estimate(1, 0, o, 0.5, R, np.add(t, [200.0, 0, 0]), 0.5)
    first_good = evaluate(ds, [good, bad], None, errors=("mssd",), progress=False)
    first_bad = evaluate(ds, [bad, good], None, errors=("mssd",), progress=False)
    # object 1 has two targets, only the one of image 0 is estimated
    assert first_good["per_object"]["1"]["AR_MSSD"] == 0.5 and first_bad["per_object"]["1"]["AR_MSSD"] == 0.0
    dup = evaluate(ds, [bad, bad, good], None, errors=("mssd",), progress=False)
    assert dup["per_object"]["1"]["AR_MSSD"] == 0.0 and dup["n_estimates_scored"] == 1
    noise = [
        Estimate(1, 2, 1, 1.0, np.eye(3), [0, 0, 400.0], 0.5),
        Estimate(1, 0, 3, 1.0, np.eye(3), t, 0.5),
        Estimate(7, 0, 1, 1.0, R, t, 0.5),
        Estimate(1, 99, 1, 1.0, R, t, 0.5),
    ]
    ests = _corner_estimates(3)
    base = evaluate(ds, ests, None, errors=("vsd", "mssd", "mspd", "ad"), progress=False)
    more = evaluate(ds, noise + ests + noise, None, errors=("vsd", "mssd", "mspd", "ad"), progress=False)
    for k in ("bop19_average_recall", "add_s_0.1d", "add_s_auc"):
        assert more[k] == base[k]


@pytest.mark.slow
def test_scores_are_the_same_for_any_number_of_workers(ds):
    ests = [e for s in range(3) for e in _corner_estimates(20 + s, 60)]
    one = evaluate(
        ds,
        ests,
        None,
        errors=("vsd", "mssd", "mspd", "ad", "add", "adi"),
        progress=False,
        workers=1,
        targets_filename=ALL,
    )
    assert one["n_estimates_scored"] == 189
    for n in (2, 3):
        GT_RENDER_CACHE.clear()
        other = evaluate(
            ds,
            ests,
            None,
            errors=("vsd", "mssd", "mspd", "ad", "add", "adi"),
            progress=False,
            workers=n,
            targets_filename=ALL,
        )
        assert other["workers"] == n
        for k in (
            "bop19_average_recall_vsd",
            "bop19_average_recall_mssd",
            "bop19_average_recall_mspd",
            "bop19_average_recall",
            "add_s_0.1d",
            "add_0.1d",
            "adi_0.1d",
            "add_s_auc",
        ):
            assert abs(other[k] - one[k]) <= 1e-12, k
        assert other["per_object"] == one["per_object"] and other["recalls"] == one["recalls"]
