"""One path from a CSV to the scores: the ``eval`` command (BOP19 and ``--task bop24``) and the eval
driver all score through ``eval.evaluation.evaluate_run`` (its scorer step is spied on here), with
the options each asks for, and ``evaluate_run`` called directly writes the scores the command
publishes. On the generated mini-split with a CSV of the GT poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bop_toolkit_adapter.cli import main as cli_main
from bop_toolkit_adapter.eval import driver as eval_driver
from bop_toolkit_adapter.eval import evaluation
from bop_toolkit_adapter.eval.api import EvalOptions, EvalReport, evaluate_run
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.formats.submission import Estimate, write_csv


@pytest.fixture
def gt(mini_split, tmp_path, monkeypatch):
    ds = BopDataset("mini", mini_split.bop_path)
    ests = []
    for tg in ds.targets():
        for g in [g for g in ds.scene(tg.scene_id).gt.get(tg.im_id, []) if g.obj_id == tg.obj_id][: tg.inst_count]:
            ests.append(Estimate(tg.scene_id, tg.im_id, g.obj_id, 1.0, g.R, g.t + np.zeros(3), 0.5))
    csv = write_csv(tmp_path / "gt_mini-test.csv", ests)
    calls = []
    real = evaluation._score

    def spy(dataset, csv_path, out_dir, options):
        calls.append(options)
        return real(dataset, csv_path, out_dir, options)

    monkeypatch.setattr(evaluation, "_score", spy)
    return type("Gt", (), {"ds": ds, "bop": mini_split.bop_path, "csv": csv, "calls": calls, "tmp": tmp_path})()


def _eval(gt, out, *extra):
    argv = ["eval", "--dataset", "mini", "--bop-path", str(gt.bop), "--results", str(gt.csv), "--out", str(out)]
    return cli_main([*argv, "--no-progress", "--workers", "1", *extra])


def test_the_eval_command_and_evaluate_run_give_the_same_scores(gt):
    assert _eval(gt, gt.tmp / "cli") == 0
    (opts,) = gt.calls
    assert (opts.task, opts.targets, opts.workers, opts.check_csv, opts.report) == (
        "bop19",
        "test_targets_bop19.json",
        1,
        True,
        None,
    )
    direct = gt.tmp / "direct"
    direct.mkdir()
    res = evaluate_run(gt.ds, gt.csv, direct, EvalOptions(workers=1))
    assert res.status == 0 and res.scored and res.scores["bop19_average_recall_mspd"] == 1.0
    keys = ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd", "add_s_0.1d")
    published = json.loads((gt.tmp / "cli" / "scores_bop19.json").read_text())
    assert {k: published[k] for k in keys} == {k: res.scores[k] for k in keys}
    assert not (direct / "eval.md").exists() and not (direct / "overlays").exists()  # only when asked


@pytest.mark.slow  # two commands end to end (BOP24 scoring; the driver with VSD, overlays, eval.md)
def test_bop24_and_the_driver_take_the_same_path(gt):
    targets24 = gt.tmp / "targets_bop24.json"  # the mini-split has no test_targets_bop24.json
    targets24.write_text(
        json.dumps([{"scene_id": s, "im_id": i} for s, i in sorted({(t.scene_id, t.im_id) for t in gt.ds.targets()})])
    )
    assert _eval(gt, gt.tmp / "b24", "--task", "bop24", "--targets", str(targets24)) == 0
    argv = ["--dataset", "mini", "--bop-path", str(gt.bop), "--detections", "gt", "--results", str(gt.csv)]
    assert eval_driver.main([*argv, "--out", str(gt.tmp / "drv"), "--overlays", "1"]) == 0
    b24, drv = gt.calls
    assert (b24.task, b24.targets, b24.check_csv) == ("bop24", str(targets24), True)
    assert json.loads((gt.tmp / "b24" / "scores_bop24.json").read_text())["bop24_mAP"] == pytest.approx(1.0)
    assert (drv.task, drv.overlays, drv.check_csv, type(drv.report)) == ("bop19", 1, False, EvalReport)
    assert "gt_mini-test.csv" in (gt.tmp / "drv" / "eval.md").read_text()
    assert len(list((gt.tmp / "drv" / "overlays").iterdir())) == 1


def test_options_are_checked_and_a_csv_that_fails_is_status_1(gt, capsys):
    with pytest.raises(ValueError, match="EvalOptions.task: expected one of bop19, bop24, got 'bop23'"):
        EvalOptions(task="bop23")
    bad = gt.tmp / "bad_mini-test.csv"
    bad.write_text(gt.csv.read_text().replace(",1.0,", ",nan,", 1))
    res = evaluate_run(gt.ds, bad, gt.tmp, EvalOptions(check_csv=True, workers=1))
    assert (res.status, res.scores, res.csv_problems) == (1, None, 1) and gt.calls == []
    assert "1 problem(s) in the results file" in capsys.readouterr().err
