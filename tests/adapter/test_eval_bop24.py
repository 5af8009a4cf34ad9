"""BOP 2024 6D-detection scorer: the official toolkit's numbers on ../shared (fail, not skip, when
the data is there), and hand-derived values on the generated mini-split (a fresh machine)."""

from __future__ import annotations

import doctest
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.eval.bop24 import SCORE_KEYS, add_arguments, evaluate_bop24, main_bop24
from bop_toolkit_adapter.errors import BopInputError
from bop_toolkit_adapter.metrics import detection as detection_metrics
from bop_toolkit_adapter.metrics.detection import average_precision, cap_per_image, detection_ap
from bop_toolkit_adapter.formats.submission import Estimate, write_csv

MAP_KEYS = ("bop24_mAP", "bop24_mAP_mssd", "bop24_mAP_mssd_mm", "bop24_mAP_mspd", "bop25_mAP", "bop25_mAP_mm")


def levels_upto(k: int, n: int) -> int:
    """Recall levels i / 100 (i = 0..100) not above recall k / n, in exact integer arithmetic."""
    return (100 * k) // n + 1


# ---------------------------------------------------------------------------------------------
# the official toolkit on ../shared
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_matches_the_official_toolkit(shared_dir):
    bop = shared_dir / "data" / "bop"
    expected_path = bop / "results" / "expected_bop24_toolkit_scores.json"
    assert expected_path.is_file(), f"{expected_path} missing although ../shared is present"
    expected = json.loads(expected_path.read_text())["results"]
    assert len(expected) == 3
    ds = BopDataset("lmo", bop)
    for name, d in expected.items():
        got = evaluate_bop24(ds, bop / "results" / name)
        for k in SCORE_KEYS:
            assert got[k] == pytest.approx(d["scores"][k], abs=1e-6), (name, k)


@pytest.mark.slow
def test_matches_the_official_toolkit_on_adversarial_csvs(shared_dir, tmp_path):
    """The 100 cap through ties, GTs under 10 % visible, errors exactly on the mm thresholds, estimates
    of absent objects and of non-target images (tests/bop24_fuzz.py; the toolkit's scores recorded)."""
    from bop24_fuzz import write_all

    data = Path(__file__).resolve().parents[1] / "data"
    expected = json.loads((data / "bop24_fuzz_toolkit_scores.json").read_text())["results"]
    ds = BopDataset("lmo", shared_dir / "data" / "bop")
    paths = write_all(ds, tmp_path)
    assert sorted(p.name for p in paths) == sorted(expected)
    for p in paths:
        got = evaluate_bop24(ds, p)
        for k in SCORE_KEYS:
            assert got[k] == pytest.approx(expected[p.name][k], abs=1e-6), (p.name, k)


# ---------------------------------------------------------------------------------------------
# mini-split: hand-derived values
# ---------------------------------------------------------------------------------------------


@pytest.fixture()
def mini(mini_split, tmp_path):
    """A private copy of the mini-split with a BOP24 targets file (every test image)."""
    root = tmp_path / "bop"
    shutil.copytree(mini_split.root, root / "mini")
    ds = BopDataset("mini", root)
    targets = [{"scene_id": s, "im_id": i} for s in ds.scene_ids for i in ds.scene(s).im_ids]
    (root / "mini" / "test_targets_bop24.json").write_text(json.dumps(targets))
    return BopDataset("mini", root)


def _all_gts(ds):
    return [(s, i, g) for s in ds.scene_ids for i in ds.scene(s).im_ids for g in ds.scene(s).gt[i]]


def _gt_estimates(ds, score=1.0, keep=lambda s, i, g: True, shift_mm=(0.0, 0.0, 0.0)):
    return [
        Estimate(s, i, g.obj_id, score, g.R, g.t + np.asarray(shift_mm), 0.25)
        for s, i, g in _all_gts(ds)
        if keep(s, i, g)
    ]


def _positives(ds):
    n = {}
    for _, _, g in _all_gts(ds):
        if g.visib_fract >= 0.1:
            n[g.obj_id] = n.get(g.obj_id, 0) + 1
    return n


def test_gt_csv_gives_map_one_and_the_toolkit_keys(mini, tmp_path):
    ests = _gt_estimates(mini)
    csv = write_csv(tmp_path / "gt_mini-test.csv", ests)
    s = evaluate_bop24(mini, csv, tmp_path / "out")
    for k in MAP_KEYS:
        assert s[k] == 1.0, k
    assert s["bop24_average_time_per_image"] == pytest.approx(0.25)
    written = json.loads((tmp_path / "out" / "scores_bop24.json").read_text())
    assert sorted(written) == sorted(SCORE_KEYS)  # exactly the toolkit's keys
    assert written["bop24_mAP"] == 1.0


def test_half_of_the_instances(mini):
    n = _positives(mini)
    seen: dict[int, int] = {}

    def keep(s, i, g):  # the first n // 2 positives of every object
        if g.visib_fract < 0.1:
            return False
        seen[g.obj_id] = seen.get(g.obj_id, 0) + 1
        return seen[g.obj_id] <= n[g.obj_id] // 2

    s = evaluate_bop24(mini, _gt_estimates(mini, keep=keep))
    # precision 1 up to recall k / n, nothing beyond: AP = (levels <= k / n) / 101
    expected = np.mean([levels_upto(c // 2, c) / 101 for c in n.values()])
    for k in MAP_KEYS:
        assert s[k] == pytest.approx(expected, abs=1e-12), k
    assert expected < 0.6


def test_false_positive_ranked_first(mini):
    n = _positives(mini)
    obj = max(n, key=n.get)
    s0, i0, g0 = next((s, i, g) for s, i, g in _all_gts(mini) if g.obj_id == obj)
    far = Estimate(s0, i0, obj, 2.0, g0.R, g0.t + np.array([500.0, 0.0, 0.0]), 0.25)  # wrong, best-scored
    s = evaluate_bop24(mini, [far] + _gt_estimates(mini, score=0.5))
    # obj: precisions 0, 1/2, 2/3, ..., n/(n+1) at recalls 0, 1/n, ..., 1: every level gets n/(n+1)
    expected = (len(n) - 1 + n[obj] / (n[obj] + 1)) / len(n)
    for k in MAP_KEYS:
        assert s[k] == pytest.approx(expected, abs=1e-12), k
    # ranked last it costs nothing (the interpolated precision never sees it)
    far.score = 0.1
    assert evaluate_bop24(mini, [far] + _gt_estimates(mini, score=0.5))["bop24_mAP"] == 1.0


def test_estimates_of_absent_objects_and_other_images_are_not_scored(mini):
    s0, i0 = mini.scene_ids[0], mini.scene(mini.scene_ids[0]).im_ids[0]
    present = {g.obj_id for g in mini.scene(s0).gt[i0]}
    absent = [o for o in mini.params.obj_ids if o not in present]
    extra = [Estimate(s0, 999, 1, 5.0, np.eye(3), [0, 0, 500.0], 0.25)]  # not a target image
    if absent:  # the toolkit computes no error for an object without GT in the image: not an FP
        extra.append(Estimate(s0, i0, absent[0], 5.0, np.eye(3), [0, 0, 500.0], 0.25))
    # an obj_id not of the dataset: ignored as the toolkit ignores it, counted (and warned about)
    extra.append(Estimate(s0, i0, 99, 5.0, np.eye(3), [0, 0, 500.0], 0.25))
    s = evaluate_bop24(mini, extra + _gt_estimates(mini, score=0.5))
    assert s["bop24_mAP"] == 1.0
    assert s["n_estimates_scored"] == len(_gt_estimates(mini))
    assert s["n_estimates_foreign_obj"] == 1 and s["foreign_obj_ids"] == {"99": 1}


@pytest.mark.slow
def test_at_most_100_estimates_per_image(mini):
    n = _positives(mini)
    assert all(c == 8 for c in n.values()) and len(n) == 4  # the mini-split: one of each object per image
    s0 = mini.scene_ids[0]
    i0 = mini.scene(s0).im_ids[0]
    gts0 = mini.scene(s0).gt[i0]
    assert sorted(g.obj_id for g in gts0) == [1, 2, 3, 4]
    ests = _gt_estimates(mini, score=0.9)
    for e in ests:  # image i0: object 4's estimate is the lowest-scored GT estimate of the image
        if (e.scene_id, e.im_id) == (s0, i0):
            e.score = 0.5 if e.obj_id == 4 else 0.8

    def junk(count):  # best-scored, far away (never correct) estimates of object 3 in image i0
        return [Estimate(s0, i0, 3, 3.0, np.eye(3), [0, 0, 9000.0 + j], 0.25) for j in range(count)]

    # 96 junk + 4 GT estimates = 100: all kept. Object 3: 96 FPs, then its 8 TPs -> AP 8 / 104
    full = evaluate_bop24(mini, junk(96) + ests)
    assert full["n_estimates_kept"] == len(ests) + 96
    assert full["bop24_mAP_mssd"] == pytest.approx((3 + 8 / 104) / 4, abs=1e-12)
    # one more: the image's 101st (lowest-scored) estimate, object 4's, is cut -> AP_4 = 88 / 101
    cut = evaluate_bop24(mini, junk(97) + ests)
    assert cut["n_estimates_kept"] == len(ests) + 96
    assert cut["per_object"]["mssd"]["4"] == pytest.approx(levels_upto(7, 8) / 101) == 88 / 101
    assert cut["bop24_mAP_mssd"] == pytest.approx((2 + 8 / 105 + 88 / 101) / 4, abs=1e-12)
    assert cut["bop24_mAP_mspd"] == pytest.approx((2 + 8 / 105 + 88 / 101) / 4, abs=1e-12)
    # the cap is a parameter (the toolkit uses 200 for xyzibd)
    assert evaluate_bop24(mini, junk(97) + ests, max_estimates_per_image=200)["per_object"]["mssd"]["4"] == 1.0


@pytest.mark.slow
def test_objects_under_visib_min_are_ignored(mini, tmp_path):
    # make every instance of object 3 less than 10 % visible, and one instance of object 4
    s0 = mini.scene_ids[0]
    info_path = mini.scene(s0).dir / "scene_gt_info.json"
    gt = json.loads((mini.scene(s0).dir / "scene_gt.json").read_text())
    info = json.loads(info_path.read_text())
    hidden4 = None
    for im, insts in gt.items():
        for j, d in enumerate(insts):
            if d["obj_id"] == 3:
                info[im][j]["visib_fract"] = 0.05
            elif d["obj_id"] == 4 and hidden4 is None:
                info[im][j]["visib_fract"] = 0.09
                hidden4 = (int(im), j)
    info_path.write_text(json.dumps(info))
    ds = BopDataset("mini", mini.bop_path)
    assert hidden4 is not None
    n = _positives(ds)
    assert 3 not in n
    # the GT CSV: estimates of the hidden instances match them and are ignored (not FPs)
    assert evaluate_bop24(ds, _gt_estimates(ds))["bop24_mAP"] == 1.0
    # no estimate for them at all: they are no positives, nothing is missed
    vis_only = _gt_estimates(ds, keep=lambda s, i, g: g.visib_fract >= 0.1)
    s = evaluate_bop24(ds, vis_only)
    assert s["bop24_mAP"] == 1.0 and "3" not in s["per_object"]["mssd"]
    assert s["n_positives"]["3"] == 0
    # junk estimates of object 3 cost nothing: object 3 is left out of the mean
    g3 = next((s_, i, g) for s_, i, g in _all_gts(ds) if g.obj_id == 3)
    junk = Estimate(g3[0], g3[1], 3, 9.0, np.eye(3), [0, 0, 3000.0], 0.25)
    assert evaluate_bop24(ds, [junk] + vis_only)["bop24_mAP"] == 1.0
    # but an unmatched estimate of object 4 is an FP, ranked first: AP_4 = n4 / (n4 + 1)
    im4, j4 = hidden4
    g4 = ds.scene(s0).gt[im4][j4]
    fp4 = Estimate(s0, im4, 4, 9.0, g4.R, g4.t + np.array([0.0, 400.0, 0.0]), 0.25)
    s = evaluate_bop24(ds, [fp4] + vis_only)
    assert s["bop24_mAP_mssd"] == pytest.approx((len(n) - 1 + n[4] / (n[4] + 1)) / len(n), abs=1e-12)


def test_mm_thresholds_and_diameter_thresholds(mini):
    # a 5 mm shift of the asymmetric objects 3 and 4: MSSD = 5 mm exactly, correct at 6..20 mm
    # (8 of the 10 mm thresholds) and at the diameter fractions above 5 / diameter
    n = _positives(mini)
    ests = [e for e in _gt_estimates(mini, shift_mm=(5.0, 0.0, 0.0)) if e.obj_id in (3, 4)]
    ests += [e for e in _gt_estimates(mini) if e.obj_id not in (3, 4)]
    s = evaluate_bop24(mini, ests)
    assert s["per_object"]["mssd_mm"]["3"] == pytest.approx(0.8) and s["per_object"]["mssd_mm"]["4"] == 0.8
    assert s["bop24_mAP_mssd_mm"] == pytest.approx((len(n) - 2 + 1.6) / len(n))
    for o in (3, 4):
        frac = np.mean(np.arange(0.05, 0.51, 0.05) > 5.0 / mini.models_info[o].diameter)
        assert s["per_object"]["mssd"][str(o)] == pytest.approx(frac)


def test_ap_definition_and_cap_order():
    # COCO 101-point interpolation: precision 1 to recall 0.5, then 2/3 to recall 1
    rec, pre = np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])
    assert average_precision(rec, pre) == pytest.approx((51 * 1.0 + 50 * 2 / 3) / 101)
    assert average_precision(np.zeros(0), np.zeros(0)) == 0.0
    # ties keep file order: the TP listed first is counted first
    assert detection_ap(np.array([0.5, 0.5]), np.array([True, False]), np.array([False, False]), 1) == 1.0
    assert detection_ap(np.array([0.5, 0.5]), np.array([False, True]), np.array([False, False]), 1) == 0.5
    # ignored estimates vanish from the curve
    assert detection_ap(np.array([0.9, 0.5]), np.array([False, True]), np.array([True, False]), 1) == 1.0
    assert cap_per_image([(1, 1)] * 3 + [(1, 2)], [0.2, 0.9, 0.2, 0.1], 2) == [1, 0, 3]


def test_cli_and_bad_input(mini, tmp_path, capsys):
    csv = write_csv(tmp_path / "gt_mini-test.csv", _gt_estimates(mini))
    import argparse

    args = add_arguments(argparse.ArgumentParser()).parse_args(
        ["--dataset", "mini", "--bop-path", str(mini.bop_path), "--results", str(csv), "--out", str(tmp_path / "o")]
    )
    assert main_bop24(args) == 0
    assert "bop24_mAP: 1.000000" in capsys.readouterr().out
    # the hook for ``bop-oneviewall eval --task bop24``: eval's namespace, its BOP19 targets default
    hook = argparse.Namespace(
        dataset="mini",
        bop_path=str(mini.bop_path),
        results=str(csv),
        out=str(tmp_path / "h"),
        split="test",
        targets="test_targets_bop19.json",
        device=None,
    )
    assert main_bop24(hook) == 0 and (tmp_path / "h" / "scores_bop24.json").is_file()
    ests = _gt_estimates(mini)
    ests[1].time = ests[0].time + 0.5
    ests[1].scene_id, ests[1].im_id = ests[0].scene_id, ests[0].im_id
    with pytest.raises(BopInputError, match="time differs"):
        evaluate_bop24(mini, ests)
    with pytest.raises(BopInputError, match="targets file not found"):
        evaluate_bop24(mini, _gt_estimates(mini), targets_filename="nope.json")


def test_nothing_scored_exits_1_and_writes_nothing(mini, tmp_path, capsys):
    """A valid CSV none of whose estimates is in an image of the targets (another image id): exit 1,
    the reason on stderr, nothing written (the BOP19 command's rule, test_eval_integrity)."""
    import argparse

    s = mini.scene_ids[0]
    csv = write_csv(
        tmp_path / "x" / "none_mini-test.csv", [Estimate(s, 99999, 1, 1.0, np.eye(3), np.array([0, 0, 500.0]), 0.5)]
    )
    out = tmp_path / "o"
    args = add_arguments(argparse.ArgumentParser()).parse_args(
        ["--dataset", "mini", "--bop-path", str(mini.bop_path), "--results", str(csv), "--out", str(out)]
    )
    assert main_bop24(args) == 1
    err = capsys.readouterr().err
    assert "nothing scored: none of the 1 estimates" in err and "in an image of test_targets_bop24.json" in err
    assert not out.exists() or not any(out.iterdir())


def test_eval_cli_task_bop24(mini, tmp_path, capsys):
    """``bop-oneviewall eval --task bop24`` scores the detection task and writes scores_bop24.json."""
    from bop_toolkit_adapter.cli import main as cli_main

    ests = _gt_estimates(mini, keep=lambda s, i, g: g.visib_fract >= 0.1 and g.obj_id != 1)
    csv = write_csv(tmp_path / "gt_mini-test.csv", ests)
    rc = cli_main(
        [
            "eval",
            "--task",
            "bop24",
            "--dataset",
            "mini",
            "--bop-path",
            str(mini.bop_path),
            "--results",
            str(csv),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 0
    written = json.loads((tmp_path / "o" / "scores_bop24.json").read_text())
    n_obj = len(_positives(mini))
    # object 1 has no estimate (AP 0), every other object is found exactly (AP 1)
    assert written["bop24_mAP"] == pytest.approx((n_obj - 1) / n_obj, abs=1e-12)
    assert not (tmp_path / "o" / "scores_bop19.json").exists()


def test_docstring_examples():
    res = doctest.testmod(detection_metrics)
    assert res.attempted >= 5 and res.failed == 0


def test_pointwise_mssd_is_mssd(mini):
    """The toolkit-order MSSD equals the fast one up to rounding (symmetric objects included)."""
    import torch

    from bop_toolkit_adapter.eval.bop24 import mssd_pointwise
    from bop_toolkit_adapter.metrics import errors as perr
    from bop_toolkit_adapter.metrics.symmetries import symmetry_transformations

    rng = np.random.default_rng(0)
    for obj_id in (1, 2, 3):
        pts = torch.as_tensor(mini.model(obj_id, eval_models=True).vertices, dtype=torch.float64)
        sR, st = symmetry_transformations(mini.models_info[obj_id], 0.01)
        q = torch.as_tensor(rng.normal(size=(6, 4)))
        q = q / q.norm(dim=1, keepdim=True)
        w, x, y, z = q.T
        R = torch.stack(
            [
                1 - 2 * (y * y + z * z),
                2 * (x * y - w * z),
                2 * (x * z + w * y),
                2 * (x * y + w * z),
                1 - 2 * (x * x + z * z),
                2 * (y * z - w * x),
                2 * (x * z - w * y),
                2 * (y * z + w * x),
                1 - 2 * (x * x + y * y),
            ],
            1,
        ).reshape(6, 3, 3)
        t = torch.as_tensor(rng.normal(0, 20, (6, 3))) + torch.tensor([0.0, 0.0, 600.0])
        Rg, tg = R.roll(1, 0), t.roll(1, 0)
        a = mssd_pointwise(R, t, Rg, tg, pts, sR, st)
        b = perr.mssd(R, t, Rg, tg, pts, sR, st)
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-9) and (a > 0).all()
