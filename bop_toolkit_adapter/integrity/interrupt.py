"""Signals of a long command: SIGTERM ends it as Ctrl-C does (a ``KeyboardInterrupt`` in the main
thread, so that ``finally`` blocks clean up and the exit status is 130), a few renames run with
both signals held back, and forked worker processes die with their parent."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import threading

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM (``kill``, a batch system's time limit) raises KeyboardInterrupt in
    the main thread, as Ctrl-C does; the previous handler is restored after. A no-op outside the
    main thread (signal handlers can only be set there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def deferred_signals():
    """SIGINT and SIGTERM held back (``pthread_sigmask``) for the block and delivered after it: the
    block (a few renames that publish a set of files) is never cut in the middle by them."""
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover (not POSIX)
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _die_with_parent(parent_pid: int) -> None:
    """Linux: ask the kernel to send SIGTERM to this process when its parent ends (however it ends,
    ``kill -9`` included); elsewhere nothing. Ends at once when the parent is already gone."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # pragma: no cover (not Linux)
        pass
    if os.getppid() != parent_pid:  # the parent ended before the request above
        os._exit(1)


def worker_signals(parent_pid: int) -> None:
    """For a forked worker process (a pool's initializer): SIGTERM ends it at once (the default
    action, not the parent's KeyboardInterrupt handler it inherited), SIGINT is ignored (Ctrl-C
    reaches the whole process group; the parent handles it and ends the workers) and the worker
    ends when its parent does, so that none is left orphaned."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent_pid)
