"""analysis.adaptive: per-repetition RMS deviation, the document keys, the learning-curve figure."""

from types import SimpleNamespace

import numpy as np
import pytest

from analysis.adaptive import adaptive_document, adaptive_labels, adaptive_settings, fig_learning_curves, rmsd_by_rep, summary_table_rows


def _set(label, method, f5d, amplitudes):
    """A set whose repetition k's EMG and RF force are a ramp of amplitude amplitudes[k] over 90 -> 45 deg."""
    knee = np.linspace(90, 45, 400)
    reps = []
    for k, a in enumerate(amplitudes):
        shape = (knee - 67.5) / 22.5  # -1..1, RMS about its mean 1/sqrt(3)
        reps.append(SimpleNamespace(rep_index=k, knee_deg=knee, channels={"emg_norm": 0.2 + a * shape, "rf_force_N": f5d + 100 * a * shape}))
    return SimpleNamespace(segments=SimpleNamespace(set_label=label, set_index=0, method=method, f5d_N=f5d, reps=reps))


def test_rmsd_by_rep_is_each_repetitions_own_deviation():
    s = _set("set1", "proposed", 200.0, [0.1, 0.05, 0.0])
    got = rmsd_by_rep(s, "emg_norm")
    np.testing.assert_allclose(got, [0.1 / np.sqrt(3), 0.05 / np.sqrt(3), 0.0], rtol=0.02, atol=1e-9)
    assert rmsd_by_rep(s, "missing") == [None, None, None]


def test_document_compares_adaptive_with_constant_torque_over_the_last_reps():
    r = SimpleNamespace(subject="sub-01", adaptive_sets=("set1",), adapt_settings={"gain": 0.5, "emg_model": "hill"},
                        sets=(_set("set1", "proposed", 200.0, [0.1] * 3 + [0.02] * 5), _set("ct200", "constant_torque", 200.0, [0.1] * 8)))
    open_loop = SimpleNamespace(subject="sub-02", adaptive_sets=(), sets=(_set("set1", "proposed", 200.0, [0.1] * 8),))
    doc = adaptive_document([r, open_loop])
    assert [e["set"] for e in doc["adaptive"]] == ["set1"] and [e["set"] for e in doc["adaptive_open_loop"]] == ["ct200"]
    assert (doc["adaptive"][0]["emg_model"], doc["adaptive"][0]["gain"]) == ("hill", 0.5)
    (summary,) = doc["adaptive_summary"]
    assert summary["emg_models"] == ["hill"]
    assert summary["last5_true_rf_ratio_to_constant"] == pytest.approx(0.2, rel=0.02)
    assert len(summary["rmsd_by_rep"]) == 8
    assert summary_table_rows(doc)[0]["ratio_to_constant_torque"] == pytest.approx(0.2, rel=0.02)
    assert fig_learning_curves(doc) is not None
    assert adaptive_document([open_loop]) == {} and fig_learning_curves({}) is None


def test_adaptive_labels_from_metadata():
    assert adaptive_labels({"adapt": {"sets": ["set1", "set2"]}}) == ("set1", "set2")
    assert adaptive_labels({"adapt": {"sets": '["set3"]'}}) == ("set3",)
    assert adaptive_labels({}) == () and adaptive_labels(None) == ()


def test_adaptive_settings_from_metadata():
    # As the runner records them: the settings JSON inside the adapt record's field.
    assert adaptive_settings({"adapt": {"settings": '{"gain": 0.5, "emg_model": "proportional"}'}}) == {"gain": 0.5, "emg_model": "proportional"}
    assert adaptive_settings({"adapt": '{"settings": {"gain": 0.2}}'}) == {"gain": 0.2}
    assert adaptive_settings({}) == {} and adaptive_settings(None) == {} and adaptive_settings({"adapt": {"settings": "not json"}}) == {}
