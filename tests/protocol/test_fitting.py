"""Fitting the device to each subject: every seed's subjects fit the stroke with margin; one who
cannot be fitted gets no session, is recorded in participants.tsv and listed by the analysis."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from protocol.fitting import DeviceFitError, FitLimits, fit_device
from protocol.geometry import cylinder_kinematics
from protocol.session.program import SessionConfig, build_program
from protocol.session.schedule import ProtocolSettings

ONE_REP = ProtocolSettings(reps_per_set=1, practice_reps=1, rest_s=0.0)


def _program(tmp: Path, seed: int, subject: int, **kw):
    return build_program(SessionConfig(subject_id=subject, seed=seed, out_dir=tmp, protocol=ONE_REP, **kw))


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 7, 2014])
def test_every_seed_gives_a_one_repetition_study(tmp_path, seed):
    """Each subject's whole movement (overshoot and hip drift included) keeps the rod inside the
    stroke with margin, centred, and the session simulates to its end."""
    from protocol.session.simulated import simulate_session

    for sid in (1, 2, 3):
        record = simulate_session(SessionConfig(subject_id=sid, seed=seed, out_dir=tmp_path, protocol=ONE_REP))
        fit = record.subject.device_fit
        stroke = record.program.pneumatics.stroke_m
        x = np.concatenate([b.device["rod_position_m"] for b in record.blocks if b.device is not None])
        assert x.min() >= fit.margin_m - 1e-6 and x.max() <= stroke - fit.margin_m + 1e-6
        assert 0.5 * (x.min() + x.max()) == pytest.approx(stroke / 2, abs=5e-4)  # centred to the 0.1 deg search grid
        assert 0.12 <= fit.cuff_m <= 0.30
        assert [b.key for b in record.blocks][-1] in {"set1", "set2", "set3", "set4", "set5", "ct200", "ct550"}
        assert len(record.blocks) == len(record.program.blocks)


def test_a_movement_longer_than_the_stroke_allows_cannot_be_fitted(tmp_path):
    program = _program(tmp_path, 3, 1)
    knee = np.linspace(45, 90, 50)
    with pytest.raises(DeviceFitError, match="cannot be fitted"):
        fit_device(program.geometry, program.model, program.model, knee, np.full(50, 90.0), np.zeros(50), seated_hip_flexion_deg=90.0,
                   stroke_m=program.pneumatics.stroke_m, limits=FitLimits(margin_m=0.06))
    with pytest.raises(DeviceFitError, match="slide"):
        fit_device(program.geometry, program.model, program.model, knee, np.full(50, 90.0), np.zeros(50), seated_hip_flexion_deg=90.0,
                   stroke_m=program.pneumatics.stroke_m, limits=FitLimits(pivot_slide_m=(-0.12, -0.10)))


def test_an_unfittable_subject_is_excluded_and_the_cohort_goes_on(tmp_path):
    from analysis.study import analyze_folder
    from protocol.run_cli import run_cohort
    from sessions.layout import read_participants

    tight = tmp_path / "tight.toml"
    from protocol.geometry import default_geometry_path

    tight.write_text(default_geometry_path().read_text() + "\n[fitting]\nmargin_m = 0.06\n")
    out = tmp_path / "study"
    quick = ProtocolSettings(reps_per_set=1, practice_reps=0, rest_s=0.0, include_benchmark=True)
    configs = [SessionConfig(subject_id=1, seed=3, out_dir=out, protocol=quick, body="nine-muscle"),
               SessionConfig(subject_id=2, seed=3, out_dir=out, protocol=quick, geometry_path=tight)]
    results = run_cohort(configs, 1, show_progress=False)
    assert [r["status"] for r in results] == ["recorded", "excluded"]
    rows = {r["participant_id"]: r for r in read_participants(out)}
    assert rows["sub-01"].get("excluded_reason") is None
    assert "cannot be fitted" in rows["sub-02"]["excluded_reason"]
    assert not (out / "sub-02").exists()
    doc = analyze_folder(out)
    assert doc["n_subjects"] == 1
    assert [e["subject"] for e in doc["excluded"] if e.get("subject")] == ["sub-02"]
    # the body and the fitted device are recorded; robustness covers both bodies and every rule
    assert {(r["body"], r["support"]) for r in doc["robustness"]} == {
        (b, s) for b in ("rajagopal2023", "nine-muscle") for s in ("planner", "contact", "none")}
    assert {200.0, 550.0} <= {r["f5d_N"] for r in doc["robustness"]}


def test_run_exits_1_with_the_reason(tmp_path, capsys):
    from protocol.cli import main
    from protocol.geometry import default_geometry_path

    tight = tmp_path / "tight.toml"
    tight.write_text(default_geometry_path().read_text() + "\n[fitting]\nmargin_m = 0.06\n")
    with pytest.raises(SystemExit) as exc:
        main(["run", "--subject", "1", "--seed", "3", "--out", str(tmp_path / "o"), "--reps", "1", "--rest-s", "0", "--practice", "0",
              "--geometry", str(tight)])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and "cannot be fitted" in err


def test_posed_stretches_give_the_same_fit(tmp_path):
    """fit_device's final check on the movements already posed (poses=, one ShankPose per movement,
    as simulate_session passes them) gives the fit of posing their concatenation, bit for bit."""
    from protocol.session.simulated import SimulatedSubject
    from subjects.leg import shank_pose

    program = _program(tmp_path, 9, 1)
    subject = SimulatedSubject(program.config, program.model, program.geometry.support, target_muscle=program.plan.muscle)
    movements = subject.movements([b for b in program.blocks if b.kind != "mvc"])
    cat = lambda name: np.concatenate([getattr(m, name) for m in movements])  # noqa: E731
    poses = [shank_pose(subject.body_model, m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg) for m in movements]
    kw = dict(seated_hip_flexion_deg=subject.seated_hip_flexion_deg, stroke_m=program.pneumatics.stroke_m)
    args = (program.geometry, program.model, subject.body_model, cat("knee_flexion_deg"), cat("hip_flexion_deg"), cat("ankle_dorsiflexion_deg"))
    assert fit_device(*args, poses=poses, **kw) == fit_device(*args, **kw)


def test_first_of_each_key_is_uniques_return_index():
    """fit_device's distinct postures from one pass over a key table (_first_of_each_key): the
    indices np.unique(key, return_index=True) gives."""
    from protocol.fitting import _first_of_each_key

    rng = np.random.default_rng(6)
    for n, size in ((1, 1), (50, 7), (80_000, 300_000), (10_000, 10)):
        key = rng.integers(0, size, n)
        assert np.array_equal(_first_of_each_key(key, int(key.max()) + 1), np.unique(key, return_index=True)[1])
