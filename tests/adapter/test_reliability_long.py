"""Run integrity, the long cases: signals mid-run with the real method, and a 200-image
run whose memory must stay flat. The fault cases with a fake estimator are in test_reliability.py."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bop_toolkit_adapter import run as runmod
from bop_toolkit_adapter.cli import main
from bop_toolkit_adapter.integrity.runcache import cache_path
from bop_toolkit_adapter.integrity.runlock import lock_path

pytestmark = pytest.mark.slow  # the whole module: signals and the 200-image soak run

REPO = Path(__file__).resolve().parents[2]


def poses(data: bytes):
    """The rows without the time column (wall time differs between runs)."""
    return [r.rsplit(",", 1)[0] for r in data.decode().splitlines()]


def images_in(path):
    return sorted({int(r.split(",")[1]) for r in Path(path).read_text().splitlines()[1:]})


def _lines(path) -> int:
    return path.read_bytes().count(b"\n") if path.is_file() else 0


def _start_and_stop(args, cache, sig, after_records=2, lock=None):
    """Start ``bop-oneviewall run`` in a subprocess; send ``sig`` once it has added ``after_records``
    images to its cache (a header line, then one line per image; a resumed cache counts from what it
    held at the start) while it holds its ``lock`` (a path, or None: not checked), so that the signal
    lands mid-run and not after the run released its lock. Returns (exit status, stderr)."""
    start = _lines(cache) or 1
    p = subprocess.Popen(
        [sys.executable, "-m", "bop_toolkit_adapter.cli", *args],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 240
    while p.poll() is None and time.time() < deadline:
        if _lines(cache) >= start + after_records and (lock is None or lock.exists()):
            os.kill(p.pid, sig)
            break
        time.sleep(0.02)
    p.wait(timeout=120)
    return p.returncode, p.stderr.read()


def test_sigterm_and_kill9_mid_run_then_resume_equals_uninterrupted(mini_split, tmp_path, capsys):
    """The real method: SIGTERM ends a run like Ctrl-C (exit 130, a valid CSV of the finished images,
    lock released); kill -9 leaves a stale lock that the resume takes over; the resumed CSV has the
    poses of an uninterrupted run."""

    def args(out):
        return [
            "run",
            "--dataset",
            "mini",
            "--bop-path",
            str(mini_split.bop_path),
            "--detections",
            str(mini_split.detections),
            "--mode",
            "lightweight",
            "--threads",
            "1",
            "--max-images",
            "8",
            "--out",
            str(out),
            "--quiet",
        ]

    full = tmp_path / "a" / "oneviewall_mini-test.csv"
    assert main(args(full)) == 0
    out = tmp_path / "b" / "oneviewall_mini-test.csv"
    rc, err = _start_and_stop(args(out), cache_path(out), signal.SIGTERM, after_records=1, lock=lock_path(out))
    kept = images_in(out)
    assert rc == 130 and "finished work is kept" in err
    assert 1 <= len(kept) <= 4 and not lock_path(out).exists()  # 8 images; at most the two in flight finish
    # one more image, at least 3 left: the run holds its lock when it is killed
    rc, err = _start_and_stop(args(out), cache_path(out), signal.SIGKILL, after_records=1, lock=lock_path(out))
    assert rc == -signal.SIGKILL and lock_path(out).exists()
    capsys.readouterr()
    assert main(args(out)) == 0
    printed = capsys.readouterr().out
    assert "took over a stale lock" in printed and "resuming: " in printed
    assert poses(out.read_bytes()) == poses(full.read_bytes())


# --------------------------------------------------------------------------------------------
# 8. a long run: 200 images, memory flat
# --------------------------------------------------------------------------------------------


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="RSS is read from /proc (Linux)")
def test_long_run_200_images_memory_does_not_grow(tmp_path):
    """The real method (lightweight, refinement off to stay ~20 s on one core) over a 200-image
    mini-split, end to end: RSS sampled while images 20-40 and 180-200 are done (read from the
    cache's line count) must not grow beyond noise (16 MiB); the CSV is complete and valid."""
    import torch

    from bop_toolkit_adapter.formats.dataset import BopDataset
    from bop_toolkit_adapter.sim.mini import make_mini
    from bop_toolkit_adapter.references.provider import ReferenceProvider

    torch.set_num_threads(1)
    m = make_mini(tmp_path / "m", seed=0, n_test=200)
    ds = BopDataset("mini", m.bop_path)
    dets = runmod.load_detections_arg(str(m.detections))
    keys = sorted({(t.scene_id, t.im_id) for t in ds.targets()})
    refs = ReferenceProvider("auto", ds, exclude_images=keys)
    est = runmod.make_estimator(runmod.make_config(mode="lightweight", refine=False))
    out = tmp_path / "r" / "oneviewall_mini-test.csv"
    samples, stop = [], threading.Event()

    def sample():
        while not stop.is_set():
            try:
                n = cache_path(out).read_bytes().count(b"\n") - 1
            except FileNotFoundError:
                n = -1
            samples.append((n, _rss_bytes()))
            time.sleep(0.05)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    try:
        res = runmod.run(ds, dets, refs, est, out, progress=False, log=lambda *a: None, per_object=1)
    finally:
        stop.set()
        th.join()
    assert res.n_images == 200 and res.n_estimates == 800 and res.problems == []
    start = [r for n, r in samples if 20 <= n <= 40]
    end = [r for n, r in samples if n >= 180]
    assert len(start) >= 3 and len(end) >= 3
    growth = np.median(end) - np.median(start)
    print(f"RSS {np.median(start) / 2**20:.1f} MiB at 20-40 images, {np.median(end) / 2**20:.1f} MiB at 180-200")
    assert growth < 16 * 2**20, f"RSS grew by {growth / 2**20:.1f} MiB over 160 images"
