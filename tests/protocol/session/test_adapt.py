"""Adaptive sets in the session (--adapt): the simulated plant's repetition-by-repetition loop, the
recorded profile channel, safety (limits, bad EMG), determinism, the resume check, the analysis's
``adaptive`` key."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from protocol.adaptive import AdaptSettings
from protocol.session.adapt import EMG_FULL_SCALE_V, SetAdapter, plan_force_limits, planner_sensitivity
from protocol.session.program import SessionConfig, build_program, mismatched_options, session_metadata
from protocol.session.run import run_session
from protocol.session.schedule import ProtocolSettings
from protocol.session.simulated import SimulatedSubject, block_windows, simulate_session
from sessions.reader import read_session
from subjects.errors import IsotonicError

ADAPT = ProtocolSettings(reps_per_set=3, practice_reps=0, rest_s=0.0, adapt_gain=0.5)


def _config(root: Path, protocol: ProtocolSettings = ADAPT, seed: int = 4, **kw) -> SessionConfig:
    return SessionConfig(subject_id=1, seed=seed, out_dir=root, protocol=protocol, body="nine-muscle", **kw)


@pytest.fixture(scope="module")
def adaptive_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt")
    config = _config(root)
    summary = run_session(config)
    return config, Path(summary["path"]), read_session(Path(summary["path"]))


def test_profile_channel_records_every_repetition_and_the_controller_follows_it(adaptive_session):
    config, _, session = adaptive_session
    program = build_program(config)
    prof = session.adapt_profile
    proposed = {s.label for s in program.plan.sets}
    sets = {s.index: s.label for s in program.schedule.sets}
    assert {sets[i] for i in prof["set_index"].unique()} == proposed  # the benchmark stays open loop
    G = program.plan.sets[0].knee_deg.size
    assert (prof.groupby(["set_index", "rep_index"]).size() == G).all()
    assert prof.groupby("set_index")["rep_index"].nunique().eq(ADAPT.reps_per_set).all()
    dev = session.device
    for (si, ri), g in prof.groupby(["set_index", "rep_index"]):
        sp = program.plan.by_label(sets[si])
        np.testing.assert_allclose(g["knee_flexion_deg"], sp.knee_deg, atol=1e-4)
        if ri == 0:  # the first repetition uses the planned table
            np.testing.assert_allclose(g["actuator_force_N"], sp.actuator_force_N, rtol=1e-6, atol=1e-3)
            assert np.all(g["step_N"] == 0) and g["emg_error"].isna().all()
        # The device's reference during the repetition is the recorded table at the measured knee.
        rows = dev[(dev["set_index"] == si) & (dev["rep_index"] == ri)]
        order = np.argsort(g["knee_flexion_deg"].to_numpy())
        want = np.interp(rows["knee_flexion_deg"], g["knee_flexion_deg"].to_numpy()[order], g["actuator_force_N"].to_numpy()[order])
        np.testing.assert_allclose(rows["force_reference_N"], want, atol=0.05)
    # Later repetitions were corrected, within the step limit and the plan's limits.
    later = prof[prof["rep_index"] > 0]
    assert later["step_N"].abs().max() > 0.1
    assert later["step_N"].abs().max() <= AdaptSettings().max_step_N + 1e-3
    lo, hi = plan_force_limits(program.plan)
    assert prof["actuator_force_N"].min() >= lo - 1e-3 and prof["actuator_force_N"].max() <= hi + 1e-3
    # The metadata says which sets adapted and with what.
    meta = session.metadata["adapt"]
    assert sorted(meta["sets"]) == sorted(proposed) and meta["settings"]["gain"] == 0.5


def test_adaptive_session_is_deterministic(adaptive_session, tmp_path):
    config, path, _ = adaptive_session
    again = run_session(_config(tmp_path))
    digest = lambda p: hashlib.sha256(Path(p).read_bytes()).hexdigest()  # noqa: E731
    assert digest(again["path"]) == digest(path)


def test_open_loop_session_records_no_profile(tmp_path):
    session = read_session(Path(run_session(_config(tmp_path, ProtocolSettings(reps_per_set=1, practice_reps=0, rest_s=0.0)))["path"]))
    assert len(session.adapt_profile) == 0 and "adapt" not in session.metadata
    assert "/adapt/profile" not in session.message_counts


class _ElectrodeOff(SimulatedSubject):
    """A subject whose electrode comes off (a flat, amplifier-noise-only EMG) for one stretch of a set."""

    calls = 0

    def respond(self, movement, applied_force_N, kinematics, t0_s):
        resp = super().respond(movement, applied_force_N, kinematics, t0_s)
        _ElectrodeOff.calls += 1
        if _ElectrodeOff.calls == 2:  # the second response: repetition 1 of the first set
            resp.emg_V[:] = 1e-7 * np.sign(np.sin(np.arange(resp.emg_V.size)))
        return resp


def test_bad_repetition_is_logged_and_leaves_the_profile_unchanged(tmp_path):
    config = _config(tmp_path, ProtocolSettings(reps_per_set=3, practice_reps=0, rest_s=0.0, adapt_gain=0.5, include_benchmark=False))
    program = build_program(config)
    _ElectrodeOff.calls = 0
    sim = simulate_session(program, body=_ElectrodeOff)
    first = next(b for b in sim.blocks if b.kind == "set")
    assert len(first.logs) == 1
    t_log, level, message = first.logs[0]
    assert level == "warning" and "rep 1" in message and "flat" in message and "unchanged" in message
    forces = [p["actuator_force_N"] for p in first.adapt_profiles]
    assert not np.allclose(forces[1], forces[0])  # rep 0's EMG was good: corrected
    np.testing.assert_array_equal(forces[2], forces[1])  # rep 1's was not: unchanged
    # The log line is handed over in the window that holds its time.
    logged = [(t_end, w.logs) for t_end, w in block_windows(first, config.emg_fs_hz) if w.logs]
    assert [m for _, logs in logged for (_, _, m) in logs] == [message]
    assert logged[0][0] >= t_log


def _adapter(program, **kw) -> SetAdapter:
    sp = program.plan.sets[2]
    return SetAdapter(
        set_index=0, label=sp.label, grid_knee_deg=sp.knee_deg, planned_force_N=sp.actuator_force_N, desired_force_N=sp.desired_force_N,
        sensitivity=planner_sensitivity(program.model, program.geometry, sp), force_limits_N=plan_force_limits(program.plan),
        settings=AdaptSettings(), mvc_reference_V=kw.pop("mvc_reference_V", 1e-4), emg_fs_hz=2000.0, **kw,
    )


def test_set_adapter_refuses_bad_emg_and_interpolates_the_table(tmp_path):
    program = build_program(_config(tmp_path))
    a = _adapter(program)
    before = a.actuator_force_N.copy()
    t = np.arange(300) / 200.0
    knee = np.linspace(90, 45, t.size)
    rng = np.random.default_rng(0)
    saturated = np.full(2400, EMG_FULL_SCALE_V)
    assert "saturated" in a.update(knee, t, saturated, -0.2).skipped
    flat = 1e-7 * rng.standard_normal(2400)
    assert "flat" in a.update(knee, t, flat, -0.2).skipped
    artefact = 0.05 * rng.standard_normal(2400)  # 500 times the MVC reference
    assert "artefact" in a.update(knee, t, artefact, -0.2).skipped
    np.testing.assert_array_equal(a.actuator_force_N, before)
    sp = program.plan.sets[2]
    np.testing.assert_allclose(a.reference_N(sp.knee_deg), sp.actuator_force_N)
    assert a.reference_N(100.0) == pytest.approx(sp.actuator_force_N[0])  # held beyond the grid
    with pytest.raises(IsotonicError, match="MVC reference"):
        _adapter(program, mvc_reference_V=0.0)


def test_planner_sensitivity_is_the_planners_slope(tmp_path):
    from protocol.planning import _grid, predicted_force_N

    program = build_program(_config(tmp_path))
    sp = program.plan.sets[2]
    S = planner_sensitivity(program.model, program.geometry, sp)
    assert S.shape == sp.knee_deg.shape and np.all(S < 0)  # more pull (F < 0) loads the rectus femoris more
    grid = _grid(program.model, program.geometry, sp.knee_deg)
    f0, _ = predicted_force_N(program.model, program.geometry, grid, sp.actuator_force_N)
    f1, _ = predicted_force_N(program.model, program.geometry, grid, sp.actuator_force_N - 1.0)
    np.testing.assert_allclose(f1 - f0, -S, rtol=0.05, atol=0.02)


def test_resume_refuses_another_adapt_setting(tmp_path):
    adaptive = build_program(_config(tmp_path))
    open_loop = build_program(_config(tmp_path, ProtocolSettings(reps_per_set=3, practice_reps=0, rest_s=0.0)))
    recorded = session_metadata(adaptive, backend="sim", emg_fs_hz=2000.0, device_rate_hz=200.0)
    now = session_metadata(open_loop, backend="sim", emg_fs_hz=2000.0, device_rate_hz=200.0)
    differ = mismatched_options(open_loop, now, recorded)
    assert any(d.startswith("--adapt") for d in differ)
    assert mismatched_options(adaptive, recorded, recorded) == []


def test_analysis_adaptive_key(adaptive_session):
    from analysis.study import analyze_folder

    config, _, _ = adaptive_session
    doc = analyze_folder(config.out_dir)
    entries = doc["adaptive"]
    assert sorted(e["set"] for e in entries) == ["set1", "set2", "set3", "set4", "set5"]
    for e in entries:
        assert len(e["rmsd_by_rep"]) == len(e["true_rf_rmsd_by_rep"]) == ADAPT.reps_per_set
        assert all(v is None or v >= 0 for v in e["rmsd_by_rep"] + e["true_rf_rmsd_by_rep"])
        assert e["f5d_N"] > 0
    assert {e["set"] for e in doc["adaptive_open_loop"]} == {"ct200", "ct550"}
    by_f5d = {round(s["f5d_N"]): s for s in doc["adaptive_summary"]}
    assert by_f5d[200]["constant_torque_last5_true_rf_rmsd_N"] is not None
    assert by_f5d[200]["last5_true_rf_ratio_to_constant"] is not None


def test_cli_adapt_gain_needs_adapt():
    from protocol.run_cli import adapt_gain_option

    assert adapt_gain_option(False, None) is None
    assert adapt_gain_option(True, None) == 0.5 and adapt_gain_option(True, 1.2) == 1.2
    with pytest.raises(IsotonicError, match="--adapt-gain"):
        adapt_gain_option(False, 0.3)
    with pytest.raises(IsotonicError, match="--adapt-gain"):
        ProtocolSettings(adapt_gain=2.5)


def test_study_refuses_kept_sessions_with_another_adapt_setting():
    from types import SimpleNamespace

    from protocol.study_cli import _check_kept_sessions

    def fa(settings):
        meta = {"session": {"seed": 1}, "protocol": {"reps_per_set": 2, **({"settings": settings} if settings is not None else {})}}
        return SimpleNamespace(results=[SimpleNamespace(subject="sub-01")], extras=[{"metadata": meta}])

    _check_kept_sessions(fa('{"adapt_gain": 0.5}'), 1, 2, adapt_gain=0.5)
    _check_kept_sessions(fa(None), 1, 2)  # recorded before --adapt existed: open loop
    with pytest.raises(IsotonicError, match="open loop"):
        _check_kept_sessions(fa('{"adapt_gain": null}'), 1, 2, adapt_gain=0.5)
    with pytest.raises(IsotonicError, match="--adapt-gain 0.5"):
        _check_kept_sessions(fa({"adapt_gain": 0.5}), 1, 2)


def _emg_for(knee, level_of_knee, fs=2000.0, rate=200.0, pad_s=1.0, seed=0):
    """Raw EMG whose envelope follows ``level_of_knee(knee)`` over a repetition (and its pad)."""
    rng = np.random.default_rng(seed)
    per_tick = np.concatenate([np.full(int(pad_s * rate), level_of_knee(knee[:1])[0]), level_of_knee(knee)])
    amp = np.repeat(per_tick, int(fs / rate))
    return 1e-4 * amp * rng.standard_normal(amp.size)


def test_hill_emg_model_corrects_for_the_measured_velocity(tmp_path):
    from protocol.session.adapt import make_adapters

    cfg = lambda model: _config(tmp_path, ProtocolSettings(reps_per_set=3, practice_reps=0, rest_s=0.0, adapt_gain=0.5, adapt_emg_model=model))  # noqa: E731
    prop = make_adapters(build_program(cfg("proportional")), 1e-4, 2000.0)["set3"]
    hill = make_adapters(build_program(cfg("hill")), 1e-4, 2000.0)["set3"]
    assert prop.rf_knee_moment_arm_m is None and hill.rf_knee_moment_arm_m is not None
    # A repetition slow over its first half (90 -> 67.5 deg in 2 s) and fast over its second
    # (67.5 -> 45 deg in 0.5 s), with a flat EMG: proportional sees a flat force and leaves the
    # profile nearly alone; hill sees less force where the knee moved fast (Hill's force-velocity)
    # and adds pull (F < 0) there.
    t = np.arange(500) / 200.0
    knee = np.where(t < 2.0, 90.0 - 22.5 * t / 2.0, 67.5 - 22.5 * (t - 2.0) / 0.5)
    emg = _emg_for(knee, lambda k: np.full(k.size, 0.3))
    up = prop.update(knee, t, emg, t[0] - 1.0)
    uh = hill.update(knee, t, emg, t[0] - 1.0)
    assert up.skipped is None and uh.skipped is None
    g = hill.grid_knee_deg
    slow, fast = (g > 72) & (g < 86), (g > 49) & (g < 63)
    contrast = lambda u: u.step_N[slow].mean() - u.step_N[fast].mean()  # noqa: E731
    assert contrast(uh) > 2.0 and contrast(uh) > 3 * abs(contrast(up))


def test_adapter_limits_include_the_subject_clamp(tmp_path):
    from protocol.session.adapt import make_adapters, subject_limits

    program = build_program(_config(tmp_path))
    a = make_adapters(program, 1e-4, 2000.0)["set3"]
    lo_s, hi_s = subject_limits(program.model, program.geometry, program.plan.by_label("set3"))
    lo_p, hi_p = plan_force_limits(program.plan)
    np.testing.assert_allclose(a._limits[0], np.maximum(lo_p, lo_s))
    np.testing.assert_allclose(a._limits[1], np.minimum(hi_p, hi_s))
    assert np.all(a._limits[0] <= a.actuator_force_N) and np.all(a.actuator_force_N <= a._limits[1])


def test_emg_model_is_recorded_and_resume_refuses_another(tmp_path):
    hill = build_program(_config(tmp_path, ProtocolSettings(reps_per_set=3, practice_reps=0, rest_s=0.0, adapt_gain=0.5, adapt_emg_model="hill")))
    prop = build_program(_config(tmp_path))
    recorded = session_metadata(hill, backend="sim", emg_fs_hz=2000.0, device_rate_hz=200.0)
    now = session_metadata(prop, backend="sim", emg_fs_hz=2000.0, device_rate_hz=200.0)
    import json

    assert json.loads(recorded["adapt"]["settings"])["emg_model"] == "hill"
    assert "adapt_emg_model" not in json.loads(now["protocol"]["settings"])  # open-loop records stay as they were
    assert [d for d in mismatched_options(prop, now, recorded) if d.startswith("--adapt-emg-model")]
    assert mismatched_options(hill, recorded, recorded) == []
    from protocol.session.program import RECORDED_OPTIONS, _recorded_value

    for opt in RECORDED_OPTIONS:  # an adaptive session records every option, its own record's included
        assert _recorded_value(recorded, opt.section, opt.key)[0], opt.option


def test_cli_adapt_emg_model_needs_adapt_and_a_known_name():
    from protocol.run_cli import adapt_emg_model_option

    assert adapt_emg_model_option(False, "proportional") == "proportional"
    assert adapt_emg_model_option(True, "hill") == "hill"
    with pytest.raises(IsotonicError, match="--adapt-emg-model"):
        adapt_emg_model_option(False, "hill")
    with pytest.raises(IsotonicError, match="--adapt-emg-model"):
        ProtocolSettings(adapt_gain=0.5, adapt_emg_model="linear")


def test_study_refuses_kept_sessions_with_another_emg_model():
    from types import SimpleNamespace

    from protocol.study_cli import _check_kept_sessions

    def fa(emg_model):
        meta = {"session": {"seed": 1}, "protocol": {"reps_per_set": 2, "settings": '{"adapt_gain": 0.5}'},
                "adapt": {"settings": '{"gain": 0.5' + (f', "emg_model": "{emg_model}"' if emg_model else "") + '}'}}
        return SimpleNamespace(results=[SimpleNamespace(subject="sub-01")], extras=[{"metadata": meta}])

    _check_kept_sessions(fa(None), 1, 2, adapt_gain=0.5)  # recorded before the option: proportional
    _check_kept_sessions(fa("hill"), 1, 2, adapt_gain=0.5, adapt_emg_model="hill")
    with pytest.raises(IsotonicError, match="--adapt-emg-model hill"):
        _check_kept_sessions(fa("hill"), 1, 2, adapt_gain=0.5)


def test_a_repetition_s_kinematics_carry_its_own_posed_leg(tmp_path):
    """_slice_kinematics slices the posed leg with the other per-sample arrays: the pose of the
    repetition's own angles, which the subject's gravity reuses."""
    from protocol.geometry import cylinder_kinematics
    from protocol.session.adapt import _slice_kinematics
    from subjects.leg import shank_pose

    program = build_program(_config(tmp_path))
    knee, hip, ankle = np.linspace(90, 45, 400), np.linspace(88, 92, 400), np.linspace(-2, 2, 400)
    kin = cylinder_kinematics(program.geometry, program.model, knee, hip, ankle, seated_hip_flexion_deg=90.0)
    part = _slice_kinematics(kin, 100, 250, 400)
    own = shank_pose(program.model, hip[100:250], knee[100:250], ankle[100:250])
    for name in ("hip", "knee", "shank_dir", "thigh_dir"):
        assert getattr(part.pose, name).tobytes() == getattr(own, name).tobytes(), name
    assert part.torque_per_N.tobytes() == kin.torque_per_N[100:250].tobytes()
