"""The C allocator of a process that simulates and analyses sessions: freed memory kept for reuse.

glibc's ``malloc`` serves a request above its mmap threshold with fresh pages from the kernel and
hands them back when the block is freed, and it trims the top of its heap back to the kernel once
more than its trim threshold (128 KiB) lies free there. The threshold starts at 128 KiB and rises
towards 32 MiB only as such blocks are freed. A session's simulation and analysis make and drop
arrays of megabytes hundreds of times over: the EMG of a session alone is about 940,000 samples at
2 kHz (7.5 MB per float64 array). Every page that goes back to the kernel comes back as a page
fault and a page of zeros.

Measured on the project's reference machine (2 cores), per nine-muscle virtual subject
(``protocol.virtual.virtual_subject``):

- with glibc's defaults: 7,000-9,000 page faults, 22 ms of system time, 390-410 ms in all;
- with :func:`keep_freed_memory`: 100-400 faults, 2-4 ms of system time, 360-365 ms in all.

The numbers a session produces do not change (checked bit for bit on virtual subjects, MCAP files
and their analyses); only where its arrays live does.

What it costs: the process keeps the pages it has freed (its resident size stays near its peak,
a few hundred MB for a session) until it exits, instead of handing them back between arrays.
That suits the short-lived processes of ``isotonic`` commands and their workers.

A lab that has chosen its own allocator settings keeps them: when the environment sets any of
glibc's ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_`` or ``MALLOC_TOP_PAD_``, or names
a ``glibc.malloc`` tunable in ``GLIBC_TUNABLES``, nothing is changed. (Dask's nanny starts its
workers with ``MALLOC_TRIM_THRESHOLD_=65536``; ``protocol.power``'s LocalCluster removes it, so
this applies there.) On a C library without glibc's ``mallopt`` (macOS, Windows, musl) nothing is
changed either.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["MMAP_THRESHOLD_BYTES", "TRIM_THRESHOLD_BYTES", "keep_freed_memory"]

#: Blocks up to this size come from the heap, not from fresh pages: glibc's largest allowed mmap
#: threshold on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``, 32 MiB); an array above it (none
#: of a session's is) is still mapped and unmapped on its own.
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
#: The heap's free top is handed back to the kernel only past this much (1 GiB: never, for a
#: session's process).
TRIM_THRESHOLD_BYTES = 1024 * 1024 * 1024

# mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")
_DONE: dict[int, bool] = {}  # process id -> what keep_freed_memory did there


def _user_chose(environ) -> bool:
    return any(name in environ for name in _USER_SETTINGS) or "glibc.malloc." in environ.get("GLIBC_TUNABLES", "")


def _mallopt():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        gnu = ctypes.CFUNCTYPE(ctypes.c_char_p)(("gnu_get_libc_version", libc))  # glibc only (not musl)
        gnu()
        fn = libc.mallopt
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return fn


def keep_freed_memory(environ=None) -> bool:
    """Make this process's ``malloc`` keep and reuse the pages of freed arrays (see the module doc).

    Idempotent and cheap after the first call in a process (a forked child inherits the setting
    and records its own call). Call it where a process starts its work: a command's entry point,
    a worker's initializer, a task that may be a worker's first.

    Parameters
    ----------
    environ : mapping, optional
        The environment to consult (default ``os.environ``).

    Returns
    -------
    bool
        True when the settings are in effect (set now or earlier in this process), False when they
        were left alone: the user's own ``MALLOC_*`` settings, or no glibc.
    """
    pid = os.getpid()
    if pid in _DONE:
        return _DONE[pid]
    env = os.environ if environ is None else environ
    done = False
    if not _user_chose(env):
        mallopt = _mallopt()
        if mallopt is not None:
            # The mmap threshold first: setting either one fixes both (glibc stops adjusting them).
            done = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    _DONE[pid] = done
    return done
