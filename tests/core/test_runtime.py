"""bop_oneviewall/runtime.py: the allocator settings are taken by glibc, passed on to child processes,
left alone where the user chose them, and not made at all with BOP_ONEVIEWALL_MALLOC=default."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bop_oneviewall import runtime

ROOT = Path(__file__).resolve().parents[2]
GLIBC = runtime._libc() is not None
NAMES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def _child(code: str, **env) -> dict:
    """Run ``code`` (which prints one JSON object) in a fresh interpreter with only ``env`` set of
    the variables this module reads."""
    e = {k: v for k, v in os.environ.items() if k not in NAMES + (runtime.ENV_SWITCH,)}
    e.update(PYTHONPATH=str(ROOT), **env)
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=e, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


_SHOW = "import os, json; print(json.dumps({k: os.environ.get(k) for k in %r}))" % (NAMES,)  # noqa: UP031
PROBE = f"""
    import json, subprocess, sys
    from bop_oneviewall.runtime import tune_malloc
    ok = tune_malloc()
    # what a process started from here sees
    child = subprocess.run([sys.executable, "-c", {_SHOW!r}], capture_output=True, text=True).stdout
    print(json.dumps({{"ok": ok, "child": json.loads(child)}}))
"""


@pytest.mark.skipif(not GLIBC, reason="the allocator settings exist in glibc (Linux) only")
def test_settings_taken_and_passed_to_children():
    out = _child(PROBE)
    assert out["ok"] is True
    assert out["child"] == {
        "MALLOC_MMAP_THRESHOLD_": str(runtime.MMAP_THRESHOLD_BYTES),
        "MALLOC_TRIM_THRESHOLD_": str(runtime.TRIM_THRESHOLD_BYTES),
    }


@pytest.mark.skipif(not GLIBC, reason="the allocator settings exist in glibc (Linux) only")
def test_a_users_own_setting_is_kept():
    out = _child(PROBE, MALLOC_TRIM_THRESHOLD_="1048576")
    assert out["ok"] is True
    assert out["child"]["MALLOC_TRIM_THRESHOLD_"] == "1048576"
    assert out["child"]["MALLOC_MMAP_THRESHOLD_"] == str(runtime.MMAP_THRESHOLD_BYTES)


def test_switched_off():
    out = _child(PROBE, **{runtime.ENV_SWITCH: "default"})
    assert out == {"ok": False, "child": {k: None for k in NAMES}}


def test_without_glibc_nothing_happens(monkeypatch):
    monkeypatch.setattr(runtime, "_libc", lambda: None)
    for k in NAMES:
        monkeypatch.delenv(k, raising=False)
    assert runtime.tune_malloc() is False
    assert all(k not in os.environ for k in NAMES)
