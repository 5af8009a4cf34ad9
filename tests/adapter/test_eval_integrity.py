"""``eval`` with the integrity of ``run``: one eval per ``--out`` (a second is refused
naming the first, the lock of a killed one is taken over), the outputs published as one set (all or
none), SIGTERM with ``--workers 2`` ends the workers and leaves no file that looks final, exit
status 130 / 1 / 2 as ``run``.

The evals run on the generated mini-split (no ../shared) with a CSV of the GT poses. Where a second
process is the point, the eval runs in a subprocess whose error stage waits for a "go" file after
writing one "started-<pid>" file per worker (a patched ``compute_errors``), so the test acts while
the workers are known to be running, without sleeping on a guess.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bop_toolkit_adapter.eval import driver as eval_driver
from bop_toolkit_adapter.cli import main as cli_main
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter.eval.publish import STAGING_PREFIX, Staging
from bop_toolkit_adapter.formats.submission import Estimate, write_csv

REPO = Path(__file__).resolve().parents[2]
FINAL_NAMES = ("scores_bop19.json", "summary.md", "per_object_recall.png")

#: an eval whose error stage (in each worker, or in-process with --workers 1) announces itself and
#: waits for EVAL_TEST_DIR/go before computing
SLOW_EVAL = """
import os, sys, time, pathlib
from bop_toolkit_adapter.eval import parallel
real = parallel.compute_errors
def slow(*a, **k):
    d = pathlib.Path(os.environ["EVAL_TEST_DIR"])
    (d / f"started-{os.getpid()}").write_text(str(os.getppid()))
    while not (d / "go").exists():
        time.sleep(0.05)
    return real(*a, **k)
parallel.compute_errors = slow
from bop_toolkit_adapter.cli import main
sys.exit(main(sys.argv[1:]))
"""


def gt_csv(ds: BopDataset, path: Path, shift_mm: float = 0.0) -> Path:
    """A CSV of the GT poses of every target instance (``shift_mm`` added to t_x)."""
    ests = []
    for tg in ds.targets():
        for g in [g for g in ds.scene(tg.scene_id).gt.get(tg.im_id, []) if g.obj_id == tg.obj_id][: tg.inst_count]:
            ests.append(Estimate(tg.scene_id, tg.im_id, g.obj_id, 1.0, g.R, g.t + np.array([shift_mm, 0, 0]), 0.5))
    return write_csv(path, ests)


@pytest.fixture
def ev(mini_split, tmp_path):
    ds = BopDataset("mini", mini_split.bop_path)
    ns = type(
        "Ev",
        (),
        {
            "ds": ds,
            "bop": mini_split.bop_path,
            "a": gt_csv(ds, tmp_path / "a" / "gta_mini-test.csv"),
            "b": gt_csv(ds, tmp_path / "b" / "gtb_mini-test.csv", shift_mm=5.0),
            "out": tmp_path / "out",
            "sig": tmp_path / "sig",
            "procs": [],
        },
    )()
    yield ns
    for proc in ns.procs:  # a failed test must not leave its eval waiting
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def eval_args(ev, csv, *extra, workers=1):
    return [
        "eval",
        "--dataset",
        "mini",
        "--bop-path",
        str(ev.bop),
        "--results",
        str(csv),
        "--out",
        str(ev.out),
        "--no-progress",
        "--workers",
        str(workers),
        "--errors",
        "mssd,mspd",
        *extra,
    ]


def start_slow(ev, csv, workers: int) -> subprocess.Popen:
    ev.sig.mkdir(exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(REPO), "EVAL_TEST_DIR": str(ev.sig)}
    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_EVAL, *eval_args(ev, csv, workers=workers)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ev.procs.append(proc)
    return proc


def wait_started(ev, proc, n: int, timeout: float = 120.0) -> list[int]:
    """The pids of the ``n`` error-stage processes once they all run (the lock is held by then)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        pids = [int(p.name.split("-")[1]) for p in ev.sig.glob("started-*")]
        if len(pids) >= n:
            return pids
        if proc.poll() is not None:
            pytest.fail(f"the eval ended early: {proc.returncode}\n{proc.stderr.read()}")
        time.sleep(0.1)
    proc.kill()
    pytest.fail("the eval's workers did not start")


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def gone_soon(pids, timeout: float = 10.0) -> list[int]:
    t0 = time.time()
    while time.time() - t0 < timeout and any(alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


def final_looking(out: Path) -> list[str]:
    """Files in ``out`` other than the lock: what a reader could take for results."""
    return sorted(p.name for p in out.iterdir()) if out.is_dir() else []


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="the worker processes are looked up in /proc (Linux)")
def test_sigterm_with_two_workers_ends_them_and_leaves_no_final_file(ev):
    proc = start_slow(ev, ev.a, workers=2)
    workers = wait_started(ev, proc, 2)
    assert proc.pid not in workers  # two forked workers, not the main process
    assert all(int((ev.sig / f"started-{p}").read_text()) == proc.pid for p in workers)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted: nothing was written to" in err and "Traceback" not in err
    assert gone_soon(workers) == [], "orphaned eval workers"
    assert final_looking(ev.out) == []  # no scores, no summary, no plot, no temporary PNG, no staging folder


@pytest.mark.slow
def test_second_eval_into_one_out_is_refused_naming_the_first(ev, capsys):
    """A runs (held in its error stage); B into the same --out is refused at once naming A (exit 2);
    A then publishes its complete set; B afterwards replaces it with its own complete set."""
    proc = start_slow(ev, ev.a, workers=1)
    wait_started(ev, proc, 1)
    rc = cli_main(eval_args(ev, ev.b))
    err = capsys.readouterr().err
    assert rc == 2 and "another eval is writing these outputs" in err and f"pid {proc.pid}" in err, err
    assert len(err.strip().splitlines()) == 1
    # the eval driver (make eval --results) shares the lock
    argv = ["--dataset", "mini", "--bop-path", str(ev.bop), "--detections", "gt", "--results", str(ev.b)]
    assert eval_driver.main([*argv, "--out", str(ev.out), "--overlays", "0"]) == 2
    assert "another eval is writing these outputs" in capsys.readouterr().err
    (ev.sig / "go").write_text("")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    a_scores = json.loads((ev.out / "scores_bop19.json").read_text())
    assert a_scores["results_file"] == str(ev.a) and "gta_mini-test.csv" in (ev.out / "summary.md").read_text()
    assert final_looking(ev.out) == sorted(FINAL_NAMES)  # the lock file is removed, no staging folder left
    assert cli_main(eval_args(ev, ev.b)) == 0
    scores = json.loads((ev.out / "scores_bop19.json").read_text())
    assert scores["results_file"] == str(ev.b) and "gtb_mini-test.csv" in (ev.out / "summary.md").read_text()
    # B's poses are 5 mm off: B's scores, not A's
    assert scores["bop19_average_recall_mspd"] < a_scores["bop19_average_recall_mspd"] == 1.0


@pytest.mark.slow
def test_lock_and_staging_of_a_killed_eval_are_taken_over(ev, capsys):
    proc = start_slow(ev, ev.a, workers=2)
    workers = wait_started(ev, proc, 2)
    staged = list(ev.out.glob(f"{STAGING_PREFIX}*"))
    assert len(staged) == 1 and (ev.out / "eval.lock").is_file()
    proc.kill()  # kill -9: no handler runs
    proc.communicate(timeout=60)
    assert gone_soon(workers) == [], "the workers outlived their killed parent"
    assert cli_main(eval_args(ev, ev.b)) == 0
    cap = capsys.readouterr()
    assert "took over a stale lock" in cap.out and f"pid {proc.pid}" in cap.out
    assert final_looking(ev.out) == sorted(FINAL_NAMES)


@pytest.mark.slow
def test_failed_publish_step_leaves_the_previous_set(ev, monkeypatch):
    """An error while the set is written (here: the plot) publishes nothing: the previous set stays,
    whole, and no temporary file is left."""
    assert cli_main(eval_args(ev, ev.a)) == 0
    before = {n: (ev.out / n).read_bytes() for n in FINAL_NAMES}
    from bop_toolkit_adapter.eval import report

    def broken_plot(scores, path):
        Path(path).write_bytes(b"")  # a 0-byte file under the final name, in the staging folder
        raise KeyboardInterrupt  # as Ctrl-C in the middle of savefig

    monkeypatch.setattr(report, "plot_per_object", broken_plot)
    assert cli_main(eval_args(ev, ev.b)) == 130
    assert {n: (ev.out / n).read_bytes() for n in FINAL_NAMES} == before
    assert final_looking(ev.out) == sorted(FINAL_NAMES)


def test_nothing_scored_exits_1_and_writes_nothing(ev, tmp_path, capsys):
    """A valid CSV none of whose estimates is of a target (another image id): exit 1, nothing written."""
    ests = [Estimate(1, 99, 1, 1.0, np.eye(3), np.array([0.0, 0.0, 500.0]), 0.5)]
    csv = write_csv(tmp_path / "x" / "none_mini-test.csv", ests)
    assert cli_main(eval_args(ev, csv)) == 1
    assert "nothing scored" in capsys.readouterr().err
    assert final_looking(ev.out) == []


def test_unusable_out_is_exit_2(ev, capsys):
    ev.out.write_text("a file")
    assert cli_main(eval_args(ev, ev.a)) == 2
    err = capsys.readouterr().err
    assert "--out must be a folder" in err and len(err.strip().splitlines()) == 1


def test_publish_replaces_a_folder_and_removes_stale_outputs(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "overlays").mkdir()
    (out / "overlays" / "old.png").write_bytes(b"old")
    (out / "errors_per_estimate.md").write_text("an earlier eval's table")
    (out / "keep.txt").write_text("not an eval output")
    st = Staging(out)
    (st.path("overlays")).mkdir()
    (st.path("overlays") / "new.png").write_bytes(b"new")
    st.path("eval.md").write_text("new")
    st.publish(stale=("errors_per_estimate.md", "overlays", "eval.md"))
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["new.png"]
    assert sorted(p.name for p in out.iterdir()) == ["eval.md", "keep.txt", "overlays"]


@pytest.mark.slow
def test_eval_driver_refuses_a_results_file_named_for_another_dataset(ev, tmp_path, capsys):
    import shutil

    other = tmp_path / "c" / "gta_lmo-test.csv"
    other.parent.mkdir()
    shutil.copy(ev.a, other)
    argv = ["--dataset", "mini", "--bop-path", str(ev.bop), "--detections", "gt", "--results", str(other)]
    argv += ["--out", str(ev.out)]
    assert eval_driver.main([*argv, "--overlays", "0"]) == 2
    err = capsys.readouterr().err
    assert "names dataset 'lmo'" in err and "--allow-name-mismatch" in err and len(err.strip().splitlines()) == 1
    assert final_looking(ev.out) == []
    assert eval_driver.main([*argv, "--overlays", "0", "--allow-name-mismatch"]) == 0
    assert {"scores_bop19.json", "eval.md", "summary.md"} <= set(final_looking(ev.out))
    assert not any(n.startswith(".") or n.endswith(".lock") for n in final_looking(ev.out))
