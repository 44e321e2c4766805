"""The protocol runner: a short simulated session end to end, crash safety (SIGKILL, recover,
resume), determinism across jobs, refusals."""

from __future__ import annotations

import dataclasses

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from protocol.run_cli import run_cohort
from protocol.session.program import DEVICE_RATE_HZ, SessionConfig
from protocol.session.run import run_session
from protocol.session.simulated import simulate_session
from protocol.session.schedule import ProtocolSettings
from sessions.codec import DEFAULT_FLOAT_KEEP_BITS, round_float32
from sessions.reader import read_session
from sessions.writer import WriterOptions
from subjects.errors import IsotonicError

QUICK = ProtocolSettings(reps_per_set=2, practice_reps=1, rest_s=0.0)


def _config(tmp: Path, subject: int = 1, seed: int = 5, **kw) -> SessionConfig:
    return SessionConfig(subject_id=subject, seed=seed, out_dir=tmp, protocol=kw.pop("protocol", QUICK), **kw)


@pytest.fixture(scope="module")
def short_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("short")
    config = _config(root)
    summary = run_session(config)
    return config, summary, read_session(Path(summary["path"])), simulate_session(config)


def test_short_session_channels_and_rates(short_session):
    config, summary, session, record = short_session
    assert session.complete and session.subject == "sub-01"
    counts = session.message_counts
    n_device = sum(b.device["t_s"].size for b in record.blocks if b.device is not None)
    n_truth = sum(b.ground_truth["t_s"].size for b in record.blocks)
    assert counts["/device/state"] == n_device == len(session.device)
    assert counts["/ground_truth/muscles"] == n_truth == len(session.envelope)  # the envelope: a device field (format 3)
    assert "/emg/envelope" not in counts and session.envelope["envelope_V"].notna().all()
    # raw EMG at 2 kHz in blocks of the writer's emg_block_s
    assert session.emg_fs_hz == 2000.0
    assert session.emg_V.size == sum(b.emg_V.size for b in record.blocks)
    assert counts["/emg/raw"] == pytest.approx(session.emg_V.size / (2000.0 * WriterOptions().emg_block_s), abs=len(record.blocks))
    # 200 Hz device ticks inside each block
    dt = np.diff(session.device["t_s"].to_numpy())
    assert np.median(dt) == pytest.approx(1 / DEVICE_RATE_HZ)
    ev = session.events
    kinds = ev["kind"].tolist()
    assert kinds.count("set_start") == kinds.count("set_end") == 7
    assert kinds.count("rep_start") == kinds.count("rep_end") == 14
    assert kinds.count("mvc_start") == 1 and kinds.count("practice_end") == 1
    assert kinds[0] == "session_start" and kinds[-1] == "session_end"
    labels = ev[ev.kind == "set_start"].set_label.tolist()
    assert labels == summary["set_order"] and sorted(labels) == sorted(["set1", "set2", "set3", "set4", "set5", "ct200", "ct550"])
    assert "plan.json" in session.attachments
    meta = session.metadata
    assert meta["session"]["seed"] == 5 and meta["session"]["backend"] == "sim"
    order = meta["protocol"]["set_order"]
    assert (json.loads(order) if isinstance(order, str) else order) == labels


def test_round_trip_values(short_session):
    _, _, session, record = short_session
    first_set = next(b for b in record.blocks if b.kind == "set")
    rows = session.device[session.device["set_index"] == first_set.set_index]
    # Sensor values are float32 on the wire (recording format 2), rounded to the writer's mantissa bits.
    np.testing.assert_array_equal(rows.force_reference_N.to_numpy(), round_float32(first_set.device["force_reference_N"], DEFAULT_FLOAT_KEEP_BITS))
    np.testing.assert_array_equal(rows.knee_flexion_deg.to_numpy(), round_float32(first_set.device["knee_flexion_deg"], DEFAULT_FLOAT_KEEP_BITS))


def test_device_tracks_the_plan_and_rf_follows_the_set(short_session):
    _, _, session, record = short_session
    dev = session.device
    conc = dev[dev.rep_index >= 0]
    # the pressure-based loop follows the polynomial reference during the concentric phase
    err = conc.force_estimated_N - conc.force_reference_N
    assert np.sqrt(np.mean(err**2)) < 15.0
    by_set = {}
    for b in record.blocks:
        if b.kind == "set" and b.method == "proposed":
            mask = b.device["rep_index"] >= 0
            by_set[b.f5d_N] = b.ground_truth["rf_force_N"][mask].mean()
    means = [by_set[k] for k in sorted(by_set)]
    assert np.all(np.diff(means) > 0)  # more desired force, more true RF force


@pytest.mark.parametrize("start", ["", "spawn"])
def test_same_seed_same_bytes_whatever_jobs(tmp_path, monkeypatch, start):
    # "": the workers forked where subjects.workers allows it; "spawn": fresh interpreters.
    monkeypatch.setenv("ISOTONIC_START_METHOD", start)
    configs = lambda root: [_config(root, subject=s, seed=9) for s in (1, 2)]  # noqa: E731
    run_cohort(configs(tmp_path / "a"), jobs=1, show_progress=False)
    run_cohort(configs(tmp_path / "b"), jobs=2, show_progress=False)
    for s in ("sub-01", "sub-02"):
        fa = next((tmp_path / "a" / s / "ses-01").glob("*.mcap"))
        fb = next((tmp_path / "b" / s / "ses-01").glob("*.mcap"))
        assert hashlib.sha256(fa.read_bytes()).digest() == hashlib.sha256(fb.read_bytes()).digest()
    assert (tmp_path / "a" / "participants.tsv").read_text() == (tmp_path / "b" / "participants.tsv").read_text()


def test_refusals(tmp_path, short_session):
    config, summary, _, _ = short_session
    with pytest.raises(IsotonicError, match="already exists"):
        run_session(config)
    with pytest.raises(IsotonicError, match="exclude each other"):
        run_session(config, resume=True, overwrite=True)
    done = run_session(config, resume=True)
    assert done["status"] == "already complete"
    # A complete session resumed with other options is refused, naming them, not reported done.
    with pytest.raises(IsotonicError, match=r"already complete, recorded with other options: --seed \(recorded 5, now 6\).*--overwrite"):
        run_session(dataclasses.replace(config, seed=6), resume=True)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(IsotonicError, match="cannot create the output folder"):
        run_session(_config(blocker / "inside"))
    with pytest.raises(IsotonicError, match="--subject"):
        _config(tmp_path, subject=0)


def test_plan_file_must_match_the_model(tmp_path):
    from protocol.plan_cli import build_plan

    plan_path = tmp_path / "plan.json"
    build_plan(f5d=[200.0]).save(plan_path)
    with pytest.raises(IsotonicError, match="different model"):
        simulate_session(_config(tmp_path, plan_path=plan_path, variant="printed"))


def _cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "protocol.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def test_sigkill_recover_and_resume(tmp_path):
    args = ["run", "--subject", "3", "--seed", "4", "--out", str(tmp_path), "--reps", "2", "--practice", "1", "--rest-s", "0"]
    # Paced at 20x real time the session (~2.5 min of session time) takes ~8 s to record; kill it mid-way.
    proc = _cli(*args, "--pace", "20")
    seg1 = tmp_path / "sub-03" / "ses-01" / "sub-03_ses-01_task-isotonic.mcap"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not seg1.exists() or seg1.stat().st_size < 3_000_000):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert seg1.exists()
    before = hashlib.sha256(seg1.read_bytes()).hexdigest()
    partial = read_session(seg1, allow_truncated=True)
    assert not partial.complete
    killed_at = partial.device.t_s.max()

    info = subprocess.run([sys.executable, "-m", "protocol.cli", "sessions", "info", str(seg1), "--json"], capture_output=True, text=True)
    assert info.returncode == 0 and json.loads(info.stdout)["complete"] is False

    recovered = tmp_path / "recovered.mcap"
    rec = subprocess.run([sys.executable, "-m", "protocol.cli", "sessions", "recover", str(seg1), "-o", str(recovered)], capture_output=True, text=True)
    assert rec.returncode == 0, rec.stderr
    good = read_session(recovered)
    assert len(good.device) == len(partial.device)

    res = subprocess.run([sys.executable, "-m", "protocol.cli", *args, "--resume"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert hashlib.sha256(seg1.read_bytes()).hexdigest() == before  # nothing recorded was altered
    seg2 = seg1.with_name("sub-03_ses-01_task-isotonic_seg-2.mcap")
    second = read_session(seg2, all_segments=False)
    ev = second.events
    assert ev.kind.iloc[0] == "resume"
    # the new segment starts at the first block the kill left without its end event, at or before the kill
    assert ev.t_s.iloc[0] <= killed_at + 1e-9
    whole = read_session(seg1.parent, allow_truncated=True)
    ends = whole.events[whole.events.kind == "set_end"].set_label
    assert sorted(set(ends)) == sorted(["set1", "set2", "set3", "set4", "set5", "ct200", "ct550"])
    assert (whole.events.kind == "session_end").sum() == 1
    # the same session as an uninterrupted run: the resumed blocks carry the same samples
    fresh = simulate_session(_config(tmp_path, subject=3, seed=4))
    last = fresh.blocks[-1]
    rows = second.device[second.device["set_index"] == last.set_index]
    np.testing.assert_array_equal(rows.force_reference_N.to_numpy(), round_float32(last.device["force_reference_N"], DEFAULT_FLOAT_KEEP_BITS))
    # ... and the user's outcome: the joined session (no sample counted twice) analyses.
    from analysis.study import analyze_folder

    joined = read_session(seg1.parent)
    assert (np.diff(joined.device.t_s.to_numpy()) > 0).all() and (np.diff(joined.emg_t_s) > 0).all()
    doc = analyze_folder(tmp_path)
    assert doc["n_subjects"] == 1 and not doc["excluded"]


def test_a_subject_too_weak_for_a_set_is_logged_and_reported(tmp_path):
    """A subject whose muscles cannot meet the demanded torques gives what it can; the session logs
    it, and the analysis lists it as a recorded warning without marking the result partial."""
    from analysis.study import analyze_folder
    from subjects.cohort import make_subject
    from subjects.model import load_model

    weakest = min(range(1, 21), key=lambda i: make_subject(2014, i, nominal=load_model()).strength.strength_scale)
    # With the thigh free (--support none) the hip flexors hold the leg's weight and the device's
    # hip moment as well: the weakest subject falls short.
    config = _config(tmp_path, subject=weakest, seed=2014, protocol=ProtocolSettings(reps_per_set=2, practice_reps=1, rest_s=0.0), support="none")
    record = simulate_session(config)
    warnings = [w for b in record.blocks for w in b.warnings]
    assert warnings and all("could not meet" in w for w in warnings)
    run_session(config)
    session = read_session(tmp_path / f"sub-{weakest:02d}" / "ses-01")
    logged = session.log[session.log.level == 3].message.tolist()
    assert logged == warnings
    doc = analyze_folder(tmp_path)
    assert len(doc["recorded_warnings"]) == len(warnings)


def test_view_envelope_is_causal_and_matches_the_online_one():
    from protocol.session.rig import OnlineEnvelope
    from protocol.session.simulated import view_envelope

    rng = np.random.default_rng(0)
    fs = 2000.0
    x = 0.001 + 1e-4 * rng.standard_normal(8000) * np.linspace(0.2, 1.0, 8000)  # offset + growing EMG
    t = np.arange(0, 4.0, 1 / DEVICE_RATE_HZ)
    env = view_envelope(x, fs, 0.0, t)
    y = x.copy()
    y[4000:] *= 3.0  # the future changes ...
    np.testing.assert_array_equal(view_envelope(y, fs, 0.0, t)[t < 1.99], env[t < 1.99])  # ... the past does not
    online = OnlineEnvelope(fs)
    per_tick = np.array([online.step(x[k * 10:(k + 1) * 10]) for k in range(t.size)])
    # the same chain tick by tick; they differ only in how the filters start, which the 1 Hz
    # high-pass forgets within ~2 s
    np.testing.assert_allclose(per_tick[t > 2.5], env[t > 2.5], rtol=0.05)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers are forked on Linux only")
def test_a_forked_cohort_leaves_no_thread_behind(tmp_path):
    # What runs after a cohort in the same process (the study's report) may then fork its own
    # workers. A fresh interpreter: in this one, other tests may have left threads running.
    code = (
        "import sys, threading\n"
        "from pathlib import Path\n"
        "from protocol.run_cli import run_cohort\n"
        "from protocol.session.program import SessionConfig\n"
        "from protocol.session.schedule import ProtocolSettings\n"
        "from subjects.workers import start_method\n"
        "quick = ProtocolSettings(reps_per_set=1, rest_s=0.0, practice_reps=0)\n"
        "configs = [SessionConfig(subject_id=i, seed=3, out_dir=Path(sys.argv[1]), body='nine-muscle', protocol=quick) for i in (1, 2)]\n"
        "assert start_method() == 'fork'\n"
        "run_cohort(configs, 2, show_progress=True)\n"
        "print(threading.active_count(), start_method())\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "ISOTONIC_START_METHOD"}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, env=env,
                         cwd=Path(__file__).resolve().parents[3])
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-2:] == ["1", "fork"]
