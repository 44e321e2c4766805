"""Which start method worker processes get (subjects.workers)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from subjects.errors import IsotonicError
from subjects.workers import START_METHOD_ENV, start_method


@pytest.fixture(autouse=True)
def no_override(monkeypatch):
    monkeypatch.delenv(START_METHOD_ENV, raising=False)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forking is chosen on Linux only")
def test_forks_on_linux_while_only_the_main_thread_runs():
    # A fresh interpreter: in this one, other tests may have left threads running.
    code = "from subjects.workers import start_method, worker_context; print(start_method(), worker_context().get_start_method())"
    env = {k: v for k, v in os.environ.items() if k != START_METHOD_ENV}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.stdout.split() == ["fork", "fork"]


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
