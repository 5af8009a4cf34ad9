"""Exclusive output of a run: one writer per ``--out``.

The lock is ``<out stem>.lock`` beside the results CSV. It is held with an OS-level lock
(``fcntl.flock``, exclusive, non-blocking) for the whole run; the file also holds who took it
(pid, host, start time, command line) as JSON, for the message a second run gets. The kernel drops
an flock when its process ends, however it ends (``kill -9`` included), so a lock file left by a
dead process is stale by construction: the next run gets the flock, reports the takeover and
rewrites the holder. Releasing removes the file.

Race-free takeover: after the flock is obtained, the path must still name the locked inode (a
releasing run may have removed the file in between); otherwise the lock is taken again on the new
file.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from ..errors import BopInputError


def lock_path(out_csv: str | os.PathLike) -> Path:
    """The lock file of a run writing ``out_csv``: ``<stem>.lock`` beside it."""
    out_csv = Path(out_csv)
    return out_csv.with_name(out_csv.stem + ".lock")


def _read_holder(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = b""
        while chunk := os.read(fd, 65536):
            data += chunk
        return json.loads(data.decode("utf-8")) if data.strip() else {}
    except (OSError, ValueError):
        return {}


def _describe(holder: dict) -> str:
    if not holder:
        return "another process (no details recorded)"
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    return (
        f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')}, started {when}, "
        f"command: {holder.get('command', '?')}"
    )


class RunLock:
    """Exclusive lock on the outputs of ``out_csv`` (context manager).

    ``acquire()`` raises BopInputError naming the holder when another live process (or another
    RunLock of this process: the lock is not re-entrant, the run's driver takes it once) has it;
    ``stale`` is the holder record of a dead process whose lock was taken over (else None).
    """

    def __init__(self, out_csv: str | os.PathLike, command: str | None = None, lock_file=None, what: str = "run"):
        #: ``lock_file``: lock this file instead of ``<out stem>.lock`` (eval: ``<out dir>/eval.lock``);
        #: ``what``: the command named in the refusal ("another run is writing these outputs")
        self.path = Path(lock_file) if lock_file is not None else lock_path(out_csv)
        self.what = what
        self.command = command if command is not None else " ".join(sys.argv)
        self.fd: int | None = None
        self.stale: dict | None = None

    def acquire(self) -> "RunLock":
        for _ in range(20):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise BopInputError(
                    f"another {self.what} is writing these outputs: {_describe(holder)}. Wait for it to finish, stop "
                    f"it (kill {holder.get('pid', 'PID')}), or write elsewhere with another --out",
                    self.path,
                ) from None
            except OSError as exc:
                os.close(fd)
                raise BopInputError(f"cannot lock the output ({exc.strerror})", self.path) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # removed by a run that was releasing it: lock the new file
                os.close(fd)
                continue
            old = _read_holder(fd)
            if old and old.get("pid") != os.getpid():
                self.stale = old
            record = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "command": self.command}
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, (json.dumps(record) + "\n").encode("utf-8"))
            os.fsync(fd)
            self.fd = fd
            return self
        raise BopInputError("could not lock the output (the lock file keeps changing)", self.path)

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.unlink(self.path)  # while still holding the flock: a waiting run re-checks the inode
        except FileNotFoundError:
            pass
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def stale_message(stale: dict, path: Path) -> str:
    """The log line for a taken-over lock of a dead process."""
    return f"took over a stale lock {path} of a run that is no longer running ({_describe(stale)})"
