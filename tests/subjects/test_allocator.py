"""The allocator setting of isotonic's processes (subjects.allocator)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import subjects.allocator as allocator

ROOT = Path(__file__).resolve().parents[2]
GLIBC = sys.platform.startswith("linux") and allocator._mallopt() is not None

# Arrays of growing size made and dropped, as a session's blocks of different lengths are: with
# glibc's defaults each one above the (adaptive) mmap threshold is mapped afresh and unmapped.
_FAULTS = """
import ctypes, resource, numpy as np
# 4 KiB pages only (PR_SET_THP_DISABLE): with transparent huge pages a fault may map 2 MiB, and how
# many it does depends on the machine's free memory, not on the allocator.
ctypes.CDLL(None, use_errno=True).prctl(41, 1, 0, 0, 0)
{setup}
np.ones(10)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range(40):
    a = np.ones(1_000_000 + 25_000 * i)  # 8.0 to 15.8 MB
    a += 1.0
    del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(setup: str) -> int:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", _FAULTS.format(setup=setup)], capture_output=True, text=True, check=True, env=env, cwd=ROOT)
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not GLIBC, reason="glibc's mallopt only")
def test_freed_pages_are_reused_instead_of_faulted_in_again():
    default = _faults("")
    kept = _faults("from subjects.allocator import keep_freed_memory\nassert keep_freed_memory()")
    # 40 arrays of 2,000-3,900 pages each: with the defaults they are faulted in afresh (about
    # 116,000 faults here); with the setting only the heap's growth is (about 3,800).
    assert default > 15_000
    assert kept < default / 5


@pytest.mark.parametrize("environ", [{"MALLOC_TRIM_THRESHOLD_": "65536"}, {"MALLOC_MMAP_THRESHOLD_": "131072"},
                                     {"MALLOC_TOP_PAD_": "0"}, {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=65536"}])
def test_a_users_own_malloc_settings_are_kept(monkeypatch, environ):
    monkeypatch.setattr(allocator, "_DONE", {})
    called = []
    monkeypatch.setattr(allocator, "_mallopt", lambda: called.append(1) or (lambda p, v: 1))
    assert allocator.keep_freed_memory(environ) is False
    assert called == []


def test_other_glibc_tunables_do_not_count_as_a_malloc_choice(monkeypatch):
    monkeypatch.setattr(allocator, "_DONE", {})
    calls = []
    monkeypatch.setattr(allocator, "_mallopt", lambda: (lambda p, v: calls.append((p, v)) or 1))
    assert allocator.keep_freed_memory({"GLIBC_TUNABLES": "glibc.cpu.hwcap_mask=0"}) is True
    assert calls == [(allocator._M_MMAP_THRESHOLD, allocator.MMAP_THRESHOLD_BYTES), (allocator._M_TRIM_THRESHOLD, allocator.TRIM_THRESHOLD_BYTES)]
    # Once per process: a second call changes nothing more.
    assert allocator.keep_freed_memory({}) is True
    assert len(calls) == 2


def test_without_mallopt_nothing_is_changed(monkeypatch):
    monkeypatch.setattr(allocator, "_DONE", {})
    monkeypatch.setattr(allocator, "_mallopt", lambda: None)
    assert allocator.keep_freed_memory({}) is False


def test_a_refused_setting_is_reported(monkeypatch):
    monkeypatch.setattr(allocator, "_DONE", {})
    monkeypatch.setattr(allocator, "_mallopt", lambda: (lambda p, v: 0))  # mallopt returns 0 on error
    assert allocator.keep_freed_memory({}) is False
