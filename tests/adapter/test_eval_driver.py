"""make eval's driver: input checks with download hints, target subsets, per-estimate errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bop_toolkit_adapter.eval import driver as eval_driver


def _args(tmp_path, **kw):
    argv = [
        "--dataset",
        "lmo",
        "--bop-path",
        str(tmp_path),
        "--detections",
        str(tmp_path / "none.json"),
        "--out",
        str(tmp_path / "out"),
    ]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return eval_driver.build_parser().parse_args(argv)


def test_missing_dataset_and_detections_say_how_to_get_them(tmp_path, capsys):
    probs = eval_driver.check_inputs(_args(tmp_path))
    assert len(probs) == 2
    assert "https://bop.felk.cvut.cz/datasets/" in probs[0] and "lmo_models.zip" in probs[0]
    assert "cnos-fastsam_lmo-test" in probs[1] and "DETECTIONS=" in probs[1] and "DETECTIONS=gt" in probs[1]
    rc = eval_driver.main(
        ["--dataset", "lmo", "--bop-path", str(tmp_path), "--detections", "gt", "--out", str(tmp_path / "out")]
    )
    assert rc == 2 and "dataset 'lmo' not found" in capsys.readouterr().err


@pytest.mark.shared
def test_targets_subset_and_errors_of_gt_poses(lmo_dataset, lmo_bop_path, tmp_path):
    p = eval_driver.write_targets_subset(lmo_dataset, "3", None, tmp_path / "t.json")
    sub = json.loads(p.read_text())
    assert {d["im_id"] for d in sub} == {3} and len(sub) == 8
    assert eval_driver.write_targets_subset(lmo_dataset, None, None, tmp_path / "u.json") is None
    # the GT CSV's rows of image 3, plus one estimate shifted by 20 mm
    lines = (lmo_bop_path / "results" / "test-gt_lmo-test.csv").read_text().splitlines()
    rows = [lines[0]] + [ln for ln in lines[1:] if ln.split(",")[1] == "3"]
    f = rows[1].split(",")
    t = np.array(f[5].split(), float) + [20.0, 0, 0]
    rows.append(",".join(f[:5] + [" ".join(repr(float(v)) for v in t), f[6]]))
    csv = tmp_path / "x_lmo-test.csv"
    csv.write_text("\n".join(rows) + "\n")
    errs = eval_driver.per_estimate_errors(lmo_dataset, csv)
    assert len(errs) == 9
    for r in errs[:8]:
        assert r["re_deg"] < 0.6 and r["te_mm"] < 1e-6 and r["add_mm"] < 1.0 and r["correct_0.1d"]
    assert errs[8]["te_mm"] == pytest.approx(20.0) and errs[8]["add_mm"] == pytest.approx(20.0, abs=0.5)
    md = eval_driver.errors_markdown(errs, "t")
    assert md.count("| yes |") == 8 + (errs[8]["correct_0.1d"])


@pytest.mark.slow
def test_eval_does_not_score_a_run_that_estimated_nothing(mini_split, tmp_path, capsys):
    """Every image unusable (NaN in cam_K): the run's CSV is empty, so eval exits 1 and scores nothing."""
    import shutil

    bop = tmp_path / "bop"
    shutil.copytree(mini_split.root, bop / "mini")
    path = bop / "mini" / "test" / "000001" / "scene_camera.json"
    cam = json.loads(path.read_text())
    for v in cam.values():
        v["cam_K"][0] = float("nan")
    path.write_text(json.dumps(cam))
    rc = eval_driver.main(
        [
            "--dataset",
            "mini",
            "--bop-path",
            str(bop),
            "--detections",
            str(mini_split.detections),
            "--mode",
            "lightweight",
            "--quiet",
            "--out",
            str(tmp_path / "ev"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and "nothing was estimated" in err and "not scored" in err
    assert not (tmp_path / "ev" / "eval.md").exists()
