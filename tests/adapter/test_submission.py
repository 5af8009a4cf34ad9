"""BOP19 CSV writer / reader / validator and the ``check`` command."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bop_toolkit_adapter.cli import main as cli_main
from bop_toolkit_adapter.errors import BopInputError
from bop_toolkit_adapter.formats.submission import (
    HEADER,
    Estimate,
    average_time_per_image,
    parse_result_filename,
    read_csv,
    result_filename,
    validate_csv,
    write_csv,
)

ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
GOOD = "2,3,1,0.5,1 0 0 0 1 0 0 0 1,10 20 800,0.25"


def _est(im_id=3, obj_id=1, score=0.5, time=0.25, t=(10.0, 20.0, 800.0)):
    return Estimate(2, im_id, obj_id, score, ROT, np.array(t), time)


def _write(tmp_path, lines, name="m_lmo-test.csv"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_round_trip_is_exact_and_atomic(tmp_path):
    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    ests = [
        Estimate(2, 3, 1, 0.1 + 1e-17, R, np.array([1 / 3, -2.5e-7, 812.123456789012]), 0.123456789),
        Estimate(2, 3, 5, 0.9, ROT, [0, 0, 1000], 0.1234567891),
        _est(im_id=4, time=-1.0),
    ]
    path = write_csv(tmp_path / "my-method_lmo-test.csv", ests)
    text = path.read_text()
    assert text.startswith(HEADER + "\n") and text.endswith("\n") and text.count("\n") == 4
    assert [p.name for p in tmp_path.iterdir()] == ["my-method_lmo-test.csv"]  # no temp left behind
    back = read_csv(path)
    assert len(back) == 3
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert a.score == b.score and a.time == b.time
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)  # bit-exact
    assert text.splitlines()[2].split(",")[4] == "0.0 -1.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0"  # row-major
    probs = validate_csv(path, dataset="lmo")
    assert [(q.line, q.severity, q.field) for q in probs] == [(4, "warning", "time")]  # the negative time


def test_writer_refuses_bad_input(tmp_path):
    with pytest.raises(BopInputError, match="different times"):
        write_csv(tmp_path / "m_lmo-test.csv", [_est(time=0.2), _est(obj_id=5, time=0.3)])
    with pytest.raises(BopInputError, match="NaN or inf"):
        write_csv(tmp_path / "m_lmo-test.csv", [_est(t=(0, math.nan, 1))])
    with pytest.raises(BopInputError, match="no '_' in METHOD"):
        write_csv(tmp_path / "my_method_lmo-test.csv", [_est()])
    assert not list(tmp_path.iterdir())
    # times within the toolkit's 1e-3 s tolerance are one time
    write_csv(tmp_path / "m_lmo-test.csv", [_est(time=0.2), _est(obj_id=5, time=0.2009)])


def test_file_names():
    assert parse_result_filename("oneviewall_lmo-test.csv") == {
        "method": "oneviewall",
        "dataset": "lmo",
        "split": "test",
        "split_type": None,
        "id": None,
    }
    d = parse_result_filename("/x/cnos-fastsammegapose_tless-test-primesense_16ab01bd-f020.csv")
    assert (d["method"], d["dataset"], d["split"], d["split_type"], d["id"]) == (
        "cnos-fastsammegapose",
        "tless",
        "test",
        "primesense",
        "16ab01bd-f020",
    )
    for bad in ("one_view_lmo-test.csv", "oneviewall-lmo-test.csv", "oneviewall_lmo.csv", "oneviewall_lmo-test.txt"):
        with pytest.raises(BopInputError):
            parse_result_filename(bad)
    assert result_filename("one_view all", "lmo") == "one-view-all_lmo-test.csv"
    assert result_filename("x", "tless", "test", "primesense") == "x_tless-test-primesense.csv"


def test_average_time():
    assert average_time_per_image([_est(time=1.0), _est(obj_id=5, time=1.0), _est(im_id=4, time=2.0)]) == 1.5
    assert average_time_per_image([_est(time=1.0), _est(im_id=4, time=-1.0)]) == -1.0


BROKEN = {
    # name: (line content, expected message fragment, field)
    "fields": ("2,3,1,0.5,1 0 0 0 1 0 0 0 1,10 20 800", "expected 7 comma-separated fields", None),
    "int": ("2,x3,1,0.5,1 0 0 0 1 0 0 0 1,10 20 800,0.25", "im_id must be an integer", "im_id"),
    "number": ("2,3,1,0.5,1 0 0 0 1 0 0 0 a,10 20 800,0.25", "R holds a non-number", "R"),
    "count": ("2,3,1,0.5,1 0 0 0 1 0 0 0,10 20 800,0.25", "R must hold 9", "R"),
    "nan": ("2,3,1,nan,1 0 0 0 1 0 0 0 1,10 20 800,0.25", "score holds NaN or inf", "score"),
    "inf": ("2,3,1,0.5,1 0 0 0 1 0 0 0 1,10 inf 800,0.25", "t holds NaN or inf", "t"),
    "ortho": ("2,3,1,0.5,1 0.1 0 0 1 0 0 0 1,10 20 800,0.25", "not orthonormal", "R"),
    "reflection": ("2,3,1,0.5,-1 0 0 0 1 0 0 0 1,10 20 800,0.25", "reflection", "R"),
    "obj": ("2,3,7,0.5,1 0 0 0 1 0 0 0 1,10 20 800,0.25", "obj_id 7 is not an object", "obj_id"),
    "time": ("2,3,5,0.5,1 0 0 0 1 0 0 0 1,10 20 800,0.75", "differs from 0.25 s on line 2", "time"),
    "blank": ("", "blank line", None),
    "quoted": ('2,3,5,"0.5",1 0 0 0 1 0 0 0 1,10 20 800,0.25', "quoted", None),
}


@pytest.mark.parametrize("kind", sorted(BROKEN))
def test_validator_reports_each_problem_with_its_line(tmp_path, kind):
    line, fragment, fld = BROKEN[kind]
    path = _write(tmp_path, [HEADER, GOOD, line, "2,4,1,0.5,1 0 0 0 1 0 0 0 1,10 20 800,0.3"])
    probs = [p for p in validate_csv(path, dataset="lmo") if p.severity == "error"]
    assert len(probs) == 1, probs
    assert probs[0].line == 3 and fragment in probs[0].message and probs[0].field == fld
    assert probs[0].format(path).startswith(f"{path}:3: error")
    if kind not in ("obj", "time"):  # the reader (no dataset) fails on the same line
        with pytest.raises(BopInputError, match=r"m_lmo-test.csv:3: "):
            read_csv(path)


def test_validator_file_level_problems(tmp_path):
    assert "empty" in validate_csv(_write(tmp_path, [], "a_lmo-test.csv"))[0].message
    p = _write(tmp_path, [GOOD], "b_lmo-test.csv")
    (prob,) = validate_csv(p)
    assert prob.line == 1 and "missing header" in prob.message
    p = _write(tmp_path, [HEADER], "c_lmo-test.csv")
    assert "no estimates" in validate_csv(p)[0].message
    p = _write(tmp_path, [HEADER, GOOD], "bad_name_lmo-test.csv")
    (prob,) = validate_csv(p)
    assert prob.field == "file name" and prob.line is None
    p = _write(tmp_path, [HEADER, GOOD], "d_tless-test.csv")
    assert "expected 'lmo'" in validate_csv(p, dataset="lmo")[0].message
    # warnings do not invalidate: negative time, image outside the split, duplicated row
    p = _write(tmp_path, [HEADER, GOOD, GOOD, "2,9,1,0.5,1 0 0 0 1 0 0 0 1,10 20 800,-1"], "e_lmo-test.csv")
    probs = validate_csv(p, dataset="lmo", image_ids={(2, 3)})
    assert {(q.line, q.severity) for q in probs} == {(3, "warning"), (4, "warning")}
    assert sum("not in the split" in q.message for q in probs) == 1
    assert any("duplicate of line 2" in q.message for q in probs)


def test_check_command(tmp_path, capsys):
    good = _write(tmp_path, [HEADER, GOOD], "m_lmo-test.csv")
    assert cli_main(["check", str(good), "--dataset", "lmo"]) == 0
    assert "OK" in capsys.readouterr().out
    bad = _write(tmp_path, [HEADER, GOOD, BROKEN["nan"][0], BROKEN["time"][0]], "n_lmo-test.csv")
    assert cli_main(["check", str(bad), "--dataset", "lmo"]) == 1
    err = capsys.readouterr().err
    assert f"{bad}:3: error [score]" in err and f"{bad}:4: error [time]" in err and "INVALID" in err


@pytest.mark.slow
def test_check_accepts_the_real_submissions(lmo_bop_path, capsys):
    results = lmo_bop_path / "results"
    for csv in sorted(results.glob("*.csv")):
        rc = cli_main(["check", str(csv), "--dataset", "lmo", "--bop-path", str(lmo_bop_path)])
        assert rc == 0, capsys.readouterr()
    ests = read_csv(results / "test-megapose_lmo-test.csv")
    assert len(ests) == 817 and all(e.obj_id in (1, 5, 6, 8, 9, 10, 11, 12) for e in ests)
