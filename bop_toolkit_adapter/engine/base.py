"""The ``Engine`` protocol: what the run's driver (``run.driver.run``) asks of the place where the
images of a run are estimated. ``InProcessEngine``, ``LocalEngine`` and ``RayEngine`` implement it
(``tests/adapter/test_workers.py`` checks that each does, method by method); a new engine is a
class with these members, registered in ``engine.ENGINES``.

The driver calls, in this order: ``prestart(n_images)`` as soon as it knows how many images there
are (start workers so they import the method while the driver reads its inputs; may do nothing),
``imap(spec, tasks)`` once, and ``close()`` at the end in every case (end whatever ``imap`` did not
use: pre-started workers of a fully resumed run or of an input error). It reads ``threads`` (torch
threads per worker, part of a run's identity: it goes into the ``WorkerSpec``) and ``summary``
(an ``EngineSummary``: ``postfix()`` for the progress bar as the run goes, ``to_dict()`` for
``_run.json``).
"""

from __future__ import annotations

from typing import Iterator, Protocol, runtime_checkable

from .book import EngineSummary
from .worker import Outcome, WorkerSpec


@runtime_checkable
class Engine(Protocol):
    """Where the images of a run are estimated (see the module docstring for the call order)."""

    #: the engine's name in ``_run.json`` and the log ("in-process", "local", "ray")
    name: str
    #: torch intra-op threads per worker (None = the default, 1)
    threads: int | None
    #: what the engine did (filled in as the run goes)
    summary: EngineSummary

    def prestart(self, n_images: int | None = None) -> None:
        """Start the workers for ``n_images`` images ahead of ``imap`` (optional work: may do nothing)."""
        ...

    def imap(self, spec: WorkerSpec, tasks: list) -> Iterator[Outcome]:
        """Estimate ``tasks`` [(key (scene_id, im_id), detections)] with ``engine.worker.ImageWorker``
        built from ``spec`` and yield a ``worker.WorkerResult`` (key, ImageRecord, memory) as images
        finish, each key exactly once, in any order. An image whose worker died or raised is retried
        (at most ``max_tries`` tries); one that failed every try yields a ``worker.WorkerFailure``.
        Nothing to do (no tasks): no method is built."""
        ...

    def close(self) -> None:
        """End what ``imap`` did not use (pre-started workers, a Ray instance this engine started)."""
        ...
