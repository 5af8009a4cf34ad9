"""End-to-end BOP19 scoring: a synthetic dataset with hand-computed scores (no ../shared needed),
and the official toolkit's numbers on the real LM-O split in ../shared."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from bop_toolkit_adapter.cli import main as cli_main
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.eval.api import evaluate
from bop_toolkit_adapter.formats.submission import Estimate, write_csv

RZ180 = np.diag([-1.0, -1.0, 1.0])
K = [100.0, 0.0, 32.0, 0.0, 100.0, 24.0, 0.0, 0.0, 1.0]
EXTENTS = {1: (40.0, 30.0, 20.0), 2: (30.0, 20.0, 16.0)}


def _rot(deg, axis):
    from bop_toolkit_adapter.metrics.symmetries import axis_angle_matrix

    return axis_angle_matrix(math.radians(deg), axis)


GT = {  # im_id -> [(obj_id, R, t mm, visib_fract)]
    0: [
        (1, _rot(20, [1, 1, 0]), [-15.0, 0.0, 400.0], 0.9),
        (2, _rot(-30, [0, 1, 1]), [20.0, 5.0, 420.0], 0.8),
        (1, _rot(50, [0, 0, 1]), [5.0, -15.0, 450.0], 0.3),
    ],
    1: [(1, _rot(10, [0, 1, 0]), [0.0, 0.0, 380.0], 0.7)],
    2: [(1, np.eye(3), [0.0, 0.0, 400.0], 0.9)],
}
TARGETS = [(0, 1, 1), (0, 2, 1), (1, 1, 1)]  # (im_id, obj_id, inst_count); image 2 is not a target


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    import trimesh

    root = tmp_path_factory.mktemp("bop") / "synth"
    scene = root / "test" / "000001"
    (scene / "depth").mkdir(parents=True)
    (root / "models_eval").mkdir()
    info = {}
    for obj_id, ext in EXTENTS.items():
        mesh = trimesh.creation.box(extents=ext)
        mesh.export(root / "models_eval" / f"obj_{obj_id:06d}.ply", encoding="binary")
        info[str(obj_id)] = {"diameter": float(np.linalg.norm(ext))}
    # object 2: 180 deg about z is a symmetry (a box)
    info["2"]["symmetries_discrete"] = [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]
    (root / "models_eval" / "models_info.json").write_text(json.dumps(info))
    (root / "dataset_params.json").write_text(
        json.dumps({"obj_ids": [1, 2], "im_size": [64, 48], "vsd_delta_mm": 15, "symmetric_obj_ids": [2]})
    )
    cam, gt, gti = {}, {}, {}
    import imageio.v3 as iio

    for im_id, insts in GT.items():
        cam[str(im_id)] = {"cam_K": K, "depth_scale": 1.0}
        gt[str(im_id)] = [
            {"obj_id": o, "cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": list(t)} for o, R, t, _ in insts
        ]
        gti[str(im_id)] = [{"visib_fract": v} for *_, v in insts]
        iio.imwrite(scene / "depth" / f"{im_id:06d}.png", np.zeros((48, 64), np.uint16))  # no measurements
    (scene / "scene_camera.json").write_text(json.dumps(cam))
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    (scene / "scene_gt_info.json").write_text(json.dumps(gti))
    (root / "test_targets_bop19.json").write_text(
        json.dumps([{"scene_id": 1, "im_id": i, "obj_id": o, "inst_count": n} for i, o, n in TARGETS])
    )
    return BopDataset("synth", root.parent)


def _gt_est(im_id, k, score=1.0, R=None, dt=(0.0, 0.0, 0.0), obj_id=None, time=0.5):
    o, Rg, t, _ = GT[im_id][k]
    return Estimate(1, im_id, obj_id or o, score, Rg if R is None else R, np.add(t, dt), time)


def test_ground_truth_scores_one(synth, tmp_path):
    ests = [_gt_est(0, 0), _gt_est(0, 1), _gt_est(1, 0, time=1.5)]
    s = evaluate(synth, ests, tmp_path, progress=False)
    for k in (
        "bop19_average_recall_vsd",
        "bop19_average_recall_mssd",
        "bop19_average_recall_mspd",
        "bop19_average_recall",
        "add_s_0.1d",
        "add_s_auc",
    ):
        assert s[k] == 1.0, k
    assert s["bop19_average_time_per_image"] == 1.0 and s["n_targets"] == 3
    assert s["per_object"]["1"]["n_targets"] == 2 and s["per_object"]["2"]["AR"] == 1.0
    saved = json.loads((tmp_path / "scores_bop19.json").read_text())
    assert saved["bop19_average_recall"] == 1.0 and set(saved["per_object"]) == {"1", "2"}
    md = (tmp_path / "summary.md").read_text()
    assert "| AR_VSD | AR_MSSD | AR_MSPD | AR |" in md and "| 2 |  | 1 | 1.0000 |" in md
    assert (tmp_path / "per_object_recall.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # atomic: no temp files left


def test_selection_duplicates_missing_and_non_targets(synth):
    ests = [
        # image 0, object 1: a wrong pose with the higher score hides the exact GT (inst_count 1)
        _gt_est(0, 0, score=0.9, dt=(150.0, 0.0, 0.0)),
        _gt_est(0, 0, score=0.5),
        # image 0, object 2: the symmetric twin of the GT pose (180 deg about its z axis)
        _gt_est(0, 1, R=GT[0][1][1] @ RZ180),
        # image 1, object 1: missing. Ignored: a non-target object, a non-target image, another scene
        _gt_est(1, 0, obj_id=2),
        _gt_est(2, 0),
        Estimate(7, 0, 1, 1.0, np.eye(3), [0, 0, 400.0], 0.5),
    ]
    s = evaluate(synth, ests, None, progress=False)
    third = 1.0 / 3.0
    assert s["n_estimates"] == 6 and s["n_estimates_scored"] == 2
    for k in (
        "bop19_average_recall_vsd",
        "bop19_average_recall_mssd",
        "bop19_average_recall_mspd",
        "bop19_average_recall",
        "add_s_0.1d",
    ):
        assert s[k] == pytest.approx(third, abs=1e-12), k
    assert s["recalls"]["mssd"] == [pytest.approx(third)] * 10 and len(s["recalls"]["vsd"]) == 100
    assert s["per_object"]["1"]["AR"] == 0.0 and s["per_object"]["2"]["AR"] == 1.0
    assert s["per_object"]["2"]["add_s_0.1d"] == 1.0  # ADI for the symmetric object: 0 mm
    # with the symmetric twin scored by ADD (object 2 treated as asymmetric) it fails
    s_add = evaluate(synth, ests, None, errors=("add",), progress=False)
    assert s_add["add_0.1d"] == 0.0


def test_ties_in_score_keep_file_order_and_thresholds(synth):
    d1 = float(np.linalg.norm(EXTENTS[1]))
    # first estimate (in file order) of a score tie is kept: 3 mm off along x -> MSSD = ADD = 3 mm
    ests = [_gt_est(1, 0, score=0.7, dt=(3.0, 0.0, 0.0)), _gt_est(1, 0, score=0.7)]
    s = evaluate(synth, ests, None, errors=("mssd", "mspd", "ad"), progress=False)
    # MSSD / diameter = 3 / 53.85 = 0.0557: wrong at 0.05 only -> 9 of 10 thresholds, 1 of 3 targets
    assert 3.0 / d1 > 0.05 and 3.0 / d1 < 0.1
    assert s["recalls"]["mssd"] == [0.0] + [pytest.approx(1 / 3)] * 9
    # MSPD: 3 mm at z = 380 mm with f = 100 px -> 0.79 px (x 640 / 64 = 7.9 px): wrong at 5 px only
    assert s["recalls"]["mspd"] == [0.0] + [pytest.approx(1 / 3)] * 9
    assert s["add_s_0.1d"] == pytest.approx(1 / 3)
    assert s["per_object"]["1"]["add_s_auc"] == pytest.approx(0.5 * (1 - 3.0 / 100.0), abs=1e-3)
    swapped = evaluate(synth, ests[::-1], None, errors=("mssd",), progress=False)
    assert swapped["recalls"]["mssd"] == [pytest.approx(1 / 3)] * 10


def test_eval_command(synth, tmp_path, capsys):
    csv = write_csv(tmp_path / "gtcopy_synth-test.csv", [_gt_est(0, 0), _gt_est(0, 1), _gt_est(1, 0)])
    out = tmp_path / "out"
    rc = cli_main(
        [
            "eval",
            "--dataset",
            "synth",
            "--bop-path",
            str(synth.bop_path),
            "--results",
            str(csv),
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "bop19_average_recall: 1.0000" in capsys.readouterr().out
    assert json.loads((out / "scores_bop19.json").read_text())["method"] == "gtcopy"
    # a row whose obj_id is not an object of the dataset: the toolkit's check accepts it and its eval
    # ignores it; eval does the same (one warning, the rows counted), `check` still refuses the file
    foreign = tmp_path / "foreign_synth-test.csv"
    foreign.write_text(csv.read_text() + csv.read_text().splitlines()[1].replace(",1,1.0,", ",9,1.0,", 1) + "\n")
    out_f = tmp_path / "out_foreign"
    capsys.readouterr()
    args = ["--dataset", "synth", "--bop-path", str(synth.bop_path)]
    rc = cli_main(["eval", *args, "--results", str(foreign), "--out", str(out_f), "--no-progress"])
    cap = capsys.readouterr()
    assert rc == 0 and "bop19_average_recall: 1.0000" in cap.out
    assert "1 row(s) with obj_id 9 not an object of dataset 'synth': ignored" in cap.err
    scores = json.loads((out_f / "scores_bop19.json").read_text())
    assert (scores["n_estimates"], scores["n_estimates_scored"], scores["n_estimates_foreign_obj"]) == (4, 3, 1)
    assert scores["foreign_obj_ids"] == {"9": 1}
    assert "1 rows of obj_ids not in the dataset (9) ignored" in (out_f / "summary.md").read_text()
    assert cli_main(["check", str(foreign), "--dataset", "synth", "--bop-path", str(synth.bop_path)]) == 1
    assert "foreign_synth-test.csv:5: error [obj_id]" in capsys.readouterr().err
    bad = tmp_path / "bad_synth-test.csv"
    bad.write_text(csv.read_text().replace("1,0,1,1.0,", "1,0,1,nan,", 1))
    assert ",nan," in bad.read_text()
    before = (out / "scores_bop19.json").read_bytes()
    capsys.readouterr()
    # a CSV that fails the check: exit 1 (as run and check), the line named, the outputs untouched
    rc = cli_main(["eval", *args, "--results", str(bad), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "bad_synth-test.csv:2: error [score]" in err and "not scored" in err
    assert (out / "scores_bop19.json").read_bytes() == before


@pytest.mark.slow
def test_eval_refuses_a_file_name_that_breaks_the_contract(synth, tmp_path, capsys):
    """The leaderboard parses METHOD_DATASET-SPLIT.csv: a name that is not of that form, or names
    another dataset or split than the one scored, is refused as ``check`` refuses it (exit 2, one
    line, nothing written); ``--allow-name-mismatch`` scores it with the warning on stderr."""
    rows = [_gt_est(0, 0), _gt_est(0, 1), _gt_est(1, 0)]
    cases = {
        "gtcopy_synth-test.csv": [],
        "my_method_synth-test.csv": ["is not METHOD_DATASET-SPLIT.csv"],
        "results.csv": ["is not METHOD_DATASET-SPLIT.csv"],
        "gtcopy_lmo-test.csv": ["names dataset 'lmo'"],
        "gtcopy_synth-val.csv": ["names split 'val'"],
        "gtcopy_lmo-val.csv": ["dataset 'lmo'", "split 'val'"],
    }
    for name, want in cases.items():
        csv = write_csv(tmp_path / name, rows, check_name=False)
        out = tmp_path / f"o-{name}"
        base = ["eval", "--dataset", "synth", "--bop-path", str(synth.bop_path), "--results", str(csv)]
        base += ["--out", str(out), "--no-progress", "--workers", "1", "--errors", "mssd"]
        capsys.readouterr()
        rc = cli_main(base)
        err = capsys.readouterr().err
        if not want:
            assert rc == 0 and "warning:" not in err, (name, err)
            continue
        assert rc == 2, (name, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and want[0] in lines[0], (name, err)
        assert "--allow-name-mismatch" in lines[0] and name in lines[0]
        assert not (out / "scores_bop19.json").exists()
        rc = cli_main(base + ["--allow-name-mismatch"])
        err = capsys.readouterr().err
        assert rc == 0 and (out / "scores_bop19.json").is_file(), (name, err)
        assert [w for w in want if w not in err] == [] and "warning:" in err, (name, err)


def test_eval_help_documents_the_name_override(capsys):
    with pytest.raises(SystemExit):
        cli_main(["eval", "--help"])
    assert "--allow-name-mismatch" in " ".join(capsys.readouterr().out.split())


# ---------------------------------------------------------------------------------------------
# The official toolkit's scores on the real LM-O split (../shared).
# ---------------------------------------------------------------------------------------------

KEYS = {
    "bop19_average_recall_vsd": "AR_VSD",
    "bop19_average_recall_mssd": "AR_MSSD",
    "bop19_average_recall_mspd": "AR_MSPD",
    "bop19_average_recall": "AR",
    "add_s_0.1d": "ADD(-S)_0.1d_recall",
    "add_0.1d": "ADD_0.1d_recall",
    "adi_0.1d": "ADI_0.1d_recall",
}
PER_OBJECT = {
    "AR_VSD": "AR_VSD",
    "AR_MSSD": "AR_MSSD",
    "AR_MSPD": "AR_MSPD",
    "AR": "AR",
    "add_s_0.1d": "ADD(-S)_0.1d",
    "add_0.1d": "ADD_0.1d",
    "adi_0.1d": "ADI_0.1d",
}
# the error functions (evaluate(errors=...)) each score needs: a score of our output is compared
# whenever its errors were computed, and must then be there
NEEDS = {
    "bop19_average_recall_vsd": {"vsd"},
    "bop19_average_recall_mssd": {"mssd"},
    "bop19_average_recall_mspd": {"mspd"},
    "bop19_average_recall": {"vsd", "mssd", "mspd"},
    "add_s_0.1d": {"ad"},
    "add_0.1d": {"add"},
    "adi_0.1d": {"adi"},
}
PER_OBJECT_POOLED = {  # per-object score -> its pooled key (for NEEDS)
    "AR_VSD": "bop19_average_recall_vsd",
    "AR_MSSD": "bop19_average_recall_mssd",
    "AR_MSPD": "bop19_average_recall_mspd",
    "AR": "bop19_average_recall",
    "add_s_0.1d": "add_s_0.1d",
    "add_0.1d": "add_0.1d",
    "adi_0.1d": "adi_0.1d",
}
# pooled AR terms: the contract is 2e-4; measured since the scorer reproduces the toolkit renderer's 1/256-px
# vertex snapping and 16-bit depth buffer: at most 7.0e-5 (test-megapose, 5 net (tau, threshold) flips of a
# few single pixels), 0 on six of the nine CSVs
AR_TOL = 1e-4
RECALL_TOL = 1e-6  # MSSD / MSPD (also per object) and the 0.1d recalls: exact formulas, any difference is a bug
# per object, one VSD (tau, threshold) flip weighs 1 / (100 x ~90 targets) = 1.1e-4: a few flipped pixels
# are allowed there (measured: up to 5.6e-4 on test-megapose, 0 on six CSVs; 1.04e-3 before the renders
# reproduced the toolkit's), never in MSSD / MSPD / ADD
PER_OBJECT_VSD_TOL = 1e-3
FULL = ("vsd", "mssd", "mspd", "ad", "add", "adi")
# The suite must stay fast on 2 cores (measured, 2 workers: VSD 5-15 s per CSV, exact ADI on near-GT
# poses of the 18-23k-vertex models about 0.1 s per pair and object): every CSV in MSSD and MSPD;
# VSD on the GT, MegaPose and the three fuzz CSVs; ADD everywhere but MegaPose; ADD(-S) where the
# symmetric objects matter (sym, MegaPose, fuzz-edge, fuzz-dense); ADI on fuzz-dense (random poses:
# most pairs are decided by the bounding-sphere bound). benchmarks/scorer_agreement.py scores all
# nine fully (results/scorer_agreement.md), as does BOP_ONEVIEWALL_FULL_EVAL_TEST=1 here.
ERRORS = {
    "test-gt_lmo-test.csv": ("vsd", "mssd", "mspd", "add"),
    "test-megapose_lmo-test.csv": ("vsd", "mssd", "mspd", "ad"),
    "test-small_lmo-test.csv": ("mssd", "mspd", "add"),
    "test-sym_lmo-test.csv": ("mssd", "mspd", "ad", "add"),
    "test-large_lmo-test.csv": ("mssd", "mspd", "add"),
    "test-mix_lmo-test.csv": ("mssd", "mspd", "add"),
    "fuzz-edge_lmo-test.csv": ("vsd", "mssd", "mspd", "ad", "add"),
    "fuzz-dense_lmo-test.csv": FULL,
    "fuzz-rot_lmo-test.csv": ("vsd", "mssd", "mspd", "add"),
}
ALL = list(ERRORS)


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL)
def test_matches_the_official_toolkit(lmo_dataset, lmo_bop_path, name):
    """Ours against the toolkit's scores in ../shared (fails, never skips, when ../shared is there):
    pooled AR terms to 1e-4 (the contract: 2e-4), per-object VSD to 1e-3, 0.1d recalls to 1e-6, pooled and
    per object; run with 2 workers (the split by image is part of what is checked)."""
    expected = json.loads((lmo_bop_path / "results" / "expected_bop_toolkit_scores.json").read_text())["results"]
    assert set(expected) == set(ALL)  # a new reference CSV must be added here
    expected = expected[name]
    errors = FULL if os.environ.get("BOP_ONEVIEWALL_FULL_EVAL_TEST") == "1" else ERRORS[name]
    s = evaluate(lmo_dataset, lmo_bop_path / "results" / name, None, errors=errors, progress=False, workers=2)
    want_keys = [k for k in KEYS if NEEDS[k] <= set(errors)]  # the scores these error functions give
    assert [k for k in want_keys if k not in s] == [], f"{name}: scores missing from our output"
    for ours in want_keys:
        tol = AR_TOL if ours.startswith("bop19") else RECALL_TOL
        assert abs(s[ours] - expected[KEYS[ours]]) <= tol, (ours, s[ours], expected[KEYS[ours]])
    assert len(want_keys) >= 3  # every CSV gets MSSD, MSPD and an ADD recall at least
    assert s["bop19_average_time_per_image"] == pytest.approx(expected["average_time_per_image"], rel=1e-12)
    per = expected["per_object"]
    compared = 0
    for ours, theirs in PER_OBJECT.items():
        if not NEEDS[PER_OBJECT_POOLED[ours]] <= set(errors):
            continue
        assert set(per[theirs]) <= set(s["per_object"]), (name, ours, sorted(per[theirs]), sorted(s["per_object"]))
        for o, want in per[theirs].items():
            assert ours in s["per_object"][o], (name, o, ours)
            tol = PER_OBJECT_VSD_TOL if ours in ("AR_VSD", "AR") else RECALL_TOL
            assert abs(s["per_object"][o][ours] - want) <= tol, (o, ours, s["per_object"][o][ours], want)
            compared += 1
    # every object of the toolkit's table, for every score computed (LM-O scene 2 has 8 objects)
    n_terms = sum(NEEDS[PER_OBJECT_POOLED[k]] <= set(errors) for k in PER_OBJECT)
    assert compared == sum(len(per[PER_OBJECT[k]]) for k in PER_OBJECT if NEEDS[PER_OBJECT_POOLED[k]] <= set(errors))
    assert compared >= 8 * n_terms >= 8 * 3, (name, compared, n_terms)
    if name == "test-gt_lmo-test.csv":
        assert all(s[k] == 1.0 for k in want_keys) and "bop19_average_recall" in want_keys


def test_best_of_k_oracle(synth):
    """The oracle (eval/oracle.py) ranks each target's estimates by the bundled scorer's own errors:
    the GT poses get quality 1, a pose off by more than half a diameter 0, and the oracle's AR is
    the AR of the CSV holding only each target's best estimate."""
    from bop_toolkit_adapter.eval.oracle import estimate_quality, oracle_scores

    far = (35.0, 0.0, 0.0)  # mm: 0.65 of object 1's diameter (53.9 mm), 8.75 px x 10 at 640 px
    ests = [
        _gt_est(0, 0, score=0.9, dt=far),  # wrong, ranked first
        _gt_est(0, 0, score=0.5),  # right, ranked second
        _gt_est(0, 1, score=0.7),
        _gt_est(1, 0, score=0.8, dt=(0.0, 0.0, 4.0)),  # 4 mm off in depth: right at most thresholds
        _gt_est(1, 0, score=0.6, dt=far),
        _gt_est(2, 0, score=0.9),  # image 2 is no target
    ]
    q = estimate_quality(synth, ests, "test_targets_bop19.json")
    assert q[1] == 1.0 and q[2] == 1.0 and q[0] == 0.0 and q[4] == 0.0 and math.isnan(q[5])
    assert 0.5 < q[3] < 1.0
    as_run, best, q2 = oracle_scores(synth, ests, "test_targets_bop19.json")
    assert np.array_equal(q, q2, equal_nan=True)
    only_best = evaluate(synth, [ests[1], ests[2], ests[3]], progress=False)
    assert best["bop19_average_recall"] == only_best["bop19_average_recall"]
    # as run, target (0, 1) keeps the wrong estimate: the selection loses one target of three at every threshold
    assert as_run["bop19_average_recall"] == pytest.approx(best["bop19_average_recall"] - 1.0 / 3.0)
