"""What one worker holds and does, the same in every engine (in-process, local processes, Ray actors).

A :class:`WorkerSpec` is the picklable recipe of a worker: the dataset (paths, no pixels), the
reference provider with its frames already loaded by the driver (small: one RGB-D frame per object),
the estimator or an :class:`EstimatorFactory` that builds it (and loads its weights) where the worker
runs, the per-image function (``run.process_image``), the run's seed and the torch thread count.
It is sent to each worker once; :class:`ImageWorker` builds the method once from it and then estimates
one image per call, returning its :class:`ImageRecord` (the driver caches and writes it). What a
worker sends back is typed: :class:`WorkerResult` (done) or :class:`WorkerError` (the call raised);
what an engine yields per image is a WorkerResult or, once every try is used up, a
:class:`WorkerFailure` (its skip class a ``SkipReason``).

Same result at any width: every detection's torch RNG is reseeded from (seed, scene, image, object,
rank) by ``process_image``, and every worker, whatever the engine, runs with the same number of torch
intra-op threads (``threads``, default 1), so which worker gets an image changes nothing.
"""

from __future__ import annotations

import os
import resource
import socket
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from bop_oneviewall.runtime import tune_malloc

from ..errors import BopInputError
from ..integrity.image_record import ImageRecord
from ..integrity.skips import Skip, SkipReason

#: how the message of an image that failed on every try starts (its class is SkipReason.WORKER_FAILURE)
FAILED_PREFIX = "worker failure (failed on every try): "


@dataclass
class EstimatorFactory:
    """Builds the estimator where the worker runs (weights loaded there, on its device):
    ``fn(*args)``; ``fn`` must be a module-level function (picklable by name)."""

    fn: Callable[..., Any]
    args: tuple = ()

    def build(self):
        return self.fn(*self.args)


@dataclass
class WorkerSpec:
    """Recipe of a worker (picklable). ``estimator``: a built estimator (pickled with the spec) or an
    EstimatorFactory. ``process``: ``process_image(dataset, scene_id, im_id, dets, references,
    estimator, seed) -> ImageRecord`` (a JSON-layout dict is read as one). ``threads``: torch
    intra-op threads in the worker (None: leave). ``inst_counts``: {(scene_id, im_id): {obj_id:
    inst_count}} of the target task when the run prunes the detections that cannot be kept (passed
    on as ``process(..., inst_counts=)``), else None."""

    dataset: Any
    references: Any
    estimator: Any
    process: Callable[..., ImageRecord]
    seed: int = 0
    threads: int | None = 1
    paths: list[str] = field(default_factory=list)
    inst_counts: dict | None = None

    def __post_init__(self):
        if not self.paths:
            self.paths = input_paths(self.dataset, self.references)


def input_paths(dataset, references) -> list[str]:
    """The folders/files a worker reads: the evaluated split folder and a references folder/file."""
    out = []
    split_dir = getattr(dataset, "split_dir", None)
    if split_dir is not None:
        out.append(str(split_dir))
    spec = getattr(references, "spec", None)
    if getattr(references, "kind", None) in ("folder", "file") and spec:
        out.append(str(Path(spec).resolve()))
    return out


def check_paths(paths: list[str]) -> None:
    """Raise BopInputError naming the first missing path and this node, for workers on other machines:
    the dataset must be at the same path on every node (shared storage)."""
    for p in paths:
        if not Path(p).exists():
            raise BopInputError(
                f"not found on node {socket.gethostname()}: every node must see the dataset and "
                f"references at the same path (shared storage, e.g. BOP_PATH on NFS)",
                p,
            )


def prefetch_references(references, tasks) -> None:
    """Load the reference frame of every object the tasks need, in the driver, so that workers get
    them with the spec (once) instead of reading them again. Errors are left for the per-image
    skip reporting (the worker meets the same error)."""
    get_frame = getattr(references, "get_frame", None)
    if get_frame is None:
        return
    for obj_id in sorted({int(d.obj_id) for _, dets in tasks for d in dets}):
        try:
            get_frame(obj_id)
        except BopInputError:
            pass


def strip_task(key, dets) -> tuple:
    """A task to send: oracle GT detections drop their Scene object (rebound in the worker)."""
    return key, [replace(d, _scene=None) if hasattr(d, "_scene") else d for d in dets]


def memory_mb() -> dict[str, float]:
    """This process's resident memory now and its peak (MiB), from /proc/self/status (VmRSS, VmHWM).

    Not ``getrusage``'s ``ru_maxrss``: on Linux it survives the fork + exec of a spawned worker, so a
    worker would report its parent's peak (a large pytest or driver process) instead of its own."""
    fields = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    fields[key] = int(value.split()[0]) / 1024.0  # kB -> MiB
    except (OSError, ValueError, IndexError):
        pass
    rss = fields.get("VmRSS", float("nan"))
    peak = fields.get("VmHWM", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    return {"rss_mb": rss, "peak_rss_mb": peak}


@dataclass(frozen=True)
class WorkerResult:
    """A worker's answer for an image it estimated: its ``record`` and the worker's resident memory
    after it (``memory_mb``: ``rss_mb``, ``peak_rss_mb``, MiB, from :func:`memory_mb`)."""

    key: tuple[int, int]
    record: ImageRecord
    memory_mb: dict = field(default_factory=dict)


@dataclass(frozen=True)
class WorkerError:
    """A worker's answer for an image whose call raised (one try): ``message`` = "Type: message"
    (one line), ``traceback`` = the text of the traceback. The engine retries the image."""

    key: tuple[int, int]
    message: str
    traceback: str = ""


@dataclass(frozen=True)
class WorkerFailure:
    """An image that failed on every try (``tries``: how many), what the engine yields for it:
    ``reason`` the skip's class (SkipReason.WORKER_FAILURE: its worker died or raised every time),
    ``message`` what happened on the last try. :meth:`record` is its record: no estimate, one
    image-level skip; the driver reports it but does not cache it (a resumed run tries it again)."""

    key: tuple[int, int]
    tries: int
    message: str
    reason: SkipReason = SkipReason.WORKER_FAILURE

    def record(self) -> ImageRecord:
        skip = Skip(self.reason, f"{FAILED_PREFIX}{self.tries} tries; last: {self.message}")
        return ImageRecord(int(self.key[0]), int(self.key[1]), 0.0, (), (skip.record(),), (), None, failed=True)


#: what an engine yields per image: the image done, or failed on every try
Outcome = WorkerResult | WorkerFailure


def warm_imports() -> None:
    """Import what a worker needs (torch, the method, the per-image code) before its spec arrives: a
    pre-started worker (``engine.prestart()``) does this while the driver still loads the dataset,
    detections and references, so the import time is not added to the run's start-up."""
    import torch  # noqa: F401

    import bop_oneviewall.pipeline  # noqa: F401
    import bop_toolkit_adapter.run  # noqa: F401


def set_threads(threads: int | None) -> int:
    """Set torch's intra-op threads (None: unchanged); returns the previous value."""
    import torch

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    return before


class ImageWorker:
    """One worker: the method built once from a WorkerSpec, then one image per call."""

    def __init__(self, spec: WorkerSpec, check: bool = True):
        if check:
            check_paths(spec.paths)
        tune_malloc(children=False)  # a worker started without the driver's environment (runtime.py)
        set_threads(spec.threads)
        self.spec = spec
        est = spec.estimator
        self.estimator = est.build() if isinstance(est, EstimatorFactory) else est
        self.node = socket.gethostname()
        self.pid = os.getpid()

    def __call__(self, key, dets) -> ImageRecord:
        ds = self.spec.dataset
        for d in dets:
            if hasattr(d, "_scene") and d._scene is None:
                d._scene = ds.scene(d.scene_id)
        extra = {}
        if self.spec.inst_counts is not None:
            extra["inst_counts"] = self.spec.inst_counts.get((int(key[0]), int(key[1])), {})
        rec = self.spec.process(
            ds, int(key[0]), int(key[1]), dets, self.spec.references, self.estimator, self.spec.seed, **extra
        )
        return ImageRecord.coerce(rec)  # a process function of older code returns the JSON dict

    def safe_call(self, key, dets) -> WorkerResult | WorkerError:
        """The image's WorkerResult, or a WorkerError when the call raised; never raises an
        Exception (KeyboardInterrupt and SystemExit pass)."""
        try:
            rec = self(key, dets)
        except Exception as exc:  # a failing image must not take the run down: retried, then reported
            return WorkerError(key, f"{type(exc).__name__}: {exc}", traceback.format_exc())
        return WorkerResult(key, rec, memory_mb())
