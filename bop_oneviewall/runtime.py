"""Process-level settings that make the CPU path faster without changing any value it computes.

**The allocator.** A refinement step on the CPU makes and frees tensors of a few MB (240 hypotheses x
500 points x 7 floats: 3.4 MB). glibc's malloc serves allocations above its mmap threshold (128 kB,
raised only as large blocks are freed) with fresh ``mmap`` pages and gives freed heap memory back to
the system above its trim threshold, so every step pays page faults to zero memory it just released:
on the 2-core dev machine about 15 % of a standard-mode detection's time went to the kernel.
:func:`tune_malloc` keeps blocks up to 32 MB on the heap and freed memory in the process
(``mallopt(M_MMAP_THRESHOLD, 32 MB)``, ``mallopt(M_TRIM_THRESHOLD, 512 MB)``): the same results, about
a fifth less time per detection there, and a peak memory within a few percent of before (the memory
kept is what the process used at its peak anyway). It also sets the equivalent environment variables
(``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``) for the processes this one starts (spawned
workers, Ray), unless they are set already.

The ``bop-oneviewall`` commands call it at start; in your own Python code call it once yourself.
Set ``BOP_ONEVIEWALL_MALLOC=default`` to keep the allocator's defaults. Only glibc (Linux) has these
settings: elsewhere it does nothing and returns False.
"""

from __future__ import annotations

import ctypes
import os
import sys

#: glibc's mallopt parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: the largest mmap threshold glibc accepts on 64-bit systems (HEAP_MAX_SIZE / 2)
MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 512 << 20
#: environment variable: "default" keeps the allocator as it is
ENV_SWITCH = "BOP_ONEVIEWALL_MALLOC"
_ENV = {"MALLOC_MMAP_THRESHOLD_": MMAP_THRESHOLD_BYTES, "MALLOC_TRIM_THRESHOLD_": TRIM_THRESHOLD_BYTES}
_PARAM = {"MALLOC_MMAP_THRESHOLD_": _M_MMAP_THRESHOLD, "MALLOC_TRIM_THRESHOLD_": _M_TRIM_THRESHOLD}


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL("libc.so.6")
        return libc if hasattr(libc, "mallopt") else None
    except OSError:  # not glibc (musl, ...)
        return None


def tune_malloc(children: bool = True) -> bool:
    """Keep freed memory for reuse in this process (module docstring); True when both settings are in
    force (taken by mallopt now, or read by glibc from the environment at start). A setting the
    environment already gives (``MALLOC_MMAP_THRESHOLD_``,
    ``MALLOC_TRIM_THRESHOLD_``, read by glibc at start) is left as the user chose it. ``children``: also
    put the settings into ``os.environ`` for the processes started from here on."""
    if os.environ.get(ENV_SWITCH, "").strip().lower() == "default":
        return False
    libc = _libc()
    if libc is None:
        return False
    ok = True
    for name, value in _ENV.items():
        if name in os.environ:  # the user's own setting, already applied by glibc at start
            continue
        ok = bool(libc.mallopt(_PARAM[name], ctypes.c_int(value))) and ok
        if children:
            os.environ[name] = str(value)
    return ok
