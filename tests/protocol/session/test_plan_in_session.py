"""The session follows the plan (issue 15, session side): any target muscle and profile, the return
phase on both plants' rule, personalised planning from measured values only."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from protocol.planning import load_plan, plan_from_dict
from protocol.session.program import SessionConfig, build_program, mismatched_options, session_metadata
from protocol.session.run import run_session
from protocol.session.schedule import ProtocolSettings
from sessions.layout import GROUND_TRUTH_FILE, read_participants
from sessions.reader import read_session
from subjects.errors import IsotonicError

ONE = ProtocolSettings(reps_per_set=1, practice_reps=0, rest_s=0.0)
RAMP = "ramp:40@90,120@45"


@pytest.fixture(scope="module")
def ramp_session(tmp_path_factory):
    """A vastus intermedius target, a ramp and a constant set, released on the return."""
    root = tmp_path_factory.mktemp("ramp")
    config = SessionConfig(subject_id=1, seed=11, out_dir=root, protocol=ONE, muscle="vastus_intermedius",
                           profiles=(RAMP, "constant:100"), return_mode="release")
    summary = run_session(config)
    return config, read_session(Path(summary["path"]))


def test_sets_follow_the_plan_and_the_return_is_released(ramp_session):
    config, s = ramp_session
    the_plan = plan_from_dict(json.loads(s.attachments["plan.json"]))
    assert the_plan.muscle == "vastus_intermedius" and the_plan.return_mode == "release"
    assert [p.profile["kind"] for p in the_plan.sets] == ["ramp", "constant"]
    dev = s.decode("device", ("t_s", "knee_flexion_deg", "force_reference_N"))
    ev = s.events
    t = dev["t_s"].to_numpy()
    for label in ("set1", "set2"):
        e = ev[ev.set_label == label]
        a, b = e.loc[e.kind == "rep_start", "t_s"].iloc[0], e.loc[e.kind == "rep_end", "t_s"].iloc[0]
        ra, rb = e.loc[e.kind == "return_start", "t_s"].iloc[0], e.loc[e.kind == "return_end", "t_s"].iloc[0]
        assert b < ra < rb
        ext = (t >= a) & (t <= b)
        want = np.polyval(the_plan.by_label(label).poly_coeffs, dev["knee_flexion_deg"].to_numpy()[ext])
        # extension: the set's polynomial (the recording keeps 16 mantissa bits: the knee angle is
        # within 90 deg * 2^-17 of the controller's, which the polynomial's slope turns into ~1e-3 N)
        assert np.allclose(dev["force_reference_N"].to_numpy()[ext][5:], want[5:], atol=5e-3)
        ret = (t >= ra) & (t < rb)  # at return_end the leg is back at the top: the extension's again
        assert np.all(dev["force_reference_N"].to_numpy()[ret] == 0.0)  # released on the return
    meta = s.metadata["protocol"]
    assert meta["muscle"] == "vastus_intermedius" and meta["return_mode"] == "release" and meta["planning"] == "nominal"


def test_electrode_and_ground_truth_on_the_target(ramp_session):
    _, s = ramp_session
    gt = s.decode("ground_truth", ("t_s", "rf_force_N", "target_force_N"))
    ev = s.events
    t0 = ev.loc[ev.kind == "mvc_end", "t_s"].iloc[0]
    gt = gt[gt.t_s > t0]  # the sets (the MVC trial drives the knee extensors only)
    assert np.isfinite(gt["target_force_N"]).all()
    assert not np.allclose(gt["target_force_N"], gt["rf_force_N"])  # the vastus, not the rectus femoris


def test_resume_refuses_another_muscle_or_profile(ramp_session):
    config, s = ramp_session
    for change in (dict(muscle="rectus_femoris", profiles=(RAMP, "constant:100")), dict(profiles=(RAMP, "constant:120")),
                   dict(return_mode="hold")):
        other = SessionConfig(**{**config.__dict__, **change})
        program = build_program(other)
        meta = session_metadata(program, backend="sim", emg_fs_hz=other.emg_fs_hz, device_rate_hz=200.0)
        assert mismatched_options(program, meta, s.metadata)


def test_plan_options_conflict_with_a_plan_file(tmp_path):
    with pytest.raises(IsotonicError, match="--plan FILE already holds"):
        SessionConfig(subject_id=1, seed=1, out_dir=tmp_path, plan_path=tmp_path / "p.json", muscle="hamstrings")
    with pytest.raises(IsotonicError, match="--planning"):
        SessionConfig(subject_id=1, seed=1, out_dir=tmp_path, planning="custom")


@pytest.fixture(scope="module")
def personal_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("personal")
    config = SessionConfig(subject_id=2, seed=3, out_dir=root, protocol=ONE, planning="personalized")
    summary = run_session(config)
    return config, root, read_session(Path(summary["path"]))


def test_participants_tsv_has_no_hidden_truths(personal_session):
    _, root, _ = personal_session
    (row,) = read_participants(root)
    assert set(row) == {"participant_id", "sex", "age", "height_m", "body_mass_kg", "backend", "seed"}
    (truth,) = read_participants(root, GROUND_TRUTH_FILE)
    assert truth["participant_id"] == "sub-02" and truth["strength_scale"] > 0 and truth["moment_arm_scale"] > 0


def test_simulated_mvc_records_the_locked_device(personal_session):
    _, _, s = personal_session
    dev = s.decode("device", ("t_s", "force_sensor_N", "force_reference_N", "rod_velocity_m_s"))
    ev = s.events
    a, b = ev.loc[ev.kind == "mvc_start", "t_s"].iloc[0], ev.loc[ev.kind == "mvc_end", "t_s"].iloc[0]
    mvc = dev[(dev.t_s >= a) & (dev.t_s < b)]  # the next block starts at mvc_end (no rest here)
    assert len(mvc) == pytest.approx((b - a) * 200.0, abs=2)
    assert np.isnan(mvc["force_reference_N"]).all() and (mvc["rod_velocity_m_s"] == 0).all()
    assert np.abs(mvc["force_sensor_N"]).max() > 100.0  # the leg pushes against the locked cylinder


def test_personalised_plan_comes_from_measured_values_only(personal_session, monkeypatch):
    """The plan attached to the session is what the measured values alone give: recomputed here from
    participants.tsv and the recorded MVC, with the simulated subject's true parameters replaced."""
    import subjects.cohort as cohort
    from protocol.planning import personalized_plan
    from protocol.session.personal import measured_values, mvc_torque_Nm
    from protocol.session.simulated import saturation_N

    config, root, s = personal_session
    ran = plan_from_dict(json.loads(s.attachments["plan.json"]))
    nominal = plan_from_dict(json.loads(s.attachments["nominal_plan.json"]))
    assert ran.participant is not None and nominal.participant is None
    (row,) = read_participants(root)
    values = measured_values(row)
    program = build_program(config)
    dev = s.decode("device", ("t_s", "knee_flexion_deg", "force_sensor_N"))
    ev = s.events
    a, b = ev.loc[ev.kind == "mvc_start", "t_s"].iloc[0], ev.loc[ev.kind == "mvc_end", "t_s"].iloc[0]
    mvc = dev[(dev.t_s >= a) & (dev.t_s < b)]
    mvc_Nm = mvc_torque_Nm(mvc["force_sensor_N"].to_numpy(), mvc["knee_flexion_deg"].to_numpy(), values, program.model, program.geometry,
                           200.0, saturation_N=saturation_N(program))
    again = personalized_plan(values, mvc_Nm, nominal=program.model, geometry=program.geometry)
    for x, y in zip(ran.sets, again.sets):
        assert np.allclose(x.poly_coeffs, y.poly_coeffs)
    # Hidden truths changed (strength, moment arms), measured values kept: the same plan.
    real = cohort.make_subject

    def altered(*args, **kw):
        import dataclasses

        subj = real(*args, **kw)
        return dataclasses.replace(subj, strength=dataclasses.replace(subj.strength, strength_scale=subj.strength.strength_scale * 3.0))

    monkeypatch.setattr(cohort, "make_subject", altered)
    summary = run_session(SessionConfig(**{**config.__dict__, "out_dir": root / "altered"}))
    s2 = read_session(Path(summary["path"]))
    truth = json.loads(s2.metadata["subject"]["true_parameters"]) if isinstance(s2.metadata["subject"]["true_parameters"], str) \
        else s2.metadata["subject"]["true_parameters"]
    assert truth["strength_scale"] == pytest.approx(3.0 * read_participants(root, GROUND_TRUTH_FILE)[0]["strength_scale"], rel=1e-3)
    ran2 = plan_from_dict(json.loads(s2.attachments["plan.json"]))
    if mvc_Nm is None:  # the MVC was beyond the load cell: only stature, mass, sex and age count
        for x, y in zip(ran.sets, ran2.sets):
            assert np.allclose(x.poly_coeffs, y.poly_coeffs)
    else:  # a stronger subject pushes harder: the plan follows the measured MVC, nothing else
        assert ran2.participant["mvc_knee_torque_Nm"] != ran.participant["mvc_knee_torque_Nm"]


def test_sets_a_weak_person_cannot_do_are_skipped_with_their_labels(tmp_path):
    from protocol.session.personal import plan_for_participant

    program = build_program(SessionConfig(subject_id=1, seed=1, out_dir=tmp_path, protocol=ONE))
    values = {"height_m": 1.60, "body_mass_kg": 55.0, "sex": "female", "age_years": 70.0}
    personal, skipped = plan_for_participant(program, values, 45.0)  # a weak MVC (N m)
    kept = [s.label for s in personal.sets]
    assert skipped and kept and set(kept) | {a for a, _ in skipped} == {s.label for s in program.plan.sets}
    assert all(why.startswith(label) for label, why in skipped)  # the reason names the set
    for s in personal.sets:  # the labels are the nominal plan's (the schedule's)
        assert s.f5d_N == pytest.approx(program.plan.by_label(s.label).f5d_N)
    assert {b.f5d_N for b in personal.benchmark} <= {s.f5d_N for s in personal.sets}


def test_a_subject_with_no_feasible_set_is_excluded_and_the_cohort_goes_on(tmp_path, monkeypatch):
    import protocol.session.personal as personal
    from protocol.run_cli import run_or_exclude

    def none_feasible(program, values, mvc):
        raise personal.NoFeasibleSetError(f"{program.subject_label}: no set of the plan is feasible for this participant")

    monkeypatch.setattr(personal, "plan_for_participant", none_feasible)
    out = run_or_exclude(SessionConfig(subject_id=3, seed=2, out_dir=tmp_path, protocol=ONE, planning="personalized"))
    assert out["status"] == "excluded" and "no set" in out["reason"]
    (row,) = read_participants(tmp_path)
    assert "no set of the plan is feasible" in row["excluded_reason"]


def test_plan_digest_is_remembered_per_plan_object_only():
    import dataclasses
    import hashlib

    from protocol.geometry import load_geometry
    from protocol.planning import cylinder_limits, plan as make_plan
    from protocol.session.program import plan_digest
    from subjects.model import load_model

    def canonical(p):
        return hashlib.sha256(json.dumps(p.to_dict(), sort_keys=True, default=float).encode()).hexdigest()

    a = make_plan(load_model(), load_geometry(), cylinder_limits(None), f5d_N=[150.0, 300.0], benchmark_f5d_N=[])
    assert plan_digest(a) == plan_digest(a) == canonical(a)
    # Another plan object (another value) gets its own digest, never the one remembered for `a`.
    b = dataclasses.replace(a, software_version=a.software_version + "-other")
    assert plan_digest(b) == canonical(b) != plan_digest(a)
