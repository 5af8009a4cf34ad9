"""Ending a command without the interpreter's teardown of its modules.

After a command has done all its work (outputs written and published, locks released, workers
joined), CPython still tears down every imported module before the process ends. With torch, scipy
and matplotlib imported that is about 1,100 modules and, measured on the 2-core dev machine, 0.4 to
0.7 s of wall time in which nothing is written: a visible share of a 10-second ``eval``. :func:`exit_now`
does what that shutdown does that matters (the ``atexit`` handlers: multiprocessing's finalizers, logging,
Ray, coverage; the flush of stdout and stderr) and then ends the process at once (``os._exit``).

It falls back to the ordinary exit (``SystemExit``) when a thread that is not a daemon is still
running (the interpreter would wait for it) or when ``BOP_ONEVIEWALL_NORMAL_EXIT`` is set (for tools
that hook the interpreter's own shutdown). The command-line entry points call it; ``cli.main`` itself
returns its code, so calling it in a test (or from Python) never ends that process.
"""

from __future__ import annotations

import atexit
import os
import sys
import threading

#: set (to anything but "" or "0") to end commands through the ordinary interpreter shutdown
NORMAL_EXIT_ENV = "BOP_ONEVIEWALL_NORMAL_EXIT"


def _others_running() -> bool:
    """Whether a thread other than the main one, and not a daemon, is alive (a normal exit waits for it)."""
    main = threading.main_thread()
    return any(t is not main and not t.daemon and t.is_alive() for t in threading.enumerate())


def exit_now(code: int | None) -> None:
    """End the process with exit status ``code`` (None = 0): the ``atexit`` handlers run, stdout and
    stderr are flushed, then ``os._exit``. Raises ``SystemExit(code)`` instead (the ordinary exit) when
    :data:`NORMAL_EXIT_ENV` is set or a non-daemon thread is still running."""
    code = 0 if code is None else int(code)
    if os.environ.get(NORMAL_EXIT_ENV, "") not in ("", "0") or _others_running():
        raise SystemExit(code)
    run_handlers = getattr(atexit, "_run_exitfuncs", None)
    if run_handlers is None:  # pragma: no cover (not CPython)
        raise SystemExit(code)
    try:
        run_handlers()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (AttributeError, OSError, ValueError):  # closed or replaced stream: nothing to flush
                pass
        os._exit(code)
