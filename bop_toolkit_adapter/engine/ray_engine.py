"""``--engine ray``: the images of a run on the workers of a Ray cluster (many GPUs, many nodes).

Ray Core actors, not Ray Data: each actor (:class:`RayImageWorker`) is a long-lived worker that
builds the method once from the WorkerSpec (put once in the object store; weights loaded on the
actor's own device), then estimates one image per call. The driver keeps at most one image in
flight per actor, exactly as the local pool does, so it knows which image a dead actor held:
the actor is created with ``max_restarts=0`` and the driver itself retries that image on another
actor and starts a replacement (no duplicates: each image is yielded once). The driver stays the
only writer of the cache and the CSV.

The dataset is read where the actor runs: every node must see the same ``--bop-path`` (and a
references folder) at the same path, as on any cluster with shared storage. A worker that does not
see it stops the run with an error naming the path and the node.

Address: ``--address``, else ``$RAY_ADDRESS``, else a local Ray instance started for the run (and
stopped after it). Ray is an optional dependency: ``pip install -e .[ray]``.
"""

from __future__ import annotations

import math
import os
import socket
import time
from typing import Iterator

from ..errors import BopInputError
from .book import MAX_TRIES, Book, EngineSummary
from .local import available_cores
from .worker import (
    ImageWorker,
    Outcome,
    WorkerError,
    WorkerResult,
    WorkerSpec,
    prefetch_references,
    strip_task,
    warm_imports,
)

INSTALL_HINT = "--engine ray needs Ray: pip install -e '.[ray]' (or: pip install ray)"


def import_ray():
    """The ray module, or BopInputError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise BopInputError(INSTALL_HINT) from None
    return ray


class RayImageWorker:
    """The actor's body: created empty (it imports the method, so an actor started ahead by
    ``RayEngine.prestart`` is warm when the spec comes), then ``setup(spec)`` builds the ImageWorker
    once; never raises (errors are returned)."""

    def __init__(self):
        import ray

        self.node, self.pid = socket.gethostname(), os.getpid()
        self.node_id = ray.get_runtime_context().get_node_id()
        self.error = None
        self.worker = None
        try:
            warm_imports()
        except Exception:  # setup() meets the same error and reports it
            pass

    def setup(self, spec: WorkerSpec) -> dict:
        try:
            self.worker = ImageWorker(spec)
        except Exception as exc:  # reported by info(): a clear message instead of a dead actor
            self.error = f"worker on node {self.node} could not start: {type(exc).__name__}: {exc}"
        return self.info()

    def info(self) -> dict:
        return {"node": self.node, "node_id": self.node_id, "pid": self.pid, "error": self.error}

    def run(self, key, dets) -> WorkerResult | WorkerError:
        return self.worker.safe_call(key, dets)


class RayEngine:
    """Images on Ray actors: ``num_workers`` (default: what the cluster holds for ``cpus_per_worker``
    CPUs, or ``gpus_per_worker`` GPUs, each), ``threads`` torch threads per actor."""

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        num_workers: int | None = None,
        cpus_per_worker: float = 1.0,
        gpus_per_worker: float = 0.0,
        threads: int | None = 1,
        max_tries: int = MAX_TRIES,
        log=print,
        start_timeout_s: float = 600.0,
    ):
        import_ray()
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        self.num_workers = num_workers
        self.cpus, self.gpus = float(cpus_per_worker), float(gpus_per_worker or 0.0)
        self.threads, self.max_tries, self.log = threads, max_tries, log
        self.start_timeout_s = start_timeout_s
        self.summary = EngineSummary(
            self.name,
            num_workers or 0,
            threads,
            extra={"address": self.address or "local", "cpus_per_worker": self.cpus, "gpus_per_worker": self.gpus},
        )
        self._owns = False  # this engine started the Ray instance (and stops it)
        self._warm: list = []  # actors started by prestart(), waiting for the spec

    def _actor_cls(self, ray):
        return ray.remote(RayImageWorker).options(
            num_cpus=self.cpus, num_gpus=self.gpus, max_restarts=0, max_task_retries=0
        )

    def prestart(self, n_images: int | None = None) -> None:
        """Connect (or start the local instance) and create the actors now: they import the method
        while the driver loads its inputs; ``imap`` hands them the spec. ``close()`` ends what
        ``imap`` did not use."""
        ray = import_ray()
        self._connect(ray)
        n = self._n_workers(ray, n_images)
        cls = self._actor_cls(ray)
        while len(self._warm) < n:
            self._warm.append(cls.remote())
        self.summary.extra["prestarted"] = len(self._warm)

    def close(self) -> None:
        """Kill the pre-started actors no image needed, and stop a Ray instance this engine started."""
        if not self._warm and not self._owns:
            return
        ray = import_ray()
        for h in self._warm:
            ray.kill(h)
        self._warm = []
        if self._owns:
            self._owns = False
            ray.shutdown()

    def _n_workers(self, ray, n_images: int | None) -> int:
        """``num_workers``, else what the cluster holds; never more than the images."""
        n = self.num_workers or self._width(ray)
        return n if n_images is None else min(n, max(1, int(n_images)))

    def _width(self, ray) -> int:
        res = ray.cluster_resources()
        if self.gpus > 0:
            return max(1, int(math.floor(res.get("GPU", 0.0) / self.gpus + 1e-9)))
        return max(1, int(math.floor(res.get("CPU", 1.0) / max(self.cpus, 1e-6) + 1e-9)))

    def _connect(self, ray) -> None:
        """ray.init for this run (``self._owns``: this engine started it and stops it). A local
        instance runs its workers at the driver's priority (Ray's default ``worker_niceness`` 15
        makes the actors yield the CPU to every other process: 15-20 % slower on a 2-core machine
        beside Ray's own processes); a cluster's workers run as the cluster was started."""
        if ray.is_initialized():
            return
        if self.address:
            ray.init(address=self.address, log_to_driver=False, configure_logging=False)
        else:
            ray.init(
                num_cpus=available_cores(),
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
                _system_config={"worker_niceness": 0},
            )
            self._owns = True

    def imap(self, spec: WorkerSpec, tasks) -> Iterator[Outcome]:
        tasks = [strip_task(k, d) for k, d in tasks]
        if not tasks:
            return
        ray = import_ray()
        self.summary.start()
        prefetch_references(spec.references, tasks)
        self._connect(ray)
        try:
            n = self._n_workers(ray, len(tasks))
            self.summary.workers = n
            self.log(
                f"ray: {n} workers ({self.cpus:g} CPU, {self.gpus:g} GPU each) on "
                f"{len(ray.nodes())} node(s) at {self.address or 'a local instance'}"
            )
            yield from self._loop(ray, ray.put(spec), n, Book(tasks, self.summary, self.max_tries, self.log))
        finally:
            self.summary.stop()
            self.close()

    def _loop(self, ray, spec_ref, n: int, book: Book) -> Iterator[Outcome]:
        from ray.exceptions import RayActorError

        actor_cls = self._actor_cls(ray)
        warm, self._warm = self._warm[:n], self._warm[n:]
        for h in self._warm:  # more pre-started than images to do (a resumed run)
            ray.kill(h)
        self._warm = []
        actors: dict[int, dict] = {}  # aid -> {"handle", "name", "task", "last_scene", "n"}
        refs: dict = {}  # ObjectRef -> (aid, "info" | "run")
        next_aid, respawns_left, t_start = 0, 2 * n + self.max_tries, time.monotonic()

        def start(h=None):
            nonlocal next_aid
            h = h or actor_cls.remote()
            actors[next_aid] = {
                "handle": h,
                "name": f"actor {next_aid}",
                "task": None,
                "last_scene": None,
                "n": 0,
                "ready": False,
            }
            refs[h.setup.remote(spec_ref)] = (next_aid, "info")
            next_aid += 1

        for i in range(n):
            start(warm[i] if i < len(warm) else None)
        try:
            while not book.complete:
                self._feed(actors, refs, book)
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
                if not ready:
                    waited = time.monotonic() - t_start
                    if not any(a["ready"] for a in actors.values()) and waited > self.start_timeout_s:
                        raise BopInputError(
                            f"no Ray worker started in {self.start_timeout_s:.0f} s: the cluster "
                            f"lacks {self.cpus:g} CPU / {self.gpus:g} GPU per worker free"
                        )
                    continue
                aid, kind = refs.pop(ready[0])
                a = actors[aid]
                try:
                    out = ray.get(ready[0])
                except RayActorError as exc:
                    del actors[aid]
                    self.summary.worker_deaths += 1
                    why = f"{a['name']} died ({type(exc).__name__})"
                    if a["task"] is None:
                        self.summary.event(f"{why}; replaced", self.log)
                    else:
                        yield from book.failed_try(*a["task"], f"{why} while on it")
                    if len(book.queue) or not book.complete:
                        if respawns_left <= 0:
                            raise BopInputError(
                                f"Ray workers keep dying: {'; '.join(self.summary.events[-3:])}"
                            ) from None
                        respawns_left -= 1
                        start()
                    continue
                if kind == "info":
                    if out["error"]:
                        raise BopInputError(out["error"])
                    a["ready"] = True
                    self.summary.ready()
                    a["name"] = f"actor {aid} (node {out['node']} {out['node_id'][:8]}, pid {out['pid']})"
                    continue
                key, dets = a["task"]
                a["task"] = None
                if isinstance(out, WorkerResult):
                    a["n"] += 1
                    self.summary.memory(a["name"], out.memory_mb, a["n"])
                    yield from book.finished(out)
                else:
                    yield from book.failed_try(key, dets, f"{a['name']}: {out.message}")
        finally:
            for a in actors.values():
                ray.kill(a["handle"])

    @staticmethod
    def _feed(actors: dict, refs: dict, book: Book):
        busy = {a["last_scene"] for a in actors.values() if a["task"] is not None}
        for aid, a in actors.items():
            if a["ready"] and a["task"] is None and len(book.queue):
                key, dets = book.queue.take(a["last_scene"], busy)
                a["task"], a["last_scene"] = (key, dets), int(key[0])
                busy.add(int(key[0]))
                refs[a["handle"].run.remote(key, dets)] = (aid, "run")
