"""How worker processes start: the cohort's recording workers and the folder analysis's workers.

Here, in the package every other one imports, so that ``protocol`` and ``analysis`` share one rule.

A spawned worker starts a fresh interpreter and imports numpy, scipy, pandas, Arrow and numba
again, then loads the package's compiled kernels from numba's cache: about 1.5 s of CPU per worker
on this project's reference machine, which for a 20-subject cohort on 2 cores is a tenth of the
whole run. A forked worker starts with all of that already in memory. Forking is safe only where
nothing else can hold a lock at the moment of the fork, so :func:`start_method` forks only

* on Linux (macOS system libraries are not fork-safe, and Windows has no fork), and
* when this process runs no Python thread besides the main one (a progress bar's refresh
  thread, a live-view server or a pool's management thread could hold the stdout lock or a
  queue's lock, which a forked child would inherit held and never see released).

The native threads numpy's and scipy's OpenBLAS and Arrow's jemalloc start at import are no
obstacle: those libraries register fork handlers (``pthread_atfork``) that put their threads and
locks in order around a fork.
Callers therefore start their pools before they start any thread of their own; a pool whose
processes are forked starts them all at once, before its management thread
(``concurrent.futures``, CPython gh-90622).

The environment variable ``ISOTONIC_START_METHOD`` (``fork``, ``spawn`` or ``forkserver``)
overrides the rule, for a lab whose environment makes forking unsafe in a way this cannot see
(an OpenMP runtime, a debugger). Which method starts a worker changes no result: every subject's
and session's numbers derive from their seeds alone.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading

from subjects.errors import IsotonicError

__all__ = ["START_METHOD_ENV", "start_method", "worker_context"]

#: Environment variable that chooses the start method, overriding :func:`start_method`'s rule.
START_METHOD_ENV = "ISOTONIC_START_METHOD"


def start_method() -> str:
    """The start method for worker processes created now: ``"fork"`` on Linux while only the main
    thread runs, else ``"spawn"``; ``$ISOTONIC_START_METHOD`` when set.

    Raises
    ------
    IsotonicError
        ``$ISOTONIC_START_METHOD`` names a method this platform does not have.
    """
    forced = os.environ.get(START_METHOD_ENV, "").strip()
    if forced:
        known = multiprocessing.get_all_start_methods()
        if forced not in known:
            raise IsotonicError(f"{START_METHOD_ENV}={forced!r} is not a start method here; use one of {', '.join(known)} (or unset it)")
        return forced
    if sys.platform.startswith("linux") and threading.active_count() == 1:
        return "fork"
    return "spawn"


def worker_context():
    """The ``multiprocessing`` context of :func:`start_method`, for ``ProcessPoolExecutor(mp_context=...)``."""
    return multiprocessing.get_context(start_method())
