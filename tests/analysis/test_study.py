"""The whole chain on synthetic sessions with a known answer, and bad input."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from analysis.study import analyze_folder, analyze_session, analyze_sessions, find_session_files
from subjects.errors import IsotonicError

from .conftest import BENCH, F5D, MVC_FORCE_N, make_session

SCALES = [0.9, 1.05, 1.0, 0.95, 1.1]  # the cohort fixture's true force levels


def _nan_free(obj) -> None:
    if isinstance(obj, float):
        assert math.isfinite(obj)
    elif isinstance(obj, dict):
        for v in obj.values():
            _nan_free(v)
    elif isinstance(obj, list):
        for v in obj:
            _nan_free(v)


@pytest.fixture(scope="module")
def doc(cohort):
    return analyze_sessions(cohort)


def test_contract_keys_and_json(doc):
    assert doc["n_subjects"] == 5
    assert [s["set"] for s in doc["sets"]] == list(F5D)
    for s in doc["sets"]:
        assert set(s) >= {"set", "f5d_N", "mean_norm_emg", "sd_norm_emg"}
    assert [(t["a"], t["b"]) for t in doc["ttests"]] == [("set1", "set2"), ("set2", "set3"), ("set3", "set4"), ("set4", "set5")]
    for t in doc["ttests"]:
        assert set(t) >= {"a", "b", "t", "p_one_tailed"}
    assert [b["f5d_N"] for b in doc["benchmark"]] == sorted(BENCH.values())
    for b in doc["benchmark"]:
        assert set(b) >= {"f5d_N", "rmsd_proposed", "rmsd_constant", "reduction"}
    text = json.dumps(doc, allow_nan=False)  # raises on NaN/inf anywhere
    _nan_free(json.loads(text))
    assert not doc["partial"] and doc["excluded"] == [] and doc["issues"] == []


def test_levels_follow_the_true_force(doc, cohort):
    # Normalised EMG ~ true force / MVC force (envelope statistics cost a few percent).
    for s in doc["sets"]:
        assert s["mean_norm_emg"] == pytest.approx(np.mean(SCALES) * s["f5d_N"] / MVC_FORCE_N, rel=0.06)
        assert s["n"] == 5
    for subj, scale in zip(doc["per_subject"], SCALES):
        # Each subject's MVC reference is a noisy estimate (one 2.5 s plateau, a 2 Hz envelope
        # fluctuating by ~6 %, the best 1 s of it chosen), so its whole curve is off by a common
        # factor of a few percent; the ratio between its sets is not.
        ratio = [s["mean_norm_emg"] / (scale * s["f5d_N"] / MVC_FORCE_N) for s in subj["sets"] if s["method"] == "proposed"]
        assert len(ratio) == 5 and 0.85 < np.mean(ratio) < 1.05
        assert np.std(ratio) / np.mean(ratio) < 0.03
    assert doc["r2"] > 0.99
    # Cohort SD per set: the spread of the subjects' levels.
    sd_expected = np.std(SCALES, ddof=1) * 550.0 / MVC_FORCE_N
    assert doc["sets"][-1]["sd_norm_emg"] == pytest.approx(sd_expected, rel=0.3)
    for t in doc["ttests"]:
        assert t["t"] > 5 and t["p_one_tailed"] < 1e-3 and t["n"] == 5 and t["cohens_dz"] > 1


def test_benchmark_against_the_analytic_ramp(doc):
    # Constant torque: true force a ramp of span 0.6*f5d over 90 bins, so the normalised EMG has
    # RMS deviation ~ scale * 0.6 * f5d / 1000 * sqrt(91 / (12 * 89)).
    k = math.sqrt(91 / (12 * 89))
    for b in doc["benchmark"]:
        expected = np.mean(SCALES) * 0.6 * b["f5d_N"] / MVC_FORCE_N * k
        assert b["rmsd_constant"] == pytest.approx(expected, rel=0.1)
        assert b["rmsd_proposed"] < 0.25 * b["rmsd_constant"]
        assert 0.75 < b["reduction"] < 1.0 and b["n"] == 5
        assert b["test"]["t"] > 0 and b["test"]["p_one_tailed"] < 1e-3
        assert b["ratio_proposed_to_constant"] == pytest.approx(1 - b["reduction"])
    # The cohort reduction is the mean of the subjects' reductions.
    per = [[x["reduction"] for x in s["benchmark"] if x["f5d_N"] == 200.0][0] for s in doc["per_subject"]]
    assert doc["benchmark"][0]["reduction"] == pytest.approx(np.mean(per))


def test_ground_truth_comparison(doc):
    gt = doc["ground_truth"]
    by = {s["set"]: s for s in gt["sets"]}
    for lab, f5d in F5D.items():
        assert by[lab]["rf_mean_N"] == pytest.approx(np.mean(SCALES) * f5d)
        assert by[lab]["rf_rmsd_N"] == pytest.approx(0.0, abs=1e-9)
    assert by["ct550"]["rf_rmsd_N"] > 50.0
    assert all(b["rf_rmsd_reduction"] == pytest.approx(1.0) for b in gt["benchmark"])
    assert gt["emg_force_correlation"]["min_r"] > 0.9


def test_8khz_session_gives_the_same_levels():
    # The same EMG at the amplifier's 8 kHz and decimated to 2 kHz (its band, 30-350 Hz, survives).
    s8 = make_session(seed=9, emg_fs_hz=8000.0, reps=4)
    s2 = replace(s8, emg_t_s=s8.emg_t_s[::4], emg_V=signal.resample_poly(s8.emg_V, 1, 4), emg_fs_hz=2000.0)
    r8, r2 = analyze_session(s8), analyze_session(s2)
    assert r8.mvc_reference_V == pytest.approx(r2.mvc_reference_V, rel=0.01)
    for a in r2.sets:
        b = r8.set_by_label(a.segments.set_label)
        assert b.metrics.mean_norm_emg == pytest.approx(a.metrics.mean_norm_emg, rel=0.01)
        assert b.metrics.rmsd_norm_emg == pytest.approx(a.metrics.rmsd_norm_emg, rel=0.15, abs=1e-3)


def test_session_without_mvc_is_excluded(cohort):
    bad = make_session("sub-09", seed=5, with_mvc=False, reps=3)
    doc = analyze_sessions([*cohort[:3], bad])
    assert doc["n_subjects"] == 3 and doc["partial"]
    assert doc["excluded"][0]["source"] == "sub-09" and "MVC" in doc["excluded"][0]["reason"]
    with pytest.raises(IsotonicError, match="MVC"):
        analyze_sessions([bad])
    with pytest.raises(IsotonicError):
        analyze_sessions([])


def test_set_with_missing_repetitions_is_flagged(cohort):
    s = cohort[0]
    ev = s.events
    drop = (ev["set_label"] == "set3") & (ev["rep_index"] >= 6) & ev["kind"].isin(["rep_start", "rep_end"])
    damaged = replace(s, events=ev[~drop].reset_index(drop=True))
    doc = analyze_sessions([damaged, *cohort[1:]])
    assert doc["partial"]
    assert any("sub-01 set3" in i and "6 of 10 repetitions" in i for i in doc["issues"])
    set3 = [x for x in doc["per_subject"][0]["sets"] if x["set_label"] == "set3"][0]
    assert set3["n_reps"] == 6 and not set3["complete"] and set3["mean_norm_emg"] is not None


def test_set_without_usable_range_has_null_metrics_not_nan(cohort):
    s = cohort[1]
    d = s.device.copy()
    # Set2 of this subject never goes below 80 degrees: too few valid bins for metrics.
    ev = s.events
    t0 = ev.loc[(ev["set_label"] == "set2") & (ev["kind"] == "set_start"), "t_s"].iloc[0]
    t1 = ev.loc[(ev["set_label"] == "set2") & (ev["kind"] == "set_end"), "t_s"].iloc[0]
    inside = (d["t_s"] >= t0) & (d["t_s"] <= t1)
    d.loc[inside, "knee_flexion_deg"] = np.maximum(d.loc[inside, "knee_flexion_deg"], 80.0)
    doc = analyze_sessions([cohort[0], replace(s, device=d), *cohort[2:]])
    json.dumps(doc, allow_nan=False)
    set2 = [x for x in doc["per_subject"][1]["sets"] if x["set_label"] == "set2"][0]
    assert set2["mean_norm_emg"] is None and any("no metrics" in i for i in set2["issues"])
    assert doc["sets"][1]["n"] == 4  # cohort statistic over the four subjects that have it
    assert [t["n"] for t in doc["ttests"][:2]] == [4, 4]


def test_emg_gap_is_flagged(cohort):
    s = cohort[2]
    ev = s.events
    t_rep = ev.loc[(ev["set_label"] == "set4") & (ev["kind"] == "rep_start") & (ev["rep_index"] == 3), "t_s"].iloc[0]
    keep = (s.emg_t_s < t_rep + 0.4) | (s.emg_t_s > t_rep + 0.7)
    r = analyze_session(replace(s, emg_t_s=s.emg_t_s[keep], emg_V=s.emg_V[keep]))
    assert any("EMG gap" in i for i in r.issues)
    set4 = r.set_by_label("set4")
    assert any("repetition 3: emg_norm missing" in i for i in set4.metrics.issues)
    assert set4.metrics.mean_norm_emg is not None


def test_folder_discovery_and_damaged_file(tmp_path, cohort):
    with pytest.raises(IsotonicError, match="no session recordings"):
        analyze_folder(tmp_path)
    with pytest.raises(IsotonicError, match="not a folder"):
        analyze_folder(tmp_path / "absent")
    by_path = {}
    for k, s in enumerate(cohort[:3]):
        d = tmp_path / s.subject / "ses-01"
        d.mkdir(parents=True)
        first = d / f"{s.subject}_ses-01_task-isotonic.mcap"
        first.write_bytes(b"")
        (d / f"{s.subject}_ses-01_task-isotonic_seg-2.mcap").write_bytes(b"")
        by_path[first] = s
    broken = tmp_path / "sub-04" / "ses-01"
    broken.mkdir(parents=True)
    (broken / "sub-04_ses-01_task-isotonic.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    # A folder whose segment 2 exists without segment 1 cannot be read in order: reported.
    gap = tmp_path / "sub-05" / "ses-01"
    gap.mkdir(parents=True)
    (gap / "sub-05_ses-01_task-isotonic_seg-2.mcap").write_bytes(b"")
    (tmp_path / "sub-06" / "ses-01").mkdir(parents=True)  # no recording at all: skipped
    files, problems = find_session_files(tmp_path)
    assert [f.parent.parent.name for f in files] == ["sub-01", "sub-02", "sub-03", "sub-04"]
    assert all("_seg-" not in f.name for f in files)
    assert len(problems) == 1 and "sub-05" in problems[0]["source"]

    def reader(path):
        if path not in by_path:
            raise IsotonicError(f"{path} is not a valid MCAP file (truncated header)")
        return by_path[path]

    doc = analyze_folder(tmp_path, reader=reader)
    assert doc["n_subjects"] == 3 and doc["partial"]
    sources = {next(part for part in Path(e["source"]).parts if part.startswith("sub-")): e["reason"] for e in doc["excluded"]}
    assert "not a valid MCAP" in sources["sub-04"] and "missing" in sources["sub-05"]

    def crashing_reader(path):
        raise ValueError("unexpected end of file")

    with pytest.raises(IsotonicError, match="unreadable recording"):
        analyze_folder(tmp_path, reader=crashing_reader)


def test_a_file_that_is_not_a_recording_is_named_once(tmp_path):
    bad = tmp_path / "sub-01" / "ses-01" / "sub-01_ses-01_task-isotonic.mcap"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a recording")
    with pytest.raises(IsotonicError, match="not an MCAP file") as info:
        analyze_folder(tmp_path)
    assert str(info.value).count(str(bad)) == 1
