"""The outputs of an evaluation, written as one set: one eval per ``--out`` folder at a time
(``<out>/eval.lock``, runlock.RunLock: a second eval is refused naming the first, the lock of a
killed one is taken over), every file written into a hidden staging folder inside ``--out``
(``.staging-<pid>-*``, never a final name) and published together at the end: the previous set's
files are removed and the new ones renamed in (same file system: each rename atomic), with SIGINT /
SIGTERM held back for those few renames, the scores JSON last. An eval that fails, is interrupted
(Ctrl-C, SIGTERM) or scores nothing removes its staging folder and leaves the previous set as it
was; the staging folder of a killed (``kill -9``) eval is removed by the next eval into the folder.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from ..errors import BopInputError
from ..integrity.interrupt import deferred_signals
from ..integrity.runlock import RunLock, stale_message

STAGING_PREFIX = ".staging-"
LOCK_NAME = "eval.lock"
#: published last: a reader that finds it finds the rest of its set
LAST = ("scores_bop19.json", "scores_bop24.json")


class Staging:
    """A hidden folder inside ``out_dir`` where an eval writes its outputs (``path(name)``), then
    :meth:`publish` moves them into ``out_dir`` together, or :meth:`discard` drops them."""

    def __init__(self, out_dir):
        self.out = Path(out_dir)
        self.dir = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-", dir=self.out))

    def path(self, name: str) -> Path:
        return self.dir / name

    def publish(self, stale: Iterable[str] = ()) -> list[Path]:
        """Move every staged file and folder into ``out_dir`` (replacing one of the same name) and
        remove the ``stale`` names (outputs of an earlier eval that this one does not write), all
        with SIGINT / SIGTERM held back. Returns the published paths."""
        names = sorted(p.name for p in self.dir.iterdir() if not p.name.startswith("."))
        names.sort(key=lambda n: n in LAST)  # the scores JSON last
        out = []
        with deferred_signals():
            for name in set(stale) - set(names):
                _remove(self.out / name)
            for name in names:
                src, dst = self.dir / name, self.out / name
                if src.is_dir() and dst.exists():  # a folder (overlays/): swap, then drop the old one
                    old = self.dir / f".old-{name}"
                    os.rename(dst, old)
                os.replace(src, dst)
                out.append(dst)
            self.discard()
        return out

    def discard(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def check_out_dir(out_dir) -> Path:
    """``--out`` of an eval: a folder (made when missing) that this process can write; else
    BopInputError naming it."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BopInputError("--out must be a folder (the eval writes several files into it), this is a file", out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BopInputError(f"--out: cannot make the folder ({exc.strerror or exc})", out) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise BopInputError("--out: the folder is not writable", out)
    return out


@contextmanager
def eval_outputs(out_dir, log=print) -> Iterator[Staging]:
    """Lock ``out_dir`` for this eval, remove staging folders of killed evals, and yield a
    :class:`Staging`; whatever was not published when the block ends (an error, an interrupt) is
    removed, and the lock released."""
    out = check_out_dir(out_dir)
    with RunLock(out / "eval", lock_file=out / LOCK_NAME, what="eval") as lock:
        if lock.stale:
            log(stale_message(lock.stale, lock.path))
        for old in out.glob(f"{STAGING_PREFIX}*"):  # this process holds the lock: no live eval owns them
            shutil.rmtree(old, ignore_errors=True)
        staging = Staging(out)
        try:
            yield staging
        finally:
            staging.discard()
