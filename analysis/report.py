"""``write_report(dir, out)``: a static HTML report of a cohort folder, with figures and tables.

``OUT/index.html`` is self-contained apart from its figures, which sit beside it and are linked
relatively (PNG, and SVG for Fig. 13); no JavaScript. Every table of the report is also written
as CSV, and the full ``analyze`` document as ``analysis.json``, so that a number in the page can
be traced to a file. The layout of ``OUT``::

    index.html        headline, figures, tables, methods, issues
    analysis.json     the `isotonic analyze DIR --json` document
    sets.csv  ttests.csv  benchmark.csv  subjects.csv  subject_sets.csv  curves.csv
    anova.csv  mixed_model.csv  ttests_welch.csv   (intervals as *_low / *_high columns)
    tracking.csv  ground_truth.csv  ground_truth_benchmark.csv (simulated sessions only)
    fig*.png (fig13_set_means.svg)

Everything the report says about how the data were made (software version, seeds, set orders,
nominal model variant, seat support, planner) is read from the sessions' own metadata and
``plan.json`` attachments, never assumed: `analysis` does not import `protocol`.
"""

from __future__ import annotations

import html
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from analysis import figures
from analysis.study import PROPOSED, AnalysisParams, FolderAnalysis, SubjectResult, analyze_folder_detailed
from subjects.errors import IsotonicError

__all__ = ["write_report", "collect_report_extras", "headline_rows", "representative_subject", "model_from_metadata"]

# Per-subject true parameters worth a column in the per-subject table (simulated subjects only).
_TRUE_PARAMS = ("sex", "age_years", "body_mass_kg", "strength_scale", "moment_arm_scale", "emg_gain", "fatigue_rate_scale")
# Seconds of the example set shown in the Fig. 6-style trace: a few repetitions at the paper's pace.
_TRACE_S = 12.0


# --------------------------------------------------------------------------------------------
# What the report takes from each session while it is in memory


def _tracking_per_set(device: pd.DataFrame, result: SubjectResult) -> list[dict]:
    rows = []
    need = {"set_index", "force_reference_N", "force_estimated_N", "force_sensor_N"}
    if not need <= set(device.columns):
        return rows
    idx = device["set_index"].to_numpy()
    ref = device["force_reference_N"].to_numpy(dtype=float)
    est = device["force_estimated_N"].to_numpy(dtype=float)
    sen = device["force_sensor_N"].to_numpy(dtype=float)
    rep = device["rep_index"].to_numpy() if "rep_index" in device.columns else np.zeros(idx.size)
    for s in result.sets:
        sel = idx == s.segments.set_index
        conc = sel & (rep >= 0)

        def rms(a: np.ndarray, m: np.ndarray) -> float | None:
            d = (a - ref)[m]
            d = d[np.isfinite(d)]
            return float(np.sqrt(np.mean(d**2))) if d.size else None

        rows.append(
            {
                "subject": result.subject,
                "set_label": s.segments.set_label,
                "method": s.segments.method,
                "f5d_N": s.segments.f5d_N,
                "n_ticks": int(sel.sum()),
                "mean_reference_N": float(np.nanmean(ref[sel])) if sel.any() else None,
                "rms_estimated_N": rms(est, sel),
                "rms_sensor_N": rms(sen, sel),
                "rms_estimated_concentric_N": rms(est, conc),
                "rms_sensor_concentric_N": rms(sen, conc),
            }
        )
    return rows


def _trace(device: pd.DataFrame, result: SubjectResult, label: str = "set1") -> dict | None:
    s = result.set_by_label(label) or (result.sets[0] if result.sets else None)
    cols = ["t_s", "knee_flexion_deg", "force_reference_N", "force_estimated_N", "force_sensor_N"]
    if s is None or not set(cols + ["set_index"]) <= set(device.columns):
        return None
    sel = device["set_index"].to_numpy() == s.segments.set_index
    t = device["t_s"].to_numpy()[sel]
    if t.size == 0:
        return None
    keep = t <= t[0] + _TRACE_S
    out = {c: device[c].to_numpy(dtype=float)[sel][keep] for c in cols}
    out.update(subject=result.subject, set_label=s.segments.set_label)
    return out


def collect_report_extras(session: Any, result: SubjectResult) -> dict:
    """What the report needs from a session beyond its metrics (called while it is in memory).

    Parameters
    ----------
    session : sessions.reader.Session or SessionLike
    result : SubjectResult

    Returns
    -------
    dict
        ``metadata`` (the ``session``, ``protocol`` and ``model`` records and a few true subject
        parameters), ``plan`` (the parsed ``plan.json`` attachment or None), ``tracking`` (per
        set RMS errors of the estimated and sensor forces against the reference) and ``trace``
        (the first seconds of set 1's forces, for the Fig. 6-style plot).
    """
    meta = dict(getattr(session, "metadata", {}) or {})
    subject = (meta.get("subject") or {}).get("true_parameters") or {}
    plan = None
    raw = (getattr(session, "attachments", None) or {}).get("plan.json")
    if raw:
        try:
            plan = json.loads(raw)
        except ValueError:
            plan = None
    device = session.device
    return {
        "metadata": {
            "session": meta.get("session") or {},
            "protocol": meta.get("protocol") or {},
            "model": meta.get("model") or {},
            "true_parameters": {k: subject[k] for k in _TRUE_PARAMS if k in subject},
        },
        "plan": plan,
        "tracking": _tracking_per_set(device, result),
        "trace": _trace(device, result),
    }


# --------------------------------------------------------------------------------------------
# Choices the issue left to the report


def representative_subject(results: Sequence[SubjectResult], f5d_N: float = 200.0) -> SubjectResult:
    """The subject shown in Fig. 11: median benchmark reduction at `f5d_N`.

    The paper shows "one of the subjects"; the median one neither flatters nor hides the
    method. Without a benchmark at that level, the first subject with the proposed set.
    """
    cands = []
    for r in results:
        for b in r.benchmark:
            if math.isclose(b.f5d_N, f5d_N) and b.reduction is not None and math.isfinite(b.reduction):
                cands.append((b.reduction, r.subject, r))
    if cands:
        cands.sort(key=lambda c: (c[0], c[1]))
        return cands[(len(cands) - 1) // 2][2]
    return next((r for r in results if any(s.segments.method == PROPOSED for s in r.sets)), results[0])


def model_from_metadata(model_meta: Mapping[str, Any]) -> tuple[Any, str]:
    """The nominal leg model the sessions planned with, for Fig. 7.

    The built-in model of the recorded variant, with the recorded TABLE III terms and moment-arm
    scale put in (a user's ``--model`` may have changed them).

    Returns
    -------
    model : subjects.model.LegModel
    note : str
        How the model was obtained (for the methods section).
    """
    from subjects.model import DEFAULT_VARIANT, MomentArmTerm, load_model

    nominal = (model_meta or {}).get("nominal_model") or {}
    variant = nominal.get("variant") or DEFAULT_VARIANT
    model = load_model(variant=variant)
    terms = nominal.get("moment_arms")
    if not terms:
        return model, f"built-in {variant} model (the sessions do not record their model terms)"
    try:
        arms = tuple(MomentArmTerm(t["joint"], t["muscle"], t["form"], tuple(float(v) for v in t["params"])) for t in terms)
        model = replace(model, moment_arms=arms, moment_arm_scale=float(nominal.get("moment_arm_scale", 1.0)))
    except (KeyError, TypeError, ValueError) as exc:
        return model, f"built-in {variant} model (recorded terms unreadable: {exc})"
    return model, f"{nominal.get('name', 'model')} ({variant}), TABLE III terms as recorded in the sessions"


# --------------------------------------------------------------------------------------------
# Tables


def _fmt(v: Any, spec: str = ".3f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(v)
    if isinstance(v, (float, np.floating)):
        return format(float(v), spec)
    return str(v)


def _p(v: float | None) -> str:
    if v is None:
        return "—"
    return f"{v:.2g}" + (" *" if v < 0.05 else "")


def headline_rows(doc: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The headline of a study as (quantity, value) pairs: what `study` prints and the report leads with."""
    rows: list[tuple[str, str]] = [("subjects analysed", str(doc["n_subjects"]) + (f" ({len(doc['excluded'])} excluded)" if doc.get("excluded") else ""))]
    if doc.get("simulated_body"):
        from analysis.report_robustness import recorded_body_text

        rows.append(("simulated subjects' body", recorded_body_text(doc)))
    for s in doc["sets"]:
        val = f"{_fmt(s['mean_norm_emg'])} ± {_fmt(s['sd_norm_emg'])}"
        rows.append((f"{s['set']} ({s['f5d_N']:g} N) EMG, mean ± SD", val + f" (n = {s['n']})"))
    rows.append(("linear fit vs f5d: R²", _fmt(doc.get("r2"), ".4f")))
    a = doc.get("anova")
    if a:
        rows.append((
            "RM-ANOVA over the sets (Greenhouse–Geisser)",
            "—" if a["F"] is None else f"F({a['df1']}, {a['df2']}) = {_fmt(a['F'], '.2f')}, ε = {_fmt(a['epsilon'], '.2f')}, p = {_p(a['p_corrected'])} (n = {a['n_subjects']})",
        ))
    m = doc.get("mixed_model")
    if m:
        rows.append((
            "mixed model: slope of EMG on f5d",
            "not converged" if not m["converged"] else
            f"{m['slope_per_N']:.3g} per N [{m['slope_ci'][0]:.3g}, {m['slope_ci'][1]:.3g}], p = {_p(m['p'])} (n = {m['n_subjects']})",
        ))
    for t in doc["ttests"]:
        holm = f", Holm p = {_p(t['p_holm'])}" if "p_holm" in t else ""
        rows.append((f"t-test {t['a']} < {t['b']}", f"t = {_fmt(t['t'], '.2f')}, p = {_p(t['p_one_tailed'])}{holm} (n = {t['n']})"))
    for b in doc["benchmark"]:
        red = "—" if b["reduction"] is None else f"{100 * b['reduction']:.0f} %" + ("" if b["reduction_sd"] is None else f" ± {100 * b['reduction_sd']:.0f} %")
        ci = b.get("reduction_ci95")
        if b["reduction"] is not None and ci and None not in ci:
            red += f" [95 % CI {100 * ci[0]:.0f}, {100 * ci[1]:.0f} %]"
        rows.append(
            (f"RMS dev. reduction at {b['f5d_N']:g} N", f"{red}, p = {_p((b.get('test') or {}).get('p_one_tailed'))} (n = {b['n']})")
        )
    gt = doc.get("ground_truth")
    if gt:
        for b in gt.get("benchmark", []):
            rows.append((f"true RF force: RMS dev. reduction at {b['f5d_N']:g} N", "—" if b["rf_rmsd_reduction"] is None else f"{100 * b['rf_rmsd_reduction']:.0f} %"))
    sb = doc.get("simulated_body") or {}
    for r in doc.get("robustness") or []:
        # The quasi-static true-RF reduction on the recorded body and rule at the benchmark forces.
        if r["body"] in sb.get("bodies", []) and r["support"] in sb.get("supports", []) and r["f5d_N"] in (200.0, 550.0) and r["true_rf_reduction"] is not None:
            rows.append((f"quasi-static true RF: RMS dev. reduction at {r['f5d_N']:g} N ({r['body']}, {r['support']})", f"{100 * r['true_rf_reduction']:.0f} %"))
    rows.append(("partial result", "yes: see Issues" if doc.get("partial") else "no"))
    return rows


def _flat(row: Mapping[str, Any]) -> dict[str, Any]:
    """Intervals ``[low, high]`` (keys ending in ``ci95`` or ``_ci``) as two columns; nested dicts prefixed."""
    out: dict[str, Any] = {}
    for k, v in row.items():
        if k.endswith(("ci95", "_ci")) and (v is None or isinstance(v, (list, tuple))):
            out[f"{k}_low"], out[f"{k}_high"] = (None, None) if v is None else (v[0], v[1])
        elif isinstance(v, Mapping):
            out |= {f"{k}_{kk}": vv for kk, vv in _flat(v).items()}
        else:
            out[k] = v
    return out


_STAT_TEXT = ("test", "correction", "assumptions", "model")  # said in the Methods, not in every table row


def _tables(fa: FolderAnalysis) -> dict[str, pd.DataFrame]:
    doc = fa.document
    t: dict[str, pd.DataFrame] = {}
    t["sets"] = pd.DataFrame([_flat(s) for s in doc["sets"]])
    t["ttests"] = pd.DataFrame([_flat(x) for x in doc["ttests"]])
    t["benchmark"] = pd.DataFrame([_flat(b) for b in doc["benchmark"]])
    for key in ("anova", "mixed_model"):
        if doc.get(key):
            row = {k: v for k, v in doc[key].items() if k not in _STAT_TEXT}
            if key == "anova":
                row["dropped_subjects"] = " ".join(row["dropped_subjects"])
            t[key] = pd.DataFrame([_flat(row)])
    if doc.get("ttests_welch"):
        t["ttests_welch"] = pd.DataFrame([_flat(x) for x in doc["ttests_welch"]["tests"]])
    subj_rows, set_rows = [], []
    for s, extra in zip(doc["per_subject"], fa.extras):
        row: dict[str, Any] = {"subject": s["subject"], "complete": s["complete"], "mvc_reference_V": s["mvc_reference_V"], "emg_force_r": s["emg_force_r"]}
        meta = (extra or {}).get("metadata", {})
        order = (meta.get("protocol") or {}).get("set_order")
        row["set_order"] = " ".join(order) if isinstance(order, list) else (order or "")
        row["seed"] = (meta.get("session") or {}).get("seed")
        for set_ in sorted(s["sets"], key=lambda x: (x["method"] != PROPOSED, x["f5d_N"], x["set_label"])):
            row[f"{set_['set_label']}_mean_norm_emg"] = set_["mean_norm_emg"]
        for b in s["benchmark"]:
            row[f"reduction_{b['f5d_N']:g}N"] = b["reduction"]
        row["n_issues"] = len(s["issues"]) + sum(len(x["issues"]) for x in s["sets"])
        for k, v in (meta.get("true_parameters") or {}).items():
            row[f"true_{k}"] = v
        subj_rows.append(row)
        for set_ in s["sets"]:
            r = {"subject": s["subject"]} | {k: v for k, v in set_.items() if k not in ("issues", "ground_truth", "eccentric", "target_ground_truth")}
            r["issues"] = "; ".join(set_["issues"])
            for k, v in (set_.get("ground_truth") or {}).items():
                r[f"true_{k}"] = v
            for k, v in (set_.get("target_ground_truth") or {}).items():
                r[f"true_{k}"] = v
            for k, v in (set_.get("eccentric") or {}).items():  # the return (eccentric phase)
                if k != "issues":
                    r[f"eccentric_{k}"] = v
            set_rows.append(r)
    t["subjects"] = pd.DataFrame(subj_rows)
    t["subject_sets"] = pd.DataFrame(set_rows)
    curves = []
    for r in fa.results:
        for s in r.sets:
            c = s.emg
            n = c.mean.size
            curves.append(
                pd.DataFrame(
                    {
                        "subject": r.subject,
                        "set_label": s.segments.set_label,
                        "method": s.segments.method,
                        "f5d_N": s.segments.f5d_N,
                        "knee_lower_deg": c.edges_deg[:-1],
                        "mean_norm_emg": c.mean,
                        "sd_norm_emg": c.sd,
                        "n_samples": c.n_samples,
                        "n_reps": c.n_reps,
                        "valid": c.valid,
                        "rf_force_mean_N": s.rf_force.mean if s.rf_force is not None else np.full(n, np.nan),
                    }
                )
            )
    t["curves"] = pd.concat(curves, ignore_index=True) if curves else pd.DataFrame()
    t["tracking"] = pd.DataFrame([row for e in fa.extras if e for row in e.get("tracking", [])])
    pz = doc.get("personalization")
    if pz:
        t["personalization"] = pd.DataFrame(pz["sets"])
        if pz["skipped_sets"]:
            t["personalization_skipped"] = pd.DataFrame(pz["skipped_sets"])
    if doc.get("adaptive_summary"):
        from analysis.adaptive import summary_table_rows

        t["adaptive"] = pd.DataFrame(summary_table_rows(doc))
    gt = doc.get("ground_truth")
    if gt:
        t["ground_truth"] = pd.DataFrame(gt["sets"])
        t["ground_truth_benchmark"] = pd.DataFrame(gt["benchmark"])
    return t


def _html_table(df: pd.DataFrame, formats: Mapping[str, str] | None = None, max_rows: int | None = None) -> str:
    formats = formats or {}
    if df.empty:
        return "<p class='note'>(empty)</p>"
    shown = df if max_rows is None else df.head(max_rows)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in shown.columns)
    body = []
    for _, row in shown.iterrows():
        cells = []
        for c in shown.columns:
            v = row[c]
            if isinstance(v, (float, np.floating)):
                txt = _fmt(float(v), formats.get(c, ".4g"))
                cells.append(f"<td class='num'>{txt}</td>")
            elif isinstance(v, (bool, np.bool_)):
                cells.append(f"<td>{'yes' if v else 'no'}</td>")
            elif isinstance(v, (int, np.integer)):
                cells.append(f"<td class='num'>{v}</td>")
            else:
                cells.append(f"<td>{html.escape('' if v is None else str(v))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    more = "" if max_rows is None or len(df) <= max_rows else f"<p class='note'>first {max_rows} of {len(df)} rows; all in the CSV</p>"
    return f"<div class='scroll'><table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>{more}"


# --------------------------------------------------------------------------------------------
# Figures


def _figures(fa: FolderAnalysis, notes: list[str]) -> tuple[list[figures.FigureJob], list[tuple[str, str, str]]]:
    """Every figure of the report's figure section, to draw (:func:`analysis.figures.render`), and
    its (anchor, title, caption), in report order."""
    doc = fa.document
    jobs: list[figures.FigureJob] = []
    texts: list[tuple[str, str, str]] = []

    def add(name: str, title: str, caption: str, build, *args, svg: bool = False) -> None:
        # Drawn later, all at once (figures.render in write_report: side by side in worker processes).
        jobs.append(figures.FigureJob(name, build, args, svg))
        texts.append((name, title, caption))

    add("fig13_set_means", "Fig. 13 — normalised EMG per set", (
        "Cohort mean ± SD (error bars) of each subject's mean normalised EMG over 90°→45°, per set of the proposed method, "
        "with the least-squares line through the set means. Brackets: adjacent sets, one-tailed paired t-test; * p < 0.05."
    ), figures.fig13_set_means, doc, svg=True)
    rep = representative_subject(fa.results)
    bench200 = next((b for b in doc["benchmark"] if math.isclose(b["f5d_N"], 200.0)), None) or (doc["benchmark"][0] if doc["benchmark"] else None)
    p_lab, c_lab = (bench200["proposed_set"], bench200["constant_set"]) if bench200 else ("set1", "ct200")
    add("fig11_binned_emg", f"Fig. 11 — one subject, {p_lab} vs {c_lab}", (
        f"{rep.subject} (median benchmark reduction at 200 N): mean ± SD of the normalised EMG in 0.5° bins over all "
        "repetitions; (a) proposed method, (b) constant knee torque."
    ), figures.fig11_binned_emg, rep, p_lab, c_lab)
    add("fig12_rmsd", "Fig. 12 — RMS deviation, proposed vs constant torque", (
        "Each subject's RMS deviation of the binned normalised EMG from its own mean over the range, divided by the "
        "constant-torque value at the same f5d (the benchmark is 1). Bars: cohort mean ± SD; dots: subjects; p: one-tailed paired t-test."
    ), figures.fig12_rmsd, doc)
    add("fig_subjects", "Per-subject overview", "Each subject's set means vs f5d; subjects with flagged issues are marked.",
        figures.fig_subject_overview, doc)
    add("fig_ground_truth", "Ground truth (simulated subjects)", (
        "(a) The true rectus femoris force of each simulated subject, mean over the range, against the desired f5d; "
        "(b) normalised EMG against that force. The gap between (a) and the identity line is the nominal model's error for the subject."
    ), figures.fig_ground_truth, doc)
    if doc.get("adaptive_summary"):
        from analysis.adaptive import LAST_REPS, fig_learning_curves

        add("fig_adaptive", "Adaptive sets (--adapt): the learning curve", (
            "Cohort mean RMS deviation over the range of each repetition's binned curve, per repetition, for the sets whose "
            "force profile adapted from the EMG (solid, one line per f5d) and the open-loop constant-torque sets of the same "
            f"sessions (dashed): (a) normalised EMG, what the update flattens; (b) the true rectus femoris force. The table "
            f"'Adaptive sets' compares the last {LAST_REPS} repetitions."
        ), fig_learning_curves, doc)
    # Model and device figures from the sessions' own records.
    extra0 = next((e for e in fa.extras if e), None) or {}
    plan = next((e["plan"] for e in fa.extras if e and e.get("plan")), None)
    if plan is not None:
        differing = [r.subject for r, e in zip(fa.results, fa.extras) if e and e.get("plan") and _plan_key(e["plan"]) != _plan_key(plan)]
        if differing:
            notes.append(f"sessions ran different plans ({', '.join(differing)} differ from the first); Figs. 8 and 10 show the first")
        add("fig10_actuator_forces", "Fig. 10 — planned actuator forces", (
            "The actuator force the plan (attachment plan.json) commands along the range for each set; dashed: the benchmark's constant-torque forces."
        ), figures.fig10_actuator_forces, plan)
        add("fig8_constant_torque_rf", "Fig. 8 — RF force under constant torque (prediction)", (
            "The nominal model's predicted RF force under each benchmark set's constant knee torque, against the f5d it was derived from."
        ), figures.fig8_constant_torque_rf, plan)
    else:
        notes.append("no session carries a plan.json attachment: Figs. 8 and 10 are left out")
    model_meta = (extra0.get("metadata") or {}).get("model") or {}
    try:
        model, how = model_from_metadata(model_meta)
        hip = float((model_meta.get("geometry") or {}).get("hip_flexion_deg", 90.0))
        add("fig7_moment_arm", "Fig. 7 — RF knee moment arm", f"TABLE III rectus femoris knee moment arm at {hip:g}° hip flexion; {how}.",
            figures.fig7_moment_arm, model, hip)
    except IsotonicError as exc:
        notes.append(f"Fig. 7 left out: {exc}")
    trace_src = next((e for r, e in zip(fa.results, fa.extras) if e and r is rep and e.get("trace")), None) or next(
        (e for e in fa.extras if e and e.get("trace")), None
    )
    rows = [row for e in fa.extras if e for row in e.get("tracking", [])]
    if trace_src is not None or rows:
        add("fig6_tracking", "Fig. 6 — force tracking", (
            "(a) Reference force (the plan polynomial at the measured knee angle), force estimated from the chamber pressures "
            "(eq. 4, what the controller closes the loop on) and the load cell, over the first seconds of a set; "
            "(b) RMS error against the reference over each whole set, mean ± SD over subjects."
        ), figures.fig6_tracking, trace_src["trace"] if trace_src else None, rows)
    return jobs, texts


def _plan_key(plan: Mapping[str, Any]) -> tuple:
    return tuple((s.get("label"), tuple(s.get("poly_coeffs") or ())) for s in list(plan.get("sets", [])) + list(plan.get("benchmark", [])))


# --------------------------------------------------------------------------------------------
# Methods


def _distinct(values: Sequence[Any]) -> str:
    seen: list[str] = []
    for v in values:
        s = "—" if v is None or v == "" else (json.dumps(v) if isinstance(v, (list, dict)) else str(v))
        if s not in seen:
            seen.append(s)
    return ", ".join(seen) if seen else "—"


def _rests_text(protocols: Sequence[Mapping[str, Any]]) -> str:
    """The rests the sessions recorded (``protocol.rest_s``), as a range."""
    rests = [float(r) for p in protocols for r in (p.get("rest_s") or []) if isinstance(r, (int, float))]
    if not rests:
        return "rests not recorded"
    lo, hi = min(rests), max(rests)
    fixed = [(p.get("settings") or {}).get("rest_s") for p in protocols]
    how = "fixed" if all(f is not None for f in fixed) else "drawn per rest"
    return f"rests between blocks {lo:.0f} s" + ("" if hi - lo < 0.5 else f" to {hi:.0f} s") + f" ({how})"


def _support_text(support: Mapping[str, Any] | None) -> str | None:
    """The recorded seat support (``geometry.support``) in words, keeping the key names."""
    if not isinstance(support, Mapping):
        return None
    leg = support.get("carries_leg_weight")
    hip = support.get("device_hip_support")
    words = []
    if leg is not None:
        words.append(f"carries_leg_weight = {str(bool(leg)).lower()} (the seat {'takes' if leg else 'does not take'} the leg's weight)")
    if hip is not None:
        words.append(f"device_hip_support = {hip:g} (share of the device's hip moment the seat takes; the rest is left to the hip muscles)")
    return "; ".join(words) or json.dumps(dict(support))


def _methods(fa: FolderAnalysis, notes: list[str]) -> str:
    doc = fa.document
    proc = doc["processing"]
    metas = [(e or {}).get("metadata", {}) for e in fa.extras]
    sess = [m.get("session") or {} for m in metas]
    prot = [m.get("protocol") or {} for m in metas]
    models = [m.get("model") or {} for m in metas]
    plans = [(e or {}).get("plan") for e in fa.extras]
    bins = proc["bins"]
    li = []
    li.append(("Recordings", (
        f"{doc['n_subjects']} session(s) analysed; backend {_distinct([s.get('backend') for s in sess])}; "
        f"software version {_distinct([s.get('software_version') for s in sess])}; study seed {_distinct([s.get('seed') for s in sess])}; "
        f"raw EMG at {_distinct([s.get('emg_fs_hz') for s in sess])} Hz, device at {_distinct([s.get('device_rate_hz') for s in sess])} Hz."
    )))
    li.append(("Protocol", (
        f"{_distinct([p.get('reps_per_set') for p in prot])} repetitions per set, {_distinct([p.get('practice_reps') for p in prot])} practice repetitions, "
        f"{_rests_text(prot)}; "
        f"set order randomised per subject (subjects.csv, column set_order); benchmark placement: {_distinct([p.get('benchmark_placement') for p in prot])}."
    )))
    nominal = [(m.get("nominal_model") or {}) for m in models]
    support = [_support_text((m.get("geometry") or {}).get("support")) for m in models]
    settings = [(p or {}).get("settings") or {} for p in plans]
    li.append(("Model", (
        f"Nominal model {_distinct([n.get('name') for n in nominal])}, variant {_distinct([n.get('variant') for n in nominal])} "
        f"(moment-arm scale {_distinct([n.get('moment_arm_scale') for n in nominal])}); the device planned with it, each simulated subject "
        f"responded with its own body. Seat support: {_distinct(support)}; hip flexion {_distinct([(m.get('geometry') or {}).get('hip_flexion_deg') for m in models])}°. "
        f"Planner: method {_distinct([s.get('method') for s in settings])}, {_distinct([s.get('step_deg') for s in settings])}° grid, "
        f"ε = {_distinct([s.get('epsilon_N') for s in settings])} N; 4th-order polynomial per set, largest fit error "
        f"{_fmt(max([x.get('poly_max_error_N') or 0.0 for p in plans if p for x in p.get('sets', [])], default=None), '.3g')} N."
    )))
    li.append(("EMG processing", html.escape(proc["envelope_description"]) + " MVC reference: " + html.escape(proc["mvc_reference"]) + "."))
    li.append(("Binning", (
        f"The concentric phase {proc['concentric_phase_deg'][0]:g}°→{proc['concentric_phase_deg'][1]:g}° of every repetition of a set is cut from the device clock "
        f"(EMG resampled to the 200 Hz ticks) and pooled into {bins['width_deg']:g}° bins of knee flexion ({bins['n_bins']} bins, {html.escape(bins['edges'])}); "
        f"{html.escape(proc['bin_statistics'])}. A bin is valid with at least {bins['min_samples']} samples from at least "
        f"{100 * bins['min_rep_fraction']:.0f} % of the repetitions; a set needs {proc['min_valid_bins']} valid bins for metrics."
    )))
    li.append(("RMS deviation", (
        "How far a set is from isotonic: " + html.escape(proc["rmsd_definition"]) + ". Benchmark: both methods over the bins valid in both sets; "
        + html.escape(proc["reduction_definition"]) + "; Fig. 12 shows rmsd_proposed / rmsd_constant, the paper's normalisation."
    )))
    li.append(("Statistics", (
        "Paired t-tests, because every subject performs every set and the EMG level differs between subjects (electrodes, skin, "
        "MVC effort): testing the within-subject differences removes that variance. One-tailed, because the hypotheses are "
        "directional and fixed by the design: a higher f5d gives higher EMG (adjacent sets), and the proposed method deviates "
        "less than constant torque (benchmark). Missing values are handled pairwise (each test reports its n); Cohen's d_z = "
        "mean/SD of the differences. The linear fit is least squares through the cohort set means (R² also given over every "
        f"subject's points: {_fmt(doc['fit'].get('r2_subject_level'), '.3f')})."
        + _statistics_methods(doc)
    )))
    if doc.get("ground_truth"):
        li.append(("Ground truth", (
            "Simulated sessions record the true RF force: per set its mean over the range against f5d, its RMS error from f5d and "
            "its RMS deviation from its own mean; the benchmark is repeated on the true force. "
            + html.escape(doc["ground_truth"]["emg_force_correlation"]["definition"]) + "."
        )))
    items = "".join(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in li)
    return f"<dl class='methods'>{items}</dl>"


def _statistics_methods(doc: Mapping[str, Any]) -> str:
    """A sentence each on the corrected and model-based statistics: the test, its correction, its assumptions, its result."""
    esc = html.escape
    out = []
    if doc["ttests"] and "p_holm" in doc["ttests"][0]:
        out.append(
            f" Holm's step-down correction (Holm 1979) over the {len(doc['ttests'])} adjacent pairs gives p_holm, which controls the "
            "family-wise error rate without assuming the tests independent; intervals are two-sided 95 % t-intervals "
            "(set means, paired differences, benchmark reduction)."
        )
    a = doc.get("anova")
    if a:
        res = (
            f"F({a['df1']}, {a['df2']}) = {_fmt(a['F'], '.2f')}, uncorrected p = {_p(a['p'])}, Greenhouse–Geisser ε = {_fmt(a['epsilon'], '.3f')}, "
            f"corrected p = {_p(a['p_corrected'])}"
            if a["F"] is not None else "not computed"
        )
        sph = a.get("sphericity")
        sph_txt = f"; Mauchly's W = {_fmt(sph['W'], '.3f')}, p = {_p(sph['p'])}" if sph else ""
        drop = f"; {a['n_dropped']} subject(s) without every set left out ({', '.join(a['dropped_subjects'])})" if a["n_dropped"] else ""
        note = f" ({esc(a['note'])})" if a.get("note") else ""
        out.append(
            f" {esc(a['test'][0].upper() + a['test'][1:])}, on complete cases (n = {a['n_subjects']}{esc(drop)}): {res}{sph_txt}{note}. "
            f"Correction: {esc(a['correction'])}. Assumes {esc(a['assumptions'])}."
        )
    m = doc.get("mixed_model")
    if m:
        if m["converged"]:
            ci = m["slope_ci"]
            res = (
                f"slope {m['slope_per_N']:.3g} per N (95 % CI {ci[0]:.3g} to {ci[1]:.3g}), t({m['df']}) two-sided p = {_p(m['p'])}"
                + (" (singular fit: a random-effects variance at zero)" if m.get("singular_fit") else "")
            )
        else:
            res = f"not estimated: {esc(m['note'])}"
        out.append(
            f" Linear mixed model {esc(m['model'])} over every subject's set means ({m['n_obs']} values, {m['n_subjects']} subjects): {res}. "
            f"Test: {esc(m['test'])}. Assumes {esc(m['assumptions'])}."
        )
    w = doc.get("ttests_welch")
    if w:
        out.append(" " + esc(w["label"][0].upper() + w["label"][1:]) + ".")
    return "".join(out)


# --------------------------------------------------------------------------------------------
# The page

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1.2em;
       color: #1d1d1f; line-height: 1.45; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ddd; padding-bottom: 0.2em; margin-top: 2em; }
h3 { margin-bottom: 0.3em; }
.sub { color: #555; margin-top: 0; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.6em 0; }
th, td { border: 1px solid #d9d9d9; padding: 0.25em 0.55em; text-align: left; vertical-align: top; }
th { background: #f3f5f8; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.headline td:first-child { font-weight: 500; } table.headline { font-size: 0.95em; }
.scroll { overflow-x: auto; max-width: 100%; }
figure { margin: 1.2em 0 2em; } figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: 0.88em; color: #444; max-width: 900px; }
.note { color: #666; font-size: 0.85em; } .warn { background: #fff6e5; border-left: 4px solid #f0a030; padding: 0.5em 0.9em; }
.ok { background: #eef8ee; border-left: 4px solid #4caf50; padding: 0.5em 0.9em; }
dl.methods dt { font-weight: 600; margin-top: 0.7em; } dl.methods dd { margin-left: 1.2em; }
nav a { margin-right: 1em; } ul.issues { font-size: 0.88em; max-height: 30em; overflow-y: auto; }
"""


def _page(fa: FolderAnalysis, source: Path, figs, tables: Mapping[str, pd.DataFrame], notes: list[str], robustness: str = "") -> str:
    doc = fa.document
    esc = html.escape
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<title>isotonic report — {esc(source.name)}</title><style>{_CSS}</style></head><body>",
        "<h1>Robotic isotonic exercise of the rectus femoris: study report</h1>",
        f"<p class='sub'>Cohort folder <code>{esc(str(source))}</code> · {doc['n_subjects']} subject(s) · after Henderson &amp; Ueda (2014)</p>",
        "<nav><a href='#headline'>Headline</a><a href='#figures'>Figures</a><a href='#tables'>Tables</a>"
        + ("<a href='#robustness'>Model robustness</a>" if robustness else "") + "<a href='#methods'>Methods</a><a href='#issues'>Issues</a></nav>",
    ]
    if doc.get("partial"):
        parts.append(f"<p class='warn'><b>Partial result.</b> {len(doc['issues'])} issue(s), {len(doc['excluded'])} session(s) excluded: see <a href='#issues'>Issues</a>.</p>")
    parts.append("<h2 id='headline'>Headline</h2><table class='headline'><tbody>")
    parts += [f"<tr><td>{esc(k)}</td><td class='num'>{esc(v)}</td></tr>" for k, v in headline_rows(doc)]
    parts.append("</tbody></table><p class='note'>* p &lt; 0.05. Normalised EMG is a fraction of the subject's MVC reference.</p>")

    parts.append("<h2 id='figures'>Figures</h2>")
    for name, title, caption, files in figs:
        png = next(f for f in files if f.endswith(".png"))
        alt = [f" · <a href='{esc(f)}'>{esc(f.rsplit('.', 1)[1].upper())}</a>" for f in files if not f.endswith(".png")]
        parts.append(
            f"<figure id='{esc(name)}'><h3>{esc(title)}</h3><img src='{esc(png)}' alt='{esc(title)}'>"
            f"<figcaption>{esc(caption)}{''.join(alt)}</figcaption></figure>"
        )

    parts.append("<h2 id='tables'>Tables</h2>")
    sections = [
        ("sets", "Per set (proposed method)", None),
        ("ttests", "Adjacent sets: paired one-tailed t-tests (p_holm: Holm-corrected over the pairs)", None),
        ("anova", "Repeated-measures ANOVA over the sets (p_corrected: Greenhouse–Geisser)", None),
        ("mixed_model", "Linear mixed model: slope of normalised EMG on f5d (random intercept and slope per subject)", None),
        ("ttests_welch", "Paper-literal alternative: unpaired Welch t-tests, one-tailed (not the primary test)", None),
        ("benchmark", "Benchmark: RMS deviation, proposed vs constant torque", None),
        ("subjects", "Per subject", None),
        ("tracking", "Force tracking per set (RMS error against the reference, N)", 40),
        ("ground_truth", "Ground truth per set (true RF force, N)", None),
        ("ground_truth_benchmark", "Ground truth benchmark (reduction of the true force's deviation)", None),
        ("personalization", "Nominal vs personalised plans on the same subjects' bodies (quasi-static): RMS deviation of the true "
                            "target force and mean |true - desired|, N", None),
        ("personalization_skipped", "Sets a personalised plan skipped as infeasible", None),
        ("subject_sets", "Per subject and set", 40),
        ("adaptive", "Adaptive sets (--adapt): last five repetitions, adaptive vs constant torque", None),
    ]
    for key, title, max_rows in sections:
        if key not in tables:
            continue
        parts.append(f"<h3>{esc(title)} <span class='note'>(<a href='{key}.csv'>{key}.csv</a>)</span></h3>")
        parts.append(_html_table(tables[key], max_rows=max_rows))
    parts.append("<p class='note'>Also: <a href='curves.csv'>curves.csv</a> (every subject's binned curves), "
                 "<a href='analysis.json'>analysis.json</a> (the <code>isotonic analyze --json</code> document).</p>")

    if robustness:
        parts.append(robustness)
    parts.append("<h2 id='methods'>Methods</h2>")
    parts.append(_methods(fa, notes))

    parts.append("<h2 id='issues'>Issues and partial results</h2>")
    if not (doc["issues"] or doc["excluded"] or notes):
        parts.append("<p class='ok'>No issues: every session was read and every set analysed.</p>")
    if doc["excluded"]:
        parts.append("<h3>Excluded sessions</h3><ul class='issues'>" + "".join(f"<li><code>{esc(e['source'])}</code>: {esc(e['reason'])}</li>" for e in doc["excluded"]) + "</ul>")
    if doc["issues"]:
        parts.append(f"<h3>{len(doc['issues'])} issue(s)</h3><ul class='issues'>" + "".join(f"<li>{esc(i)}</li>" for i in doc["issues"]) + "</ul>")
    if notes:
        parts.append("<h3>Report notes</h3><ul class='issues'>" + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul>")
    warned = doc.get("recorded_warnings", [])
    if warned:
        parts.append(
            f"<h3>{len(warned)} warning(s) recorded in the sessions</h3><p class='note'>What the sessions logged during "
            "the exercise, e.g. a simulated subject too weak (or too fatigued) for a set's demand, who then gave what it "
            "could. The data are complete; these are findings about the sessions.</p><ul class='issues'>"
            + "".join(f"<li>{esc(w)}</li>" for w in warned) + "</ul>"
        )
    gaps = sum(s.get("emg_gaps_in_rests", 0) for s in doc["per_subject"])
    if gaps:
        parts.append(f"<p class='note'>{gaps} EMG gap(s) between blocks (rests, during which a simulated session records no samples) are expected and not issues.</p>")
    t = fa.timing
    parts.append(f"<p class='note'>Analysis: {t['wall_s']:.1f} s wall on {t['jobs']} process(es) (reading {t['read_s']:.1f} s, processing {t['process_s']:.1f} s, summed over sessions).</p>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(
    directory: str | Path,
    out: str | Path,
    *,
    params: AnalysisParams = AnalysisParams(),
    jobs: int | None = None,
    analysis: FolderAnalysis | None = None,
) -> Path:
    """Analyse a cohort folder and write the HTML report, figures and CSV tables to `out`.

    Parameters
    ----------
    directory : str or Path
        Cohort folder (``DIR/sub-NN/ses-MM/*.mcap``).
    out : str or Path
        Report folder (created; files of an earlier report there are overwritten).
    params : AnalysisParams
    jobs : int, optional
        Worker processes for reading sessions (see `analysis.study.analyze_folder_detailed`).
    analysis : FolderAnalysis, optional
        An analysis already made with ``collect=collect_report_extras`` (skips the analysis).

    Returns
    -------
    Path
        ``out/index.html``.

    Raises
    ------
    IsotonicError
        If the folder holds nothing analysable, or `out` cannot be written.
    """
    directory, out = Path(directory), Path(out)
    fa = analysis or analyze_folder_detailed(directory, params, jobs=jobs, collect=collect_report_extras)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IsotonicError(f"cannot create the report folder {out}: {exc.strerror or exc}") from None
    notes: list[str] = []
    if not any(fa.extras):
        notes.append("the analysis kept no session records (plan, metadata, device channels): model and device figures are left out")
    tables = _tables(fa)
    for name, df in tables.items():
        df.to_csv(out / f"{name}.csv", index=False)
    (out / "analysis.json").write_text(json.dumps(fa.document, indent=1, allow_nan=False))
    from analysis.report_robustness import robustness_figure, robustness_section

    jobs, texts = _figures(fa, notes)
    robustness_job = robustness_figure(fa)
    # Every figure at once, side by side in worker processes (figures.render).
    drawn = figures.render(jobs + ([robustness_job] if robustness_job else []), out)
    figs = [(name, title, caption, files) for (name, title, caption), files in zip(texts, drawn) if files is not None]
    robustness_html = robustness_section(fa, out, drawn[len(jobs)] if robustness_job else None)
    index = out / "index.html"
    index.write_text(_page(fa, directory, figs, tables, notes, robustness_html), encoding="utf-8")
    return index
