"""Local workers (``--workers N``): same CSV at any width, a killed worker loses nothing, an image
failing on every try is a skip, Ctrl-C keeps the finished images; engine choice and flags.

Two tests run the real method in worker processes (``slow``: the same CSV with one and two workers,
and Ctrl-C on the command line); the bookkeeping tests (deaths, retries, pre-start, failures) run a
cheap deterministic fake estimator (:class:`FakePose`) in the same worker processes."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import inspect
import types
from pathlib import Path

import numpy as np
import pytest

from bop_toolkit_adapter import run as runmod
from bop_toolkit_adapter.cli import main
from bop_toolkit_adapter.formats.dataset import BopDataset
from bop_toolkit_adapter import engine as engine_mod
from bop_toolkit_adapter.engine import (
    Engine,
    EngineOptions,
    InProcessEngine,
    LocalEngine,
    make_engine,
)
from bop_toolkit_adapter.engine.book import EngineSummary, SceneQueue
from bop_toolkit_adapter.engine.worker import FAILED_PREFIX, check_paths
from bop_toolkit_adapter.errors import BopInputError
from bop_toolkit_adapter.references.provider import ReferenceProvider
from mini_runs import csv_rows, run_args

REPO = Path(__file__).resolve().parents[2]
N_IMAGES = 6  # of the mini-split's 8: enough for both workers to get several images


def cli_run(mini, out: Path, *extra) -> Path:
    rc = main(run_args(mini, out, N_IMAGES, *extra))
    assert rc == 0
    return out


class FakePose:
    """A cheap deterministic estimator (picklable, so it runs in worker processes as the real one
    does): R = I, t = the mask's pixel centroid and median depth, score from the mask's area. Its
    CSV depends only on the detections, so the bookkeeping tests compare runs without the method."""

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        v, u = np.nonzero(np.asarray(mask, bool))
        z = np.asarray(depth_mm)[v, u]
        t = np.array([u.mean(), v.mean(), float(np.median(z[z > 0])) if (z > 0).any() else 1000.0])
        return types.SimpleNamespace(R=np.eye(3), t=t, score=min(1.0, len(u) / 5000.0), n_hypotheses=1, timings={})


@pytest.fixture(scope="module")
def fake_clean(mini_split, tmp_path_factory):
    """The bookkeeping tests' reference: the fake estimator in the driver process."""
    out = tmp_path_factory.mktemp("fake1") / "oneviewall_mini-test.csv"
    _api_run(mini_split, out, FakePose(), InProcessEngine(threads=1, log=lambda *a: None))
    assert len(csv_rows(out)) >= 4 * N_IMAGES - 4
    return out


@pytest.fixture(scope="module")
def clean_run(mini_split, tmp_path_factory):
    """The reference of the real-method tests: ``--workers 1`` (in the driver process)."""
    out = cli_run(mini_split, tmp_path_factory.mktemp("w1") / "oneviewall_mini-test.csv", "--workers", "1")
    rows = csv_rows(out)
    assert len(rows) >= 4 * N_IMAGES - 4  # the mini-split has 4 targets per image
    return out


@pytest.mark.slow
def test_same_csv_with_one_and_two_workers(mini_split, clean_run, tmp_path):
    out = cli_run(mini_split, tmp_path / "oneviewall_mini-test.csv", "--workers", "2")
    assert csv_rows(out) == csv_rows(clean_run)
    summary = json.loads(out.with_name("oneviewall_mini-test_run.json").read_text())
    eng = summary["engine"]
    assert eng["name"] == "local" and eng["workers"] == 2 and eng["threads"] == 1 and eng["worker_deaths"] == 0
    assert eng["prestarted"] == 2  # started before the detections and references were loaded
    mem = eng["memory_mb"]
    assert len(mem) == 2 and sum(m["images"] for m in mem.values()) == N_IMAGES
    assert all(50 < m["peak_rss_mb"] < 4000 for m in mem.values())  # a torch process: 100s of MiB
    # the cache holds every image once
    keys = [
        tuple(json.loads(ln)[k] for k in ("scene_id", "im_id"))
        for ln in runmod.cache_path(out).read_text().splitlines()[1:]
    ]
    assert len(keys) == len(set(keys)) == N_IMAGES


class KillOnce:
    """Wraps an estimator (the fake); on ``im_id`` the first worker to get it is SIGKILLed (the
    marker file says it happened once), as the OOM killer would."""

    def __init__(self, inner, marker: str, im_id: int, always: bool = False):
        self.inner, self.marker, self.im_id, self.always = inner, marker, im_id, always

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        if self._hit(rgb):
            if self.always or not os.path.exists(self.marker):
                Path(self.marker).write_text(str(os.getpid()))
                os.kill(os.getpid(), signal.SIGKILL)
        return self.inner.estimate(reference, rgb, depth_mm, K, mask, bbox=bbox)

    def _hit(self, rgb) -> bool:
        return int(rgb[0, 0, 0]) == self.im_id  # the test marks the image by a pixel (see _mark)


def _api_run(mini, out, estimator, engine, dataset=None):
    """run.run as run_from_args does it for the CLI defaults (lightweight mode, seed 0)."""
    ds = dataset or BopDataset("mini", mini.bop_path)
    dets = runmod.load_detections_arg(str(mini.detections))
    tb = {}
    for t in ds.targets():
        tb.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    keys = runmod.select_images(tb, None, N_IMAGES)
    refs = ReferenceProvider("auto", ds, exclude_images=keys, bbox_sizes_px=runmod.bbox_sizes_by_object(dets, ds, keys))
    return runmod.run(
        ds,
        dets,
        refs,
        estimator,
        out,
        max_images=N_IMAGES,
        progress=False,
        seed=0,
        fingerprint={"mode": "lightweight"},
        log=lambda *a: None,
        engine=engine,
    )


class MarkedDataset(BopDataset):
    """The mini-split, with pixel (0, 0) of each RGB image's red channel tagging its im_id for KillOnce
    (the estimator never sees the key). The pixel is outside every mask, so results do not change."""

    def scene(self, scene_id):
        sc = super().scene(scene_id)
        if not getattr(sc, "_marked", False):
            rgb = sc.rgb

            def marked(im_id, _rgb=rgb):
                im = _rgb(im_id).copy()
                im[0, 0, 0] = im_id
                return im

            sc.rgb, sc._marked = marked, True
        return sc


@pytest.mark.slow
def test_killed_worker_loses_nothing(mini_split, fake_clean, tmp_path):
    marker = tmp_path / "killed"
    est = KillOnce(FakePose(), str(marker), im_id=2)
    engine = LocalEngine(2, threads=1, log=lambda *a: None)
    out = tmp_path / "k" / "oneviewall_mini-test.csv"
    res = _api_run(mini_split, out, est, engine, MarkedDataset("mini", mini_split.bop_path))
    assert marker.is_file() and int(marker.read_text()) in engine.pids  # a worker really was killed
    assert len(engine.pids) == 3  # two workers + the replacement
    assert csv_rows(out) == csv_rows(fake_clean)
    s = engine.summary
    assert s.worker_deaths == 1 and s.retried == 1 and s.failed == 0
    assert any("killed by SIGKILL" in e and "image 1/2" in e for e in s.events)
    keys = [
        tuple(json.loads(ln)[k] for k in ("scene_id", "im_id"))
        for ln in runmod.cache_path(out).read_text().splitlines()[1:]
    ]
    assert len(keys) == len(set(keys)) == N_IMAGES  # nothing lost, nothing duplicated
    assert res.n_images == N_IMAGES and not res.skips


@pytest.mark.slow
def test_prestarted_workers_take_the_run(mini_split, fake_clean, tmp_path):
    """engine.prestart (what the CLI does before loading detections and references): the run uses
    those processes (no new ones), gives the clean run's CSV, and ends them."""
    engine = LocalEngine(2, threads=1, log=lambda *a: None)
    engine.prestart(N_IMAGES)
    started = list(engine.pids)
    assert len(started) == 2 and engine.summary.extra["prestarted"] == 2
    out = tmp_path / "p" / "oneviewall_mini-test.csv"
    _api_run(mini_split, out, FakePose(), engine)
    engine.close()
    assert engine.pids == started  # the pre-started workers did the images
    assert csv_rows(out) == csv_rows(fake_clean)
    assert sum(m["images"] for m in engine.summary.memory_mb.values()) == N_IMAGES
    eng = json.loads(out.with_name("oneviewall_mini-test_run.json").read_text())["engine"]
    assert eng == engine.summary.to_dict() and list(eng)[:3] == ["name", "workers", "threads"]
    assert list(eng)[-1] == "prestarted" and eng["workers"] == 2
    assert not any(_alive(pid) for pid in started)


@pytest.mark.slow
def test_prestarted_worker_killed_before_the_spec_is_replaced(mini_split, fake_clean, tmp_path):
    engine = LocalEngine(2, threads=1, log=lambda *a: None)
    engine.prestart(N_IMAGES)
    os.kill(engine.pids[0], signal.SIGKILL)
    out = tmp_path / "pk" / "oneviewall_mini-test.csv"
    res = _api_run(mini_split, out, FakePose(), engine)
    assert len(engine.pids) == 3 and engine.summary.worker_deaths == 1  # replaced, nothing retried
    assert csv_rows(out) == csv_rows(fake_clean) and not res.skips


def test_prestarted_workers_end_when_no_image_needs_them(tmp_path):
    """A fully resumed run or an input error after prestart: close() ends the waiting workers at once."""
    engine = LocalEngine(3, threads=1, log=lambda *a: None)
    engine.prestart(2)  # capped by the images
    assert len(engine.pids) == 2
    engine.close()
    assert not any(_alive(pid) for pid in engine.pids)
    engine.close()  # twice is harmless


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie not yet reaped by its parent counts as ended
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.slow
def test_image_failing_every_try_is_reported_not_fatal(mini_split, fake_clean, tmp_path):
    marker = tmp_path / "killed"
    est = KillOnce(FakePose(), str(marker), im_id=1, always=True)
    engine = LocalEngine(2, threads=1, max_tries=2, log=lambda *a: None)
    out = tmp_path / "f" / "oneviewall_mini-test.csv"
    res = _api_run(mini_split, out, est, engine, MarkedDataset("mini", mini_split.bop_path))
    assert engine.summary.worker_deaths == 2 and engine.summary.failed == 1
    # every other image as in the clean run; image 1 has no row and is in _skips.md
    assert csv_rows(out) == [r for r in csv_rows(fake_clean) if not r.startswith("1,1,")]
    failed = [s for s in res.skips if s["im_id"] == 1]
    assert len(failed) == 1 and failed[0]["reason"].startswith(FAILED_PREFIX) and "SIGKILL" in failed[0]["reason"]
    md = out.with_name("oneviewall_mini-test_skips.md").read_text()
    assert "| 1 | 1 | - | worker failure" in md
    # not cached: a resumed run tries it again (and now it works)
    cached = {json.loads(ln)["im_id"] for ln in runmod.cache_path(out).read_text().splitlines()[1:]}
    assert 1 not in cached and len(cached) == N_IMAGES - 1
    _api_run(mini_split, out, FakePose(), InProcessEngine(threads=1, log=lambda *a: None))
    assert csv_rows(out) == csv_rows(fake_clean)


class Broken(Exception):
    """Not one of the estimator errors that process_image turns into a per-detection skip
    (BopInputError, RuntimeError, ...): it escapes the image, so the engine retries the image."""


class FailOn:
    """Raises on one image (an exception, not a crash)."""

    def __init__(self, inner):
        self.inner = inner

    def estimate(self, reference, rgb, depth_mm, K, mask, bbox=None):
        if int(rgb[0, 0, 0]) == 3:
            raise Broken("broken on purpose")
        return self.inner.estimate(reference, rgb, depth_mm, K, mask, bbox=bbox)


def test_in_process_exception_is_retried_then_a_skip(mini_split, fake_clean, tmp_path):
    est = FailOn(FakePose())
    engine = InProcessEngine(threads=1, max_tries=2, log=lambda *a: None)
    out = tmp_path / "oneviewall_mini-test.csv"
    res = _api_run(mini_split, out, est, engine, MarkedDataset("mini", mini_split.bop_path))
    assert csv_rows(out) == [r for r in csv_rows(fake_clean) if not r.startswith("1,3,")]
    (s,) = [s for s in res.skips if s["im_id"] == 3]
    assert "Broken: broken on purpose" in s["reason"] and engine.summary.retried == 1 and engine.summary.failed == 1


@pytest.mark.slow
def test_ctrl_c_stops_workers_and_keeps_finished_images(mini_split, clean_run, tmp_path):
    """The CLI in its own process group, SIGINT to the group (what a terminal's Ctrl-C does) once
    two images are cached; then the same command resumes to the clean run's CSV."""
    out = tmp_path / "oneviewall_mini-test.csv"
    cmd = [
        sys.executable,
        "-m",
        "bop_toolkit_adapter.cli",
        "run",
        "--dataset",
        "mini",
        "--bop-path",
        str(mini_split.bop_path),
        "--detections",
        str(mini_split.detections),
        "--references",
        "auto",
        "--mode",
        "lightweight",
        "--max-images",
        str(N_IMAGES),
        "--out",
        str(out),
        "--quiet",
        "--workers",
        "2",
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=_as_a_shell_starts_it,
    )
    cache = runmod.cache_path(out)
    t0 = time.monotonic()
    while (not cache.is_file() or len(cache.read_text().splitlines()) < 3) and time.monotonic() - t0 < 120:
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    text = proc.communicate(timeout=60)[0]
    assert proc.returncode == 130, text
    part = csv_rows(out)  # the images finished before Ctrl-C, as in the clean run
    assert len(part) >= 8 and set(part) < set(csv_rows(clean_run))
    assert json.loads(out.with_name("oneviewall_mini-test_run.json").read_text())["interrupted"] is True
    t0 = time.monotonic()  # no worker left behind (the group may take a moment to empty after the driver exits)
    while (left := _group(proc.pid)) and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert left == []
    assert subprocess.run(cmd, cwd=REPO, capture_output=True, timeout=300).returncode == 0
    assert csv_rows(out) == csv_rows(clean_run)


def _as_a_shell_starts_it() -> None:
    """In the child before exec: SIGINT and SIGTERM at their default dispositions, as a terminal's
    shell starts a command, whatever the test runner's process inherited or set (an ignored signal
    stays ignored across exec, and Python then installs no KeyboardInterrupt handler)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _group(pgid: int) -> list[str]:
    """Command lines of the live processes of process group ``pgid``."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and os.getpgid(int(d.name)) == pgid and "Z" not in (d / "stat").read_text().split()[2]:
                out.append((d / "cmdline").read_text().replace("\0", " "))
        except (OSError, IndexError):
            pass
    return out


def test_make_engine_defaults_and_errors(monkeypatch):
    from bop_toolkit_adapter.run import add_arguments

    monkeypatch.setattr(engine_mod, "available_cores", lambda: 5)  # any machine: a 5-core one
    parsed = add_arguments(__import__("argparse").ArgumentParser()).parse_args(
        ["--dataset", "d", "--detections", "gt", "--out", "m_d-test.csv"]
    )
    opts = EngineOptions.from_args(parsed)
    assert opts == EngineOptions()  # the parser's defaults are the options' defaults
    eng = make_engine(opts, n_images=100)
    assert isinstance(eng, LocalEngine) and eng.workers == 5 and eng.threads == 1  # default: every core
    assert make_engine(opts, n_images=3).workers == 3  # never more workers than images
    assert isinstance(make_engine(opts, n_images=1), InProcessEngine)  # one image: no pool
    monkeypatch.setattr(engine_mod, "available_cores", lambda: 1)
    assert isinstance(make_engine(opts, n_images=100), InProcessEngine)  # one core: in the driver process
    eng = make_engine(EngineOptions(workers=3, threads=2), n_images=2)
    assert isinstance(eng, LocalEngine) and eng.workers == 2 and eng.threads == 2
    with pytest.raises(BopInputError, match="--workers must be >= 1"):
        make_engine(EngineOptions(workers=0))
    with pytest.raises(BopInputError, match="--engine: expected one of local, ray, got 'dask'"):
        make_engine(EngineOptions(engine="dask"))
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(BopInputError, match=r"pip install -e '\.\[ray\]'"):
        make_engine(EngineOptions(engine="ray"))


def _engine_classes():
    from bop_toolkit_adapter.engine.ray_engine import RayEngine

    return [InProcessEngine, LocalEngine, RayEngine]


@pytest.mark.parametrize("cls", _engine_classes(), ids=lambda c: c.__name__)
def test_every_engine_satisfies_the_protocol(cls):
    """Each engine has every member of engine.base.Engine, with the protocol's parameters (names
    and order; extra trailing ones must have defaults): the driver can take any of them."""
    for name in ("prestart", "imap", "close"):
        want = list(inspect.signature(getattr(Engine, name)).parameters)
        got = inspect.signature(getattr(cls, name)).parameters
        assert list(got)[: len(want)] == want, (cls.__name__, name, list(got))
        extra = list(got.values())[len(want) :]
        assert all(p.default is not inspect.Parameter.empty for p in extra), (cls.__name__, name)
    assert isinstance(cls.name, str) and cls.name
    if cls is not _engine_classes()[2]:  # Ray needs ray installed to be built (test_ray_engine.py)
        eng = cls(1, log=lambda *a: None) if cls is LocalEngine else cls(threads=1, log=lambda *a: None)
        assert isinstance(eng, Engine) and isinstance(eng.summary, EngineSummary)
        eng.close()


def test_engine_summary_json_is_a_plain_record():
    s = EngineSummary("ray", 2, 1, extra={"address": "local", "cpus_per_worker": 1.0})
    s.start()
    s.retried += 1
    s.event("x")
    s.ready()
    s.stop()
    d = s.to_dict()
    assert list(d) == [
        "name",
        "workers",
        "threads",
        "retried",
        "failed",
        "worker_deaths",
        "events",
        "memory_mb",
        "startup_s",
        "wall_s",
        "address",
        "cpus_per_worker",
    ]
    assert d["retried"] == 1 and d["events"] == ["x"] and d["wall_s"] >= d["startup_s"] >= 0
    assert json.loads(json.dumps(d)) == d and s.postfix() == {"workers": 2, "retried": 1}


def test_make_eval_passes_the_engine_flags_on():
    from bop_toolkit_adapter.eval import driver as eval_driver

    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    r = subprocess.run(
        [
            "make",
            "--no-print-directory",
            "-n",
            "eval",
            "DATASET=mini",
            "BOP_PATH=x",
            "DETECTIONS=gt",
            "WORKERS=2",
            "ENGINE=ray",
            "ADDRESS=10.0.0.1:6379",
            "THREADS=1",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        # Under `make test` this is a sub-make: MAKEFLAGS / MAKELEVEL from the parent would add
        # "Entering directory" lines (and the parent's flags) to the dry run's output.
        env={k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")},
    )
    assert r.returncode == 0, r.stderr
    cmd = r.stdout.replace("\\\n", " ")
    assert "--threads 1" in cmd and "--workers 2 --engine ray --address 10.0.0.1:6379" in cmd
    flags = cmd.split("-m bop_toolkit_adapter.eval.driver", 1)[1]  # the module as the Makefile names it
    args = eval_driver.build_parser().parse_args(shlex.split(flags.replace('"', "")))
    assert (args.workers, args.engine, args.address, args.threads) == (2, "ray", "10.0.0.1:6379", 1)


def test_missing_path_names_the_node(tmp_path):
    import socket

    with pytest.raises(BopInputError, match=f"not found on node {socket.gethostname()}.*shared storage") as e:
        check_paths([str(tmp_path), str(tmp_path / "nowhere" / "lmo" / "test")])
    assert "nowhere" in str(e.value)


def test_local_workers_spread_over_the_visible_gpus(monkeypatch):
    from bop_toolkit_adapter.engine.local import worker_gpus

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2,5")
    assert worker_gpus() == ["2", "5"]
    eng = LocalEngine(3, log=lambda *a: None)
    assert eng.gpus == ["2", "5"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0")
    assert worker_gpus() == []  # one GPU: shared by all workers, nothing to set


def test_scene_queue_keeps_workers_on_their_scene():
    tasks = [((s, i), []) for s in (1, 2, 3) for i in range(3)]
    q = SceneQueue(tasks)
    assert q.take(None, set())[0] == (1, 0)
    assert q.take(None, {1})[0] == (2, 0)  # a second worker starts on a scene nobody is on
    assert q.take(1, {1, 2})[0] == (1, 1)  # the first stays on its scene
    q.push_front(((2, 0), []))  # a retried image comes first
    assert q.take(2, {1, 2})[0] == (2, 0)
    assert len(q) == 6


def test_input_error_after_prestart_leaves_no_worker(mini_split, tmp_path, capsys):
    """The workers start before the detections are read; a bad detections file is still the
    usual one-line error, and the pre-started workers are gone when it is reported."""
    import multiprocessing as mp

    bad = tmp_path / "dets.json"
    bad.write_text("[{not json")
    args = run_args(mini_split, tmp_path / "oneviewall_mini-test.csv", N_IMAGES, "--workers", "2")
    args[args.index("--detections") + 1] = str(bad)
    assert main(args) == 2
    assert "dets.json:1: invalid JSON" in capsys.readouterr().err
    assert mp.active_children() == []
