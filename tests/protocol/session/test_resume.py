"""Nothing lost, nothing mixed: the session lock, the options a resumption must repeat, and Ctrl-C
on a parallel cohort."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol.session.program import RECORDED_OPTIONS, SessionConfig, SessionLock, build_program, run_program
from protocol.session.run import run_session
from protocol.session.schedule import ProtocolSettings
from protocol.session.simulated import SimulatedPlant
from sessions.layout import session_dir, session_segments
from sessions.reader import read_session
from subjects.errors import IsotonicError

QUICK = ProtocolSettings(reps_per_set=1, practice_reps=0, rest_s=0.0, include_benchmark=False)


class _KilledAfterFirstBlock(SimulatedPlant):
    """A simulated plant whose process 'dies' after recording its first block (the file is closed
    without the session's end, as after a Ctrl-C)."""

    def run(self, blocks, sink, progress):
        super().run(blocks[:1], sink, progress)
        raise KeyboardInterrupt


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    root = tmp_path_factory.mktemp("interrupted")
    config = SessionConfig(subject_id=1, seed=9, out_dir=root, protocol=QUICK)
    with pytest.raises(KeyboardInterrupt):
        run_program(build_program(config), _KilledAfterFirstBlock(config))
    return config


def test_a_resumption_refuses_every_option_that_differs_naming_them(interrupted, tmp_path):
    config = interrupted
    changed = dataclasses.replace(config, protocol=dataclasses.replace(QUICK, reps_per_set=2, rest_s=1.0), emg_fs_hz=8000.0)
    with pytest.raises(IsotonicError) as info:
        run_session(changed, resume=True)
    msg = str(info.value)
    for option in ("--reps", "--rest-s", "--emg-rate"):
        assert option in msg
    assert "--seed" not in msg and "--plan" not in msg
    assert "--reps (recorded 1, now 2)" in msg  # says what each was and is, as typed (not 1.0)
    # a plan file that differs from the one recorded (here: none given at first, another plan now)
    from protocol.planning import plan as make_plan
    from protocol.planning import cylinder_limits
    from protocol.geometry import load_geometry
    from subjects.model import load_model

    other = make_plan(load_model(), load_geometry(), cylinder_limits(None), f5d_N=[150.0, 300.0], benchmark_f5d_N=[])
    other.save(tmp_path / "other.json")
    with pytest.raises(IsotonicError, match="--plan"):
        run_session(dataclasses.replace(config, plan_path=tmp_path / "other.json"), resume=True)
    # nothing was written by the refused resumptions
    assert len(session_segments(session_dir(config.out_dir, 1))) == 1


def test_every_recorded_option_is_in_the_metadata_a_session_writes(interrupted):
    recorded = read_session(session_dir(interrupted.out_dir, 1), allow_truncated=True).metadata
    from protocol.session.program import _recorded_value

    for opt in RECORDED_OPTIONS:
        if opt.section == "adapt" and "adapt" not in recorded:
            continue  # an adaptive session's own record (tests/protocol/session/test_adapt.py checks it there)
        found, _ = _recorded_value(recorded, opt.section, opt.key)
        assert found, opt.option


def test_two_recordings_of_one_session_at_once_the_second_refuses(interrupted):
    config = interrupted
    with SessionLock(config.out_dir, "sub-01"):
        with pytest.raises(IsotonicError, match="being recorded by another run"):
            run_session(config, resume=True)
    # the lock is gone with its holder: now the resumption runs and completes the session
    summary = run_session(config, resume=True)
    assert summary["status"] == "resumed"
    session = read_session(session_dir(config.out_dir, 1))
    assert session.complete and len(session_segments(session_dir(config.out_dir, 1))) == 2


def test_a_second_resume_in_another_process_refuses_while_the_first_runs(tmp_path):
    """Two `isotonic run --resume` at once: the second says so and records nothing."""
    args = ["-m", "protocol.cli", "run", "--subject", "1", "--seed", "4", "--out", str(tmp_path), "--reps", "1",
            "--rest-s", "0", "--practice", "0", "--no-benchmark"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[3])}
    first = subprocess.Popen([sys.executable, *args, "--pace", "2"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        folder = session_dir(tmp_path, 1)
        deadline = time.monotonic() + 120
        while not (folder.is_dir() and any(folder.glob("*.mcap"))):
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read().decode()
            time.sleep(0.05)
        second = subprocess.run([sys.executable, *args, "--resume"], env=env, capture_output=True, text=True, timeout=120)
        assert second.returncode == 1
        assert "being recorded by another run" in second.stderr and "Traceback" not in second.stderr
        assert len(session_segments(folder)) == 1
    finally:
        first.send_signal(signal.SIGINT)
        first.wait(timeout=30)


def test_ctrl_c_on_a_parallel_cohort_stops_within_2_s_and_says_what_was_recorded(tmp_path):
    root = Path(__file__).resolve().parents[3]
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = tmp_path / "cohort"
    proc = subprocess.Popen(
        [sys.executable, "-m", "protocol.cli", "cohort", "--subjects", "8", "--seed", "3", "--out", str(out), "--jobs", "2",
         "--reps", "1", "--rest-s", "0", "--practice", "0"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 240
        while not list(out.glob("sub-*/ses-01/*.mcap")):  # the first subject is being written
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read().decode()
            time.sleep(0.05)
        t_sigint = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole process group
        _, err = proc.communicate(timeout=30)
        stopped_after_s = time.monotonic() - t_sigint
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = err.decode()
    assert proc.returncode == 130, err
    assert stopped_after_s < 2.0, err
    assert "interrupted:" in err and "complete:" in err and "not recorded:" in err and "Traceback" not in err
    files = sorted(out.glob("sub-*/ses-01/*.mcap"))
    assert 1 <= len(files) < 8  # it stopped: not every subject was recorded
    for f in files:  # every file written is closed and readable, complete or resumable
        read_session(f.parent, allow_truncated=True)
    partial = [f.parent.parent.name for f in files if not read_session(f.parent, allow_truncated=True).complete]
    for label in partial:
        assert label in err.split("partly recorded")[1]
