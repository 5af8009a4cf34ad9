"""Book-keeping shared by the engines: the pending images grouped by scene, the tries of each image,
what is done (each image is yielded once), and the summary the run reports (``_run.json``)."""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field, fields

from .worker import Outcome, WorkerFailure

MAX_TRIES = 3


@dataclass
class EngineSummary:
    """What the engine did, for the progress bar, the log and ``_run.json`` (``to_dict()``, the
    ``engine`` entry): ``name``, ``workers``, ``threads`` (torch threads per worker), ``retried``
    images, ``failed`` images (every try used up), ``worker_deaths``, ``events`` (text, in order),
    ``memory_mb`` per worker (``{images, first_rss_mb, last_rss_mb, peak_rss_mb}``, MiB), the wall
    time of the images (``wall_s``, from the engine's start) and of its start-up (``startup_s``: until
    the first worker could take an image), and ``extra``: what one engine adds (Ray: ``address``,
    ``cpus_per_worker``, ``gpus_per_worker``; the pool engines: ``prestarted``), written after the
    common fields."""

    name: str
    workers: int
    threads: int | None
    retried: int = 0
    failed: int = 0
    worker_deaths: int = 0
    events: list[str] = field(default_factory=list)
    memory_mb: dict[str, dict] = field(default_factory=dict)
    startup_s: float | None = None
    wall_s: float | None = None
    extra: dict = field(default_factory=dict)
    _t0: float | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """The JSON record (``_run.json``'s ``engine``): the common fields, then ``extra``'s."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("extra", "_t0")}
        return {**out, **self.extra}

    def start(self):
        self._t0 = time.perf_counter()

    def ready(self):
        if self.startup_s is None and self._t0 is not None:
            self.startup_s = round(time.perf_counter() - self._t0, 3)

    def stop(self):
        if self._t0 is not None:
            self.wall_s = round(time.perf_counter() - self._t0, 3)

    def event(self, text: str, log=None):
        self.events.append(text)
        if log is not None:
            log(text)

    def memory(self, worker: str, mem: dict, n_images: int):
        m = self.memory_mb.setdefault(worker, {"images": 0, "first_rss_mb": mem["rss_mb"]})
        m.update(images=n_images, last_rss_mb=round(mem["rss_mb"], 1), peak_rss_mb=round(mem["peak_rss_mb"], 1))
        m["first_rss_mb"] = round(m["first_rss_mb"], 1)

    def postfix(self) -> dict:
        """The progress bar's engine counters: workers, and retried images once there are any."""
        out = {"workers": self.workers}
        if self.retried:
            out["retried"] = self.retried
        return out


class SceneQueue:
    """Pending tasks grouped by scene, in (scene, image) order; retried tasks go first."""

    def __init__(self, tasks):
        self.by_scene: OrderedDict[int, deque] = OrderedDict()
        for key, dets in tasks:
            self.by_scene.setdefault(int(key[0]), deque()).append((key, dets))

    def __len__(self) -> int:
        return sum(len(q) for q in self.by_scene.values())

    def push_front(self, task):
        self.by_scene.setdefault(int(task[0][0]), deque()).appendleft(task)

    def take(self, last_scene, busy_scenes) -> tuple:
        """The next task for a worker that last worked on ``last_scene``."""
        live = [s for s, q in self.by_scene.items() if q]
        if last_scene in live:
            scene = last_scene
        else:
            free = [s for s in live if s not in busy_scenes]
            scene = (free or live)[0]
        return self.by_scene[scene].popleft()


class Book:
    """Tasks of a run and their state. ``finished``/``failed_try`` return the outcomes to yield
    (``worker.WorkerResult`` / ``worker.WorkerFailure``): a key is yielded once; an image whose tries
    are all used up yields its WorkerFailure."""

    def __init__(self, tasks, summary: EngineSummary, max_tries: int = MAX_TRIES, log=print):
        self.n = len(tasks)
        self.queue = SceneQueue(tasks)
        self.summary, self.max_tries, self.log = summary, max_tries, log
        self.tries: dict[tuple, int] = {}
        self.done: set = set()

    @property
    def complete(self) -> bool:
        return len(self.done) >= self.n

    def finished(self, result: Outcome) -> list[Outcome]:
        """``[result]``, or [] when its image was yielded already."""
        if result.key in self.done:
            return []
        self.done.add(result.key)
        return [result]

    def failed_try(self, key, dets, why: str) -> list[Outcome]:
        """One try of ``key`` failed (``why``, one line): queued again, or after ``max_tries`` tries
        its WorkerFailure."""
        self.tries[key] = self.tries.get(key, 0) + 1
        if self.tries[key] >= self.max_tries:
            self.summary.failed += 1
            self.summary.event(
                f"image {key[0]}/{key[1]} failed on every try ({self.tries[key]}); reported in _skips.md: {why}",
                self.log,
            )
            return self.finished(WorkerFailure(key, self.tries[key], why))
        self.summary.retried += 1
        self.summary.event(
            f"image {key[0]}/{key[1]}: {why}; retried (try {self.tries[key] + 1} of {self.max_tries})", self.log
        )
        self.queue.push_front((key, dets))
        return []
