"""``--engine ray`` on a real local Ray cluster: a head and a second node (``ray start --head`` /
``ray start --address``, 1 CPU each) started by the fixture and stopped after the module. The
mini-split through ``--engine ray --address ...`` gives the CSV of ``--workers 1``; an actor
SIGKILLed mid-run loses nothing. Skips only when Ray is not importable (``make setup`` installs it)."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from bop_toolkit_adapter import run as runmod
from mini_runs import csv_rows, run_args

pytestmark = pytest.mark.slow  # the whole module: a two-node Ray cluster in spawned processes

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]'; make setup installs it)")

REPO = Path(__file__).resolve().parents[2]
N_IMAGES = 6


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray_bin() -> str:
    exe = Path(sys.executable).parent / "ray"
    return str(exe) if exe.is_file() else "ray"


def _start_node(args: list[str], env: dict, log: Path) -> subprocess.Popen:
    """``ray start ... --block`` in its own process group (so that stopping it stops only this node);
    returns once the node is up."""
    f = open(log, "w")
    proc = subprocess.Popen(
        [
            _ray_bin(),
            "start",
            "--block",
            "--num-cpus",
            "1",
            "--include-log-monitor",
            "false",
            "--disable-usage-stats",
            "--object-store-memory",
            str(80 * 2**20),
            *args,
        ],
        stdout=f,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    t0 = time.monotonic()
    while "will now block" not in log.read_text():
        if proc.poll() is not None or time.monotonic() - t0 > 120:
            proc.kill()
            pytest.fail(f"ray start failed:\n{log.read_text()[-3000:]}")
        time.sleep(0.2)
    return proc


def _stop_node(proc: subprocess.Popen):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)  # ray start --block stops its node's processes
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # anything of that node still there
    except ProcessLookupError:
        pass


def _wait_for_nodes(address: str, env: dict, n: int, timeout_s: float = 120.0):
    """Until the cluster has ``n`` live nodes (a node's ``ray start`` returns before it registers)."""
    code = (
        "import sys, time, ray\nray.init(address=sys.argv[1], log_to_driver=False)\nt0 = time.time()\n"
        "while sum(x['Alive'] for x in ray.nodes()) < int(sys.argv[2]) and time.time() - t0 < float(sys.argv[3]):\n"
        "    time.sleep(0.2)\nsys.exit(0 if sum(x['Alive'] for x in ray.nodes()) >= int(sys.argv[2]) else 1)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, address, str(n), str(timeout_s)],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s + 60,
    )
    assert r.returncode == 0, f"the Ray cluster did not reach {n} nodes:\n{r.stderr[-2000:]}"


@pytest.fixture(scope="module")
def ray_cluster():
    """(address, env): a head and a worker node on this machine, token-authenticated (Ray's default)."""
    tmp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # short: Ray's socket paths have a length limit
    env = dict(os.environ, RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_USAGE_STATS_ENABLED="0")
    env.pop("RAY_ADDRESS", None)
    port = _free_port()
    address = f"127.0.0.1:{port}"
    nodes = []
    try:
        nodes.append(
            _start_node(
                ["--head", "--port", str(port), "--include-dashboard", "false", "--temp-dir", str(tmp)],
                env,
                tmp / "head.log",
            )
        )
        nodes.append(_start_node(["--address", address], env, tmp / "worker.log"))
        _wait_for_nodes(address, env, 2)
        yield address, env
    finally:
        for proc in reversed(nodes):
            _stop_node(proc)
        shutil.rmtree(tmp, ignore_errors=True)


def _cmd(mini, out: Path, *extra) -> list[str]:
    return [sys.executable, "-m", "bop_toolkit_adapter.cli", *run_args(mini, out, N_IMAGES, *extra)]


@pytest.fixture(scope="module")
def clean_csv(mini_split, tmp_path_factory):
    out = tmp_path_factory.mktemp("ray-clean") / "oneviewall_mini-test.csv"
    subprocess.run(_cmd(mini_split, out, "--workers", "1"), cwd=REPO, check=True, capture_output=True, timeout=300)
    return out


def test_ray_cluster_run_gives_the_same_csv(ray_cluster, mini_split, clean_csv, tmp_path):
    address, env = ray_cluster
    out = tmp_path / "oneviewall_mini-test.csv"
    r = subprocess.run(
        _cmd(mini_split, out, "--engine", "ray", "--address", address, "--num-workers", "2"),
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert csv_rows(out) == csv_rows(clean_csv)
    eng = json.loads(out.with_name("oneviewall_mini-test_run.json").read_text())["engine"]
    assert eng["name"] == "ray" and eng["workers"] == 2 and eng["address"] == address
    assert eng["prestarted"] == 2  # the actors were created before the inputs were loaded
    node_ids = {name.split("node ")[1].split(",")[0] for name in eng["memory_mb"]}
    assert len(node_ids) == 2  # one actor on each node (1 CPU each)
    assert sum(m["images"] for m in eng["memory_mb"].values()) == N_IMAGES


def _actor_in_run() -> int | None:
    """pid of a Ray actor process busy estimating an image (Ray names it ray::RayImageWorker.run)."""
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and (d / "cmdline").read_bytes().startswith(b"ray::RayImageWorker.run"):
                return int(d.name)
        except OSError:
            pass
    return None


def test_killed_actor_loses_nothing(ray_cluster, mini_split, clean_csv, tmp_path):
    address, env = ray_cluster
    out = tmp_path / "oneviewall_mini-test.csv"
    proc = subprocess.Popen(
        _cmd(mini_split, out, "--engine", "ray", "--address", address, "--num-workers", "2"),
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    killed, t0 = None, time.monotonic()
    while killed is None and proc.poll() is None and time.monotonic() - t0 < 240:
        pid = _actor_in_run()
        if pid is not None:
            os.kill(pid, signal.SIGKILL)
            killed = pid
        time.sleep(0.02)
    text = proc.communicate(timeout=300)[0]
    assert killed is not None and proc.returncode == 0, text
    assert csv_rows(out) == csv_rows(clean_csv)
    eng = json.loads(out.with_name("oneviewall_mini-test_run.json").read_text())["engine"]
    assert eng["worker_deaths"] == 1 and eng["retried"] == 1 and eng["failed"] == 0
    assert any(f"pid {killed})" in e and "died" in e for e in eng["events"]), eng["events"]
    keys = [
        tuple(json.loads(ln)[k] for k in ("scene_id", "im_id"))
        for ln in runmod.cache_path(out).read_text().splitlines()[1:]
    ]
    assert len(keys) == len(set(keys)) == N_IMAGES


def test_path_missing_on_a_node_is_a_clear_error(ray_cluster, mini_split, monkeypatch):
    """A worker that cannot see the dataset stops the run with the path and its node named."""
    from bop_toolkit_adapter.formats.dataset import BopDataset
    from bop_toolkit_adapter.engine import EstimatorFactory, WorkerSpec
    from bop_toolkit_adapter.engine.ray_engine import RayEngine
    from bop_toolkit_adapter.errors import BopInputError
    from bop_toolkit_adapter.references.provider import ReferenceProvider

    address, env = ray_cluster
    monkeypatch.setenv("RAY_AUTH_TOKEN", env["RAY_AUTH_TOKEN"])
    ds = BopDataset("mini", mini_split.bop_path)
    spec = WorkerSpec(
        ds,
        ReferenceProvider("auto", ds),
        EstimatorFactory(runmod.make_estimator, ()),
        runmod.process_image,
        paths=[str(ds.split_dir), "/nonexistent/bop/mini/test"],
    )
    engine = RayEngine(address, num_workers=1, log=lambda *a: None)
    try:
        with pytest.raises(BopInputError, match=f"on node {socket.gethostname()}.*/nonexistent/bop/mini/test"):
            list(engine.imap(spec, [((1, 0), [])]))
    finally:
        ray.shutdown()
    assert not ray.is_initialized()
