"""Book-keeping shared by the engines: the pending images grouped by scene, the tries of each image,
what is done (each image is yielded once), and the summary the run reports (``_run.json``)."""

from __future__ import annotations

import time
from collections import OrderedDict, deque

from .worker import failed_record

MAX_TRIES = 3


class EngineSummary(dict):
    """What the engine did, for the progress bar, the log and ``_run.json``: name, workers, threads,
    retried images, failed images, worker deaths, events (text), per-worker memory (MiB), and the
    wall time of the images (``wall_s``, from the engine's start) and of its start-up (``startup_s``:
    until the first worker could take an image)."""

    def __init__(self, name: str, workers: int, threads, **kw):
        super().__init__(
            name=name,
            workers=workers,
            threads=threads,
            retried=0,
            failed=0,
            worker_deaths=0,
            events=[],
            memory_mb={},
            startup_s=None,
            wall_s=None,
            **kw,
        )
        self._t0 = None

    def start(self):
        self._t0 = time.perf_counter()

    def ready(self):
        if self["startup_s"] is None and self._t0 is not None:
            self["startup_s"] = round(time.perf_counter() - self._t0, 3)

    def stop(self):
        if self._t0 is not None:
            self["wall_s"] = round(time.perf_counter() - self._t0, 3)

    def event(self, text: str, log=None):
        self["events"].append(text)
        if log is not None:
            log(text)

    def memory(self, worker: str, mem: dict, n_images: int):
        m = self["memory_mb"].setdefault(worker, {"images": 0, "first_rss_mb": mem["rss_mb"]})
        m.update(images=n_images, last_rss_mb=round(mem["rss_mb"], 1), peak_rss_mb=round(mem["peak_rss_mb"], 1))
        m["first_rss_mb"] = round(m["first_rss_mb"], 1)

    def postfix(self) -> dict:
        out = {"workers": self["workers"]}
        if self["retried"]:
            out["retried"] = self["retried"]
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
    """Tasks of a run and their state. ``finished``/``failed_try`` return the (key, record) pairs to
    yield: a key is yielded once; an image whose tries are all used up yields its failed record."""

    def __init__(self, tasks, summary: EngineSummary, max_tries: int = MAX_TRIES, log=print):
        self.n = len(tasks)
        self.queue = SceneQueue(tasks)
        self.summary, self.max_tries, self.log = summary, max_tries, log
        self.tries: dict[tuple, int] = {}
        self.done: set = set()

    @property
    def complete(self) -> bool:
        return len(self.done) >= self.n

    def finished(self, key, rec: dict) -> list:
        if key in self.done:
            return []
        self.done.add(key)
        return [(key, rec)]

    def failed_try(self, key, dets, why: str) -> list:
        self.tries[key] = self.tries.get(key, 0) + 1
        if self.tries[key] >= self.max_tries:
            self.summary["failed"] += 1
            self.summary.event(
                f"image {key[0]}/{key[1]} failed on every try ({self.tries[key]}); reported in _skips.md: {why}",
                self.log,
            )
            return self.finished(key, failed_record(key, self.tries[key], why))
        self.summary["retried"] += 1
        self.summary.event(
            f"image {key[0]}/{key[1]}: {why}; retried (try {self.tries[key] + 1} of {self.max_tries})", self.log
        )
        self.queue.push_front((key, dets))
        return []
