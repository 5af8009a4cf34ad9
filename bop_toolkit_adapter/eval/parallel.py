"""The error stage split by image over worker processes (``eval --workers N``).

The pairs are cut into at most N x PARTS_PER_WORKER parts of whole images
(:func:`~.selection.split_by_image`), handed to N workers as they become free; each
worker (a forked process, one torch thread) computes the raw errors of its part with
:func:`~.pose_errors.compute_errors` and sends them back; the parent scatters them into the full
arrays and does the matching alone. A pair's errors depend on that pair only, so the scores are the
same for every N. Without ``fork`` (not Linux / macOS) or for N = 1 everything runs in-process.

The workers end with the eval, however it ends: an error or an interrupt in the parent (Ctrl-C,
SIGTERM turned into KeyboardInterrupt by the command) terminates the pool before it is re-raised;
the workers ignore SIGINT (the parent handles it), take SIGTERM's default action, and on Linux the
kernel ends them when the parent dies (``kill -9`` included): none is left orphaned.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import resource
import threading
from collections import defaultdict
from typing import Sequence

import numpy as np
import torch

from ..formats.dataset import BopDataset
from ..integrity.interrupt import worker_signals
from .pose_errors import compute_errors
from .selection import Pairs, split_by_image, subset
from .vsd_stage import warm_objects

_STATE: dict = {}  # what the forked workers read: dataset, pairs, errors, device


def default_workers() -> int:
    """The number of CPU cores this process may use (os.sched_getaffinity, else os.cpu_count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover (not Linux)
        return max(1, os.cpu_count() or 1)


def _rss_bytes() -> int:
    """Current resident set size of this process (Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):  # pragma: no cover
        return 0


# parts per worker: the images are cut into this many more parts than workers, handed out as workers
# become free, so that a part of expensive pairs (e.g. flipped estimates of a symmetric object: slow
# ADI) does not leave the other workers idle at the end (measured on the dev MegaPose CSV: halves of
# 6.7 and 9.9 s CPU)
PARTS_PER_WORKER = 4
_START_RSS = [0]


def _init_worker(parent_pid: int) -> None:
    _START_RSS[0] = _rss_bytes()  # right after fork: the pages shared with the parent
    worker_signals(parent_pid)


def _worker(idx: np.ndarray):
    torch.set_num_threads(1)
    st = _STATE
    err, timings = compute_errors(st["dataset"], subset(st["pairs"], idx), st["errors"], st["device"])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return idx, err, dict(timings), peak, max(0, peak - _START_RSS[0]), os.getpid()


def parallel_errors(
    dataset: BopDataset,
    pairs: Pairs,
    errors: Sequence[str],
    device=None,
    workers: int = 1,
    progress: bool = False,
    timings: dict | None = None,
    while_waiting=None,
):
    """Raw errors of all pairs ({name: (P,) / (P, n_tau)}), computed by ``workers`` processes split by
    image; returns (errors, timings summed over the workers, {"largest_worker": peak RSS in bytes of
    the largest worker, "workers_growth": the sum over the workers of their peak RSS above what they
    shared with the parent at the fork}; zeros when run in-process). ``while_waiting`` (a callable, or
    None) runs in a thread of the parent once the workers are forked, while it waits for them
    (e.g. imports the outputs need); with no workers it is not called."""
    timings = timings if timings is not None else defaultdict(float)
    parts = split_by_image(pairs, workers if workers <= 1 else workers * PARTS_PER_WORKER)
    cuda = device is not None and torch.device(device).type == "cuda"
    if len(parts) <= 1 or cuda or "fork" not in mp.get_all_start_methods():
        err, _ = compute_errors(dataset, pairs, errors, device, progress, timings)
        return err, timings, {"largest_worker": 0, "workers_growth": 0}
    if "vsd" in errors:  # built once here, shared by the forked workers
        warm_objects(dataset, np.unique(pairs.obj), device)
    _STATE.update(dataset=dataset, pairs=pairs, errors=tuple(errors), device=device)
    P = len(pairs)
    err: dict[str, np.ndarray] = {}
    mem = {"largest_worker": 0, "workers_growth": 0}
    n_proc = min(workers, len(parts))
    pool = mp.get_context("fork").Pool(n_proc, initializer=_init_worker, initargs=(os.getpid(),))
    growth_of: dict[int, int] = {}
    helper = None
    if while_waiting is not None:  # started after the fork: no thread of it is copied into a worker
        helper = threading.Thread(target=while_waiting, name="while-waiting", daemon=True)
        helper.start()
    try:
        for idx, part, tm, peak, growth, pid in pool.imap_unordered(_worker, parts):
            for name, v in part.items():
                if name not in err:
                    err[name] = np.empty((P,) + v.shape[1:], dtype=v.dtype)
                err[name][idx] = v
            for k, v in tm.items():
                timings[k] += v
            mem["largest_worker"] = max(mem["largest_worker"], peak)
            growth_of[pid] = max(growth_of.get(pid, 0), growth)
        mem["workers_growth"] = sum(growth_of.values())
        pool.close()
    except BaseException:  # an error or an interrupt: end the workers now, then pass it on
        pool.terminate()
        raise
    finally:
        pool.join()
        _STATE.clear()
        if helper is not None:
            helper.join()
    return err, timings, mem
