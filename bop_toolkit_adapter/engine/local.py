"""Engines on this machine: in the driver process (``--workers 1``) and a pool of worker processes.

Both yield a ``worker.WorkerResult`` (or, for an image that failed on every try, a
``worker.WorkerFailure``) as images finish; the driver (``run.run``) is the only writer of the
cache and the CSV. The pool is our own process management (one ``multiprocessing`` Pipe per worker,
``spawn`` start), not ``multiprocessing.Pool`` (which hangs when a worker is killed) nor
``ProcessPoolExecutor`` (a killed worker breaks the whole pool and does not say which image it
held): the driver knows which image each worker holds, so a worker that dies (SIGKILL, OOM killer)
costs only its one image, which is retried on another worker (at most ``max_tries`` tries, then
reported as a skip), and the worker is replaced. Nothing is duplicated: each image is in flight on
at most one worker and yielded once.

The workers are started ahead (``prestart``, as soon as the run knows how many images it has): they
import torch and the method while the driver loads the detections and references, then get the spec.

Images are fed one at a time per worker, grouped by scene: a free worker takes the next image of
the scene it worked on, else of a scene no other worker is on (the scene's files stay in its cache).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Iterator

from ..errors import BopInputError
from .book import MAX_TRIES, Book, EngineSummary
from .worker import (
    ImageWorker,
    Outcome,
    WorkerError,
    WorkerFailure,
    WorkerResult,
    WorkerSpec,
    memory_mb,
    prefetch_references,
    set_threads,
    strip_task,
    warm_imports,
)


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask; cgroup quotas are not read)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


class InProcessEngine:
    """``--workers 1``: today's path, in the driver process, images in order. A failing image
    (an exception) is tried ``max_tries`` times, then reported as a skip."""

    name = "in-process"

    def __init__(self, threads: int | None = 1, max_tries: int = MAX_TRIES, log=print):
        self.threads, self.max_tries, self.log = threads, max_tries, log
        self.summary = EngineSummary(self.name, 1, threads)

    def prestart(self, n_images: int | None = None) -> None:
        """Nothing to start ahead: the method is built in this process when the images come."""

    def close(self) -> None:
        pass

    def imap(self, spec: WorkerSpec, tasks) -> Iterator[Outcome]:
        if not tasks:  # a fully resumed run: no method to build
            return
        before = set_threads(self.threads)
        self.summary.start()
        try:
            worker = ImageWorker(spec, check=False)
            self.summary.ready()
            for key, dets in tasks:
                for attempt in range(1, self.max_tries + 1):
                    out = worker.safe_call(key, dets)
                    if isinstance(out, WorkerResult):
                        break
                    self.summary.event(
                        f"image {key[0]}/{key[1]} failed (try {attempt} of {self.max_tries}): {out.message}", self.log
                    )
                    self.summary.retried += attempt < self.max_tries
                if isinstance(out, WorkerResult):
                    n_done = self.summary.memory_mb.get("driver", {}).get("images", 0) + 1
                    self.summary.memory("driver", out.memory_mb, n_done)
                    yield out
                else:
                    self.summary.failed += 1
                    yield WorkerFailure(key, self.max_tries, out.message)
        finally:
            self.summary.stop()
            set_threads(before)


def worker_gpus() -> list[str]:
    """The GPUs the local workers are spread over, round-robin (``CUDA_VISIBLE_DEVICES`` of each
    worker): the visible ones when there are two or more, else none (all workers see the same)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        ids = [x.strip() for x in env.split(",") if x.strip()]
    else:
        import torch

        ids = [str(i) for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else []
    return ids if len(ids) > 1 else []


@dataclass(frozen=True)
class WorkerReady:
    """A pool worker's first message: the method is built (its ``pid``, ``memory_mb`` then)."""

    pid: int
    memory_mb: dict


@dataclass(frozen=True)
class WorkerInitError:
    """A pool worker's only message when it could not build the method ("Type: message")."""

    message: str


def _worker_main(conn, spec_bytes: bytes | None) -> None:
    """A pool worker: build the method once, then answer (key, dets) until None/EOF. Pre-started
    (``spec_bytes`` None): import the method first, then wait for the spec on the pipe. It sends
    WorkerReady (or WorkerInitError), then one ``ImageWorker.safe_call`` answer (WorkerResult or
    WorkerError) per image."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
    if spec_bytes is None:
        try:
            warm_imports()
        except Exception:  # unpickling the spec meets the same error and reports it below
            pass
        try:
            spec_bytes = conn.recv()
        except (EOFError, OSError):
            return
        if spec_bytes is None:  # not needed after all (a resumed run, an input error)
            return
    try:
        worker = ImageWorker(pickle.loads(spec_bytes))
    except BaseException as exc:  # report, do not hang the driver
        conn.send(WorkerInitError(f"{type(exc).__name__}: {exc}"))
        return
    conn.send(WorkerReady(os.getpid(), memory_mb()))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        conn.send(worker.safe_call(*msg))


class _Slot:
    """The driver's view of one worker process."""

    def __init__(self, wid: int, proc, conn):
        self.wid, self.proc, self.conn = wid, proc, conn
        self.ready = False
        self.task = None  # (key, dets) in flight
        self.last_scene = None
        self.n_images = 0

    @property
    def name(self) -> str:
        return f"worker {self.wid} (pid {self.proc.pid})"


def _exit_text(proc) -> str:
    code = proc.exitcode
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _discard(slots) -> None:
    """End pre-started workers that never got the spec: they hold nothing, so they are killed
    (not asked to finish their imports first: an input error is reported at once)."""
    for slot in slots:
        if slot.proc.is_alive():
            slot.proc.kill()
    for slot in slots:
        slot.proc.join(5)
        slot.conn.close()


class LocalEngine:
    """``--workers N``: N worker processes on this machine, each holding the method once."""

    name = "local"

    def __init__(
        self, workers: int, threads: int | None = 1, max_tries: int = MAX_TRIES, log=print, start_method: str = "spawn"
    ):
        self.workers = max(1, int(workers))
        self.threads, self.max_tries, self.log = threads, max_tries, log
        self.ctx = mp.get_context(start_method)
        self.summary = EngineSummary(self.name, self.workers, threads)
        self._next_wid = 0
        self.pids: list[int] = []  # every worker process started (for tests and the log)
        self.gpus = worker_gpus()
        self._warm: list[_Slot] = []  # started by prestart(), waiting for the spec

    def prestart(self, n_images: int | None = None) -> None:
        """Start the worker processes now, without the spec: they import torch and the method while
        the driver is still loading the dataset, detections and references (``run`` calls this as
        soon as it knows how many images there are); ``imap`` sends them the spec. ``close()``
        stops any that ``imap`` did not use."""
        n = self.workers if n_images is None else min(self.workers, max(1, int(n_images)))
        while len(self._warm) < n:
            self._warm.append(self._start(None))
        self.summary.extra["prestarted"] = len(self._warm)

    def close(self) -> None:
        """Stop the pre-started workers that no image needed (a fully resumed run, an input error)."""
        warm, self._warm = self._warm, []
        _discard(warm)

    def _start(self, spec_bytes: bytes | None) -> _Slot:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(
            target=_worker_main, args=(child, spec_bytes), daemon=True, name=f"bop-oneviewall-worker-{self._next_wid}"
        )
        try:  # the child inherits SIG_IGN for SIGINT across exec, so Ctrl-C never hits it mid-start
            old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        except ValueError:  # not the main thread
            old = None
        env_before = os.environ.get("CUDA_VISIBLE_DEVICES")
        if self.gpus:  # several GPUs: worker i on GPU i mod n (its environment at exec)
            os.environ["CUDA_VISIBLE_DEVICES"] = self.gpus[self._next_wid % len(self.gpus)]
        try:
            proc.start()
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
            if self.gpus:
                if env_before is None:
                    os.environ.pop("CUDA_VISIBLE_DEVICES", None)
                else:
                    os.environ["CUDA_VISIBLE_DEVICES"] = env_before
        child.close()
        self._next_wid += 1
        self.pids.append(proc.pid)
        return _Slot(self._next_wid - 1, proc, parent)

    def imap(self, spec: WorkerSpec, tasks) -> Iterator[Outcome]:
        tasks = [strip_task(k, d) for k, d in tasks]
        if not tasks:
            return
        self.summary.start()
        prefetch_references(spec.references, tasks)
        spec_bytes = pickle.dumps(spec)
        n = min(self.workers, len(tasks))
        self.summary.workers = n
        book = Book(tasks, self.summary, self.max_tries, self.log)
        slots, unused = self._warm[:n], self._warm[n:]
        self._warm = []
        _discard(unused)
        for slot in slots:  # pre-started: they read the spec once their imports are done
            try:
                slot.conn.send(spec_bytes)
            except (BrokenPipeError, OSError):
                pass  # it died: its sentinel says so and it is replaced below
        slots += [self._start(spec_bytes) for _ in range(n - len(slots))]
        respawns_left = 2 * n + self.max_tries
        try:
            while not book.complete:
                self._feed(slots, book.queue)
                ready = wait([s.conn for s in slots] + [s.proc.sentinel for s in slots])
                for slot in list(slots):
                    if slot.conn not in ready and slot.proc.sentinel not in ready:
                        continue
                    yield from self._drain(slot, book)
                    if not slot.proc.is_alive() or slot.conn.closed:
                        slots.remove(slot)
                        yield from self._died(slot, book)
                while len(slots) < n and len(book.queue):
                    if respawns_left <= 0:
                        raise BopInputError(
                            f"local workers keep dying ({self.summary.worker_deaths} deaths: "
                            f"{'; '.join(self.summary.events[-3:])})"
                        )
                    respawns_left -= 1
                    slots.append(self._start(spec_bytes))
        finally:
            self._stop(slots)
            self.summary.stop()

    def _feed(self, slots, queue):
        for slot in slots:
            if slot.ready and slot.task is None and len(queue):
                key, dets = queue.take(slot.last_scene, {s.last_scene for s in slots if s.task is not None})
                slot.task = (key, dets)
                slot.last_scene = int(key[0])
                try:
                    slot.conn.send((key, dets))
                except (BrokenPipeError, OSError):
                    pass  # it died: its sentinel says so next

    def _drain(self, slot: _Slot, book: Book) -> list[Outcome]:
        """Read everything the worker sent; returns the outcomes to yield."""
        out = []
        while not slot.conn.closed:
            try:
                if not slot.conn.poll():
                    break
                msg = slot.conn.recv()
            except (EOFError, OSError):
                slot.conn.close()
                break
            if isinstance(msg, WorkerReady):
                slot.ready = True
                self.summary.ready()
            elif isinstance(msg, WorkerInitError):
                raise BopInputError(f"{slot.name} could not start: {msg.message}")
            else:
                key, dets = slot.task
                slot.task = None
                if isinstance(msg, WorkerResult):
                    slot.n_images += 1
                    self.summary.memory(slot.name, msg.memory_mb, slot.n_images)
                    out += book.finished(msg)
                elif isinstance(msg, WorkerError):
                    out += book.failed_try(key, dets, f"{slot.name}: {msg.message}")
                else:
                    raise TypeError(f"{slot.name} sent an unknown message: {type(msg).__name__}")
        return out

    def _died(self, slot: _Slot, book: Book) -> list[Outcome]:
        slot.proc.join(5)
        if slot.proc.is_alive():  # its pipe broke but it runs on: it cannot be fed any more
            slot.proc.kill()
            slot.proc.join(5)
        self.summary.worker_deaths += 1
        what = f"{slot.name} died ({_exit_text(slot.proc)})"
        if slot.task is None:
            self.summary.event(f"{what} holding no image; replaced", self.log)
            return []
        key, dets = slot.task
        slot.task = None
        return book.failed_try(key, dets, f"{what} while on it")

    def _stop(self, slots):
        for slot in slots:
            try:
                slot.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for slot in slots:
            slot.proc.join(2)
            if slot.proc.is_alive():
                slot.proc.kill()
                slot.proc.join(5)
            slot.conn.close()
