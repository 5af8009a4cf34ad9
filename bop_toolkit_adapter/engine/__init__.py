"""Where the images of a run are estimated: in the driver process, on local worker processes, or on
a Ray cluster. Every engine takes a picklable :class:`WorkerSpec` and a list of (key, detections)
tasks and yields a :class:`WorkerResult` (key, ImageRecord) as each image finishes, or a
:class:`WorkerFailure` for one that failed on every try; the driver writes the cache and the CSV.

``--workers N`` (default: the cores this process may use; 1 = in the driver process),
``--engine local|ray``, ``--address``, ``--num-workers``, ``--cpus-per-worker``, ``--gpus-per-worker``,
``--threads`` (torch threads per worker, default 1 in every engine so results do not depend on the
engine or the width).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Callable

from ..errors import BopInputError
from .base import Engine
from .book import MAX_TRIES, EngineSummary
from .local import InProcessEngine, LocalEngine, available_cores
from .worker import EstimatorFactory, ImageWorker, Outcome, WorkerError, WorkerFailure, WorkerResult, WorkerSpec

__all__ = [
    "ENGINES",
    "Engine",
    "EngineOptions",
    "EstimatorFactory",
    "EngineSummary",
    "ImageWorker",
    "InProcessEngine",
    "LocalEngine",
    "MAX_TRIES",
    "Outcome",
    "WorkerError",
    "WorkerFailure",
    "WorkerResult",
    "WorkerSpec",
    "add_arguments",
    "available_cores",
    "make_engine",
]


@dataclass(frozen=True)
class EngineOptions:
    """The engine flags, typed (defaults = the parser's): ``engine`` (a name of ``ENGINES``),
    ``workers`` (None = the cores this process may use), ``threads`` (torch threads per worker,
    None = 1), ``max_tries`` per image, and Ray's ``address``, ``num_workers``, ``cpus_per_worker``,
    ``gpus_per_worker``."""

    engine: str = "local"
    workers: int | None = None
    threads: int = 1
    max_tries: int = MAX_TRIES
    address: str | None = None
    num_workers: int | None = None
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> EngineOptions:
        """From the namespace of a parser that has :func:`add_arguments` and ``--threads``."""
        return cls(
            engine=args.engine,
            workers=args.workers,
            threads=args.threads or 1,
            max_tries=max(1, int(args.max_tries or MAX_TRIES)),
            address=args.address,
            num_workers=args.num_workers,
            cpus_per_worker=args.cpus_per_worker,
            gpus_per_worker=args.gpus_per_worker,
        )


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
        choices=list(ENGINES),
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


def _in_process_or_local(opts: EngineOptions, log, n_images: int | None) -> Engine:
    """``--engine local``: worker processes, or the driver process when one worker is enough."""
    workers = opts.workers
    if workers is not None and workers < 1:
        raise BopInputError(f"--workers must be >= 1 (got {workers})")
    workers = workers or available_cores()
    if n_images is not None:
        workers = min(workers, max(1, n_images))
    if workers == 1:
        return InProcessEngine(opts.threads, opts.max_tries, log)
    return LocalEngine(workers, opts.threads, opts.max_tries, log)


def _ray(opts: EngineOptions, log, n_images: int | None) -> Engine:
    """``--engine ray``: Ray actors (``--num-workers``, else ``--workers``, else what the cluster holds)."""
    from .ray_engine import RayEngine

    n = opts.num_workers or opts.workers
    return RayEngine(opts.address, n, opts.cpus_per_worker, opts.gpus_per_worker, opts.threads, opts.max_tries, log)


#: ``--engine`` name -> factory(options, log, n_images) -> Engine. A new engine: a class that
#: satisfies ``engine.base.Engine``, a factory here, and the name is a ``--engine`` choice.
ENGINES: dict[str, Callable[[EngineOptions, Callable, int | None], Engine]] = {
    "local": _in_process_or_local,
    "ray": _ray,
}


def make_engine(args, log=print, n_images: int | None = None) -> Engine:
    """The engine the parsed arguments (or an ``EngineOptions``) ask for. ``n_images``: images to
    do (a single image runs in the driver process)."""
    opts = args if isinstance(args, EngineOptions) else EngineOptions.from_args(args)
    if opts.engine not in ENGINES:
        raise BopInputError(f"--engine: expected one of {', '.join(ENGINES)}, got {opts.engine!r}")
    return ENGINES[opts.engine](opts, log, n_images)
