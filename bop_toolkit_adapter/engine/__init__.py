"""Where the images of a run are estimated: in the driver process, on local worker processes, or on
a Ray cluster. Every engine takes a picklable :class:`WorkerSpec` and a list of (key, detections)
tasks and yields (key, record) as images finish; the driver writes the cache and the CSV.

``--workers N`` (default: the cores this process may use; 1 = in the driver process),
``--engine local|ray``, ``--address``, ``--num-workers``, ``--cpus-per-worker``, ``--gpus-per-worker``,
``--threads`` (torch threads per worker, default 1 in every engine so results do not depend on the
engine or the width).
"""

from __future__ import annotations

import argparse

from ..errors import BopInputError
from .book import MAX_TRIES, EngineSummary
from .local import InProcessEngine, LocalEngine, available_cores
from .worker import EstimatorFactory, ImageWorker, WorkerSpec

__all__ = [
    "EstimatorFactory",
    "EngineSummary",
    "ImageWorker",
    "InProcessEngine",
    "LocalEngine",
    "MAX_TRIES",
    "WorkerSpec",
    "add_arguments",
    "available_cores",
    "make_engine",
]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The engine flags of ``bop-oneviewall run`` (and the eval driver)."""
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes on this machine (default: the cores this process may use; 1 = in this "
        "process). Same CSV at any width.",
    )
    p.add_argument(
        "--engine",
        default="local",
        choices=["local", "ray"],
        help="local processes, or a Ray cluster (pip install -e '.[ray]')",
    )
    p.add_argument(
        "--address",
        default=None,
        help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray instance for the run)",
    )
    p.add_argument(
        "--num-workers",
        type=int,
        default=None,
        help="Ray workers (default: --workers if given, else as many as the cluster's CPUs / GPUs allow)",
    )
    p.add_argument("--cpus-per-worker", type=float, default=1.0, help="Ray: CPUs reserved per worker")
    p.add_argument(
        "--gpus-per-worker",
        type=float,
        default=0.0,
        help="Ray: GPUs per worker, fractional (0.25 = four workers share a GPU)",
    )
    p.add_argument(
        "--max-tries",
        type=int,
        default=MAX_TRIES,
        help="tries per image when a worker dies or errors, before it is reported as a skip",
    )


def make_engine(args, log=print, n_images: int | None = None):
    """The engine the parsed arguments ask for. ``n_images``: images to do (a single image runs in
    the driver process)."""
    threads = getattr(args, "threads", None) or 1
    tries = max(1, int(getattr(args, "max_tries", None) or MAX_TRIES))
    if getattr(args, "engine", "local") == "ray":
        from .ray_engine import RayEngine

        n = getattr(args, "num_workers", None) or getattr(args, "workers", None)
        return RayEngine(
            getattr(args, "address", None),
            n,
            getattr(args, "cpus_per_worker", 1.0),
            getattr(args, "gpus_per_worker", 0.0),
            threads,
            tries,
            log,
        )
    workers = getattr(args, "workers", None)
    if workers is not None and workers < 1:
        raise BopInputError(f"--workers must be >= 1 (got {workers})")
    workers = workers or available_cores()
    if n_images is not None:
        workers = min(workers, max(1, n_images))
    if workers == 1:
        return InProcessEngine(threads, tries, log)
    return LocalEngine(workers, threads, tries, log)
