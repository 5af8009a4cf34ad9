"""``make regress``: the pipeline on the generated mini-split, AR compared with a recorded baseline."""

from __future__ import annotations

import json

import pytest

from bop_toolkit_adapter import regress


def _res(ar, per):
    return {"AR": ar, "AR_VSD": ar, "AR_MSSD": ar, "AR_MSPD": ar, "add_s_0.1d": ar, "per_object": per}


def test_compare_reports_drop_and_where():
    base = {"suites": {"mini": _res(0.60, {"1": 0.7, "2": 0.5, "3": 0.6})}}
    assert regress.compare({"mini": _res(0.59, {"1": 0.7, "2": 0.5, "3": 0.57})}, base, 0.02) == []
    fails = regress.compare({"mini": _res(0.50, {"1": 0.7, "2": 0.2, "3": 0.55})}, base, 0.02)
    assert len(fails) == 1
    msg = fails[0]
    assert msg.startswith("mini: AR dropped by 0.1000 (baseline 0.6000, now 0.5000, tolerance 0.02)")
    # objects sorted by their drop, largest first; unchanged objects not listed
    assert msg.endswith("where: obj 2: 0.500 -> 0.200 (-0.300); obj 3: 0.600 -> 0.550 (-0.050)")
    assert regress.compare({"other": _res(0.0, {})}, base, 0.02) == []  # no baseline for it: no failure


@pytest.mark.slow
def test_regress_update_then_check(tmp_path, monkeypatch, capsys):
    """One real run (mini suite, lightweight mode): --update records it; a check against that baseline
    passes; a baseline 0.1 AR higher fails with the drop."""
    import torch

    torch.set_num_threads(1)
    base = tmp_path / "baseline.json"
    work = tmp_path / "work"
    assert regress.main(["--suites", "mini", "--work", str(work), "--baseline", str(base), "--update"]) == 0
    data = json.loads(base.read_text())
    rec = data["suites"]["mini"]
    scores = json.loads((work / "mini" / "eval" / "scores_bop19.json").read_text())
    assert rec["AR"] == pytest.approx(scores["bop19_average_recall"]) and 0.0 <= rec["AR"] <= 1.0
    assert sorted(rec["per_object"]) == ["1", "2", "3", "4"]
    assert data["tolerance"] == regress.DEFAULT_TOLERANCE and "--update" in data["command"]
    csv_lines = (work / "mini" / "oneviewall_mini-test.csv").read_text().splitlines()
    assert len(csv_lines) > 20  # 32 targets, a few may be skipped or missed

    # the CI guard: the mini suite must not fall below the repository's recorded baseline (which is committed)
    assert regress.DEFAULT_BASELINE.is_file(), f"{regress.DEFAULT_BASELINE} is missing: the CI guard has no baseline"
    repo = json.loads(regress.DEFAULT_BASELINE.read_text())
    fails = regress.compare({"mini": rec}, repo, float(repo.get("tolerance", regress.DEFAULT_TOLERANCE)))
    assert fails == [], "\n".join(fails) + "\n(if deliberate: python -m bop_toolkit_adapter.regress --update)"

    # the check path of main, on the recorded result (the pipeline's determinism is tested in test_run)
    recorded = json.loads(json.dumps(rec))
    monkeypatch.setattr(regress, "measure", lambda suite, work_dir, log=print: dict(recorded))
    monkeypatch.setattr(
        regress,
        "available_suites",
        lambda work_dir, names=None, log=print: [regress.Suite("mini", "mini", work, "", "auto")],
    )
    capsys.readouterr()
    assert regress.main(["--suites", "mini", "--baseline", str(base)]) == 0
    assert "ok mini: AR" in capsys.readouterr().out
    data["suites"]["mini"]["AR"] = rec["AR"] + 0.1
    base.write_text(json.dumps(data))
    assert regress.main(["--suites", "mini", "--baseline", str(base)]) == 1
    err = capsys.readouterr().err
    assert "REGRESSION mini: AR dropped by 0.1000" in err
    assert regress.main(["--suites", "mini", "--baseline", str(tmp_path / "none.json")]) == 2


def test_repository_baseline_is_well_formed():
    """results/regression_baseline.json (what make regress compares with) names its suites and tolerance."""
    assert regress.DEFAULT_BASELINE.is_file(), (
        f"{regress.DEFAULT_BASELINE} is missing (make regress has nothing to guard)"
    )
    data = json.loads(regress.DEFAULT_BASELINE.read_text())
    assert 0 < data["tolerance"] < 0.2 and "mini" in data["suites"]
    for s in data["suites"].values():
        assert 0.0 <= s["AR"] <= 1.0 and s["per_object"]
