"""Which start method worker processes get (subjects.workers)."""

from __future__ import annotations

import sys
import threading

import pytest

from subjects.errors import IsotonicError
from subjects.workers import START_METHOD_ENV, start_method, worker_context


@pytest.fixture(autouse=True)
def no_override(monkeypatch):
    monkeypatch.delenv(START_METHOD_ENV, raising=False)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forking is chosen on Linux only")
def test_forks_on_linux_while_only_the_main_thread_runs():
    if threading.active_count() != 1:
        pytest.skip("another test left a thread running")
    assert start_method() == "fork"
    assert worker_context().get_start_method() == "fork"


def test_spawns_while_another_thread_runs():
    release = threading.Event()
    t = threading.Thread(target=release.wait)
    t.start()
    try:
        assert start_method() == "spawn"
    finally:
        release.set()
        t.join()


def test_the_environment_chooses_when_set(monkeypatch):
    monkeypatch.setenv(START_METHOD_ENV, "spawn")
    assert start_method() == "spawn"


def test_an_unknown_method_in_the_environment_is_refused_clearly(monkeypatch):
    monkeypatch.setenv(START_METHOD_ENV, "teleport")
    with pytest.raises(IsotonicError, match=r"ISOTONIC_START_METHOD='teleport'.*use one of .*spawn"):
        start_method()
