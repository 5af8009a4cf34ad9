"""integrity/fast_exit.py: a command ends at once, yet its atexit handlers run, its streams are
flushed and its exit status is kept; a running non-daemon thread, or the opt-out variable, gives the
ordinary exit."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bop_toolkit_adapter.integrity.fast_exit import NORMAL_EXIT_ENV, exit_now

ROOT = Path(__file__).resolve().parents[2]


def _run(code: str, **env) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k != NORMAL_EXIT_ENV}  # the caller's setting only
    e.update(PYTHONPATH=str(ROOT), **env)
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=e, timeout=120
    )


def test_handlers_run_streams_flushed_status_kept():
    r = _run(
        """
        import atexit, sys
        from bop_toolkit_adapter.integrity.fast_exit import exit_now
        atexit.register(lambda: print("handler ran"))
        print("buffered output", end="")  # no newline: still in the buffer of a pipe
        sys.stderr.write("to stderr")
        exit_now(3)
        print("never")
        """
    )
    assert r.returncode == 3
    assert r.stdout == "buffered outputhandler ran\n"
    assert r.stderr == "to stderr"


def test_a_running_thread_gets_the_ordinary_exit():
    r = _run(
        """
        import threading, time
        from bop_toolkit_adapter.integrity.fast_exit import exit_now
        def late():
            time.sleep(0.3)
            print("thread finished", flush=True)
        threading.Thread(target=late).start()
        exit_now(5)
        """
    )
    assert r.returncode == 5
    assert "thread finished" in r.stdout  # the interpreter waited for it, as without exit_now


@pytest.mark.parametrize("value, fast", [("1", False), ("0", True), ("", True)])
def test_opt_out_variable(value, fast):
    # the ordinary exit runs the interpreter's shutdown: an object's __del__ at module teardown shows it
    r = _run(
        """
        import sys
        from bop_toolkit_adapter.integrity.fast_exit import exit_now
        class Loud:
            def __del__(self):
                sys.stdout.write("teardown")
        keep = Loud()
        exit_now(0)
        """,
        **{NORMAL_EXIT_ENV: value},
    )
    assert r.returncode == 0
    assert ("teardown" in r.stdout) is not fast


def test_in_process_none_is_zero_and_normal_exit_raises(monkeypatch):
    monkeypatch.setenv(NORMAL_EXIT_ENV, "1")
    with pytest.raises(SystemExit) as info:
        exit_now(None)
    assert info.value.code == 0


def test_console_script_keeps_the_commands_status(tmp_path):
    # a CSV that does not exist: the command reports it in one line and ends with a non-zero status
    missing = tmp_path / "missing.csv"
    r = _run(
        f"""
        import sys
        sys.argv = ["bop-oneviewall", "check", "--dataset", "lmo", "{missing}"]
        from bop_toolkit_adapter.cli import console_main
        console_main()
        """
    )
    assert r.returncode != 0, r.stdout + r.stderr
    assert "missing.csv" in r.stdout + r.stderr
    assert "Traceback" not in r.stderr
