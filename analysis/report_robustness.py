"""The report's "model robustness" section: the figure, the table and what the simulation can and
cannot show (from :func:`analysis.robustness.cohort_robustness`, kept in
:attr:`analysis.study.FolderAnalysis.robustness_curves` and the document's ``robustness``)."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from analysis import figures

__all__ = ["fig_robustness", "robustness_figure", "robustness_section", "recorded_body_text", "adaptive_robustness_text"]

_BODY_TEXT = {"rajagopal2023": "the 40-muscle OpenSim leg (rajagopal2023)", "nine-muscle": "the perturbed nine-muscle planner model"}


def recorded_body_text(doc: Mapping[str, Any]) -> str:
    """``rajagopal2023, seat rule planner`` for the bodies and rules the sessions were recorded with."""
    sb = doc.get("simulated_body") or {}
    bodies, rules = sb.get("bodies") or [], sb.get("supports") or []
    if not bodies:
        return "—"
    return f"{', '.join(bodies)}, seat rule {', '.join(rules)}"


def fig_robustness(curves: Sequence[Mapping[str, Any]], f5d_levels: Sequence[float] = (200.0, 550.0)):
    """Cohort mean true RF force along the range, plan (solid) vs constant torque (dashed): one panel
    per body (rows) and support rule (columns), one colour per f5d. None without curves."""
    import matplotlib.pyplot as plt

    if not curves:
        return None
    bodies = list(dict.fromkeys(r["body"] for r in curves))
    rules = list(dict.fromkeys(r["support"] for r in curves))
    fig, axes = plt.subplots(len(bodies), len(rules), figsize=(3.4 * len(rules), 2.8 * len(bodies)), squeeze=False, sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, b in enumerate(bodies):
        for j, s in enumerate(rules):
            ax = axes[i][j]
            for k, f in enumerate(f5d_levels):
                sel = [r for r in curves if r["body"] == b and r["support"] == s and np.isclose(r["f5d_N"], f)]
                if not sel:
                    continue
                knee = sel[0]["knee_deg"]
                c = colours[k % len(colours)]
                ax.plot(knee, np.mean([r["plan_rf_N"] for r in sel], axis=0), color=c, label=f"plan {f:g} N")
                ax.plot(knee, np.mean([r["constant_rf_N"] for r in sel], axis=0), color=c, ls="--", label=f"constant torque {f:g} N")
                adapted = [r["adaptive_rf_N"] for r in sel if "adaptive_rf_N" in r]
                if adapted:
                    ax.plot(knee, np.mean(adapted, axis=0), color=c, ls="-.", label=f"adaptive (last rep.) {f:g} N")
                ax.axhline(f, color=c, lw=0.6, ls=":")
            ax.set_title(f"{b}, seat: {s}", fontsize=9)
            ax.invert_xaxis()  # the extension runs from 90 to 45 deg
            if i == len(bodies) - 1:
                ax.set_xlabel("knee flexion (deg)")
            if j == 0:
                ax.set_ylabel("true RF force (N)")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def robustness_figure(fa) -> "figures.FigureJob | None":
    """The section's figure as a job for :func:`analysis.figures.render` (None: the analysis has no
    robustness rows), so that the report draws it side by side with its other figures."""
    if not (fa.document.get("robustness") or []):
        return None
    return figures.FigureJob("fig_robustness", fig_robustness, (getattr(fa, "robustness_curves", []) or [],))


def robustness_section(fa, out: Path, figure_files: "list[str] | None") -> str:
    """The HTML of the section (writes ``robustness.csv`` into ``out``); ``figure_files`` are the
    files :func:`robustness_figure`'s job wrote (None: no figure)."""
    esc = html.escape
    doc = fa.document
    rows = doc.get("robustness") or []
    parts = ["<h2 id='robustness'>Model robustness</h2>"]
    if not rows:
        parts.append("<p class='note'>No session records the fitted device (a rig study, or recordings made before the runner "
                     "recorded it): the quasi-static robustness evaluation was not run.</p>")
        return "\n".join(parts)
    df = pd.DataFrame(rows)
    scalar = [c for c in df.columns if not df[c].map(lambda v: isinstance(v, (list, tuple))).any()]
    df[scalar].to_csv(out / "robustness.csv", index=False)
    parts.append(
        f"<p>The sessions were recorded with {esc(recorded_body_text(doc))}. The device plans with the nominal nine-muscle "
        "model. Here every recorded subject is rebuilt from its seed and id and each planned force profile, and its "
        "constant-torque benchmark (the planned knee torque at the initial angle, held), is applied quasi-statically "
        "(fresh muscles, no fatigue, no co-contraction, no movement dynamics) through the device as fitted to that "
        "subject, to both bodies under every seat rule. <code>true_rf_reduction</code> is the cohort mean of "
        "1 − RMSD(plan) / RMSD(constant torque) of the true RF force about its own mean over the range; 1 is a perfectly "
        "flat force under the plan, 0 no better than constant torque, below 0 worse.</p>"
    )
    if figure_files:
        png = next(f for f in figure_files if f.endswith(".png"))
        parts.append(
            f"<figure id='fig_robustness'><img src='{esc(png)}' alt='true RF force along the range'><figcaption>Cohort mean "
            "true RF force along 90°→45° under the plan (solid), under constant torque (dashed) and under the adaptive mode "
            "after its last repetition (dash-dot) at 200 and 550 N (dotted: the desired force), per body (rows) and seat rule "
            "(columns).</figcaption></figure>"
        )
    show = df[["body", "support", "f5d_N", "true_rf_reduction", "true_rf_mean_N", "n_subjects", "n_reduction", "n_infeasible"]]
    parts.append("<h3>Quasi-static true RF force, plan vs constant torque <span class='note'>(<a href='robustness.csv'>robustness.csv</a>)</span></h3>")
    parts.append(show.to_html(index=False, float_format=lambda v: f"{v:.3f}", border=0, classes="data"))
    parts.extend(_adaptive_part(df, out))
    parts.append(
        "<p><b>What this can show.</b> Whether a force profile planned with one model still holds a muscle's force "
        "constant in a body whose moment arms, strengths and recruitment differ (the paper's own open question, section 5), "
        "and how much the answer depends on how the seat carries the thigh, a choice the paper does not state. "
        "<b>What it cannot show.</b> That any of these bodies behaves like a real person: both are models, recruitment "
        "is static optimisation, and the seat rules are idealisations. A reduction that holds on the nine-muscle body "
        "but not on the 40-muscle one says that the method's benefit depends on the planner's model being right for the "
        "person, which only measurements on people can settle. <code>n_infeasible</code> counts subjects whose muscles "
        "could not meet the demand somewhere along either profile (their forces are then the closest achievable); "
        "<code>n_reduction</code> those with a reduction (under constant torque an RF force that barely varies, "
        "RF saturated, leaves nothing to reduce).</p>"
    )
    return "\n".join(parts)


_ADAPT_COLUMNS = ["body", "support", "f5d_N", "n_subjects", "n_adaptive", "rmsd_plan_N", "rmsd_constant_N", "rmsd_adaptive_N", "adaptive_to_constant_torque",
                  "adaptive_to_plan", "true_rf_mean_N", "adaptive_true_rf_mean_N", "rmsd_adaptive_hill_N", "adaptive_hill_to_constant_torque", "rmsd_adaptive_rf_only_N",
                  "adaptive_rf_only_to_constant_torque", "rf_capacity_ratio", "nominal_hill_fl_ratio"]


def _adaptive_part(df: pd.DataFrame, out: Path) -> list[str]:
    """The adaptive mode's table (``robustness_adaptive.csv``) and what it shows; nothing when the
    evaluation has no adaptive rows (plans that do not target the RF)."""
    if "rmsd_adaptive_N" not in df.columns:
        return []
    ad = df[df["rmsd_adaptive_N"].notna()]
    if ad.empty:
        return []
    table = ad[[c for c in _ADAPT_COLUMNS if c in ad.columns]]
    table.to_csv(out / "robustness_adaptive.csv", index=False)
    return [
        "<h3>The adaptive mode on each body and seat rule (quasi-static) <span class='note'>(<a href='robustness_adaptive.csv'>"
        "robustness_adaptive.csv</a>)</span></h3>",
        "<p>The session's own update law (<code>--adapt</code>, gain and limits as recorded, the law's defaults for open-loop "
        "sessions) iterated for ten repetitions from the plan against each body's quasi-static response, the EMG being what the "
        "session's electrode model picks up without noise (the RF's excitation and the subject's vasti crosstalk). RMSDs are of "
        "the true RF force about its mean (N, cohort means; the adaptive ones over the last five repetitions); "
        "<code>adaptive</code> assumes the force proportional to the EMG (<code>--adapt-emg-model proportional</code>), "
        "<code>adaptive_hill</code> the nominal Hill model (<code>hill</code>; here only its force-length acts), "
        "<code>adaptive_rf_only</code> is a diagnostic no electrode gives: the RF's own EMG without crosstalk. "
        "A subject whose muscles cannot meet the plan's demand under a rule (<code>n_infeasible</code>) is not iterated; "
        "<code>n_adaptive</code> counts those that were. "
        "<code>true_rf_mean_N</code> and <code>adaptive_true_rf_mean_N</code>: the RF force's level under the plan and after "
        "the last adaptive repetition (the law flattens the shape about its own mean; it does not move the level to f5d). "
        "<code>rf_capacity_ratio</code>: the body's RF maximal active force at 45° over that at 90° (seated); "
        "<code>nominal_hill_fl_ratio</code>: the same for the Hill model's nominal force-length.</p>",
        table.to_html(index=False, float_format=lambda v: f"{v:.3f}", border=0, classes="data"),
        f"<p><b>What this shows.</b> {html.escape(adaptive_robustness_text(ad, df))}</p>",
    ]


def adaptive_robustness_text(ad: pd.DataFrame, every: pd.DataFrame | None = None) -> str:
    """Plain sentences from the adaptive rows (``robustness`` summary entries with adaptive keys;
    ``every``: all entries, to name the rules not iterated): where learning beats the plan and
    constant torque, where it makes things worse, and what the variants say about why."""
    lines = []
    if every is not None and "n_adaptive_skipped_infeasible" in every.columns:
        none = every[every["n_adaptive_skipped_infeasible"].fillna(0) >= every["n_subjects"]]
        pairs = sorted({f"{r.body} seat {r.support}" for r in none.itertuples()})
        if pairs:
            lines.append(f"Not iterated, because no subject's muscles can meet the plan's demand there: {', '.join(pairs)}.")
    for (b, s), g in ad.groupby(["body", "support"], sort=False):
        to_ct = ", ".join(f"{r.adaptive_to_constant_torque:.2f} at {r.f5d_N:g} N" for r in g.itertuples() if pd.notna(r.adaptive_to_constant_torque))
        to_plan = ", ".join(f"{r.adaptive_to_plan:.2f}" for r in g.itertuples() if pd.notna(r.adaptive_to_plan))
        verdict = "flatter than the plan" if (g["adaptive_to_plan"] < 0.95).all() else (
            "less flat than the plan" if (g["adaptive_to_plan"] > 1.05).all() else "within 5 % of the plan at some level, or mixed")
        few = [f"{int(r.n_adaptive)} of {int(r.n_subjects)} subjects at {r.f5d_N:g} N" for r in g.itertuples()
               if "n_adaptive" in g and pd.notna(r.n_adaptive) and r.n_adaptive < r.n_subjects]
        lower = [f"{r.true_rf_mean_N:.0f} to {r.adaptive_true_rf_mean_N:.0f} N at {r.f5d_N:g} N" for r in g.itertuples()
                 if "adaptive_true_rf_mean_N" in g and pd.notna(r.adaptive_true_rf_mean_N) and r.n_adaptive == r.n_subjects
                 and r.adaptive_true_rf_mean_N < 0.9 * r.true_rf_mean_N]  # same subjects only
        lines.append(f"{b}, seat {s}: adaptive / constant torque {to_ct} (adaptive / plan {to_plan}): {verdict}"
                     + (f" ({'; '.join(few)} iterated)" if few else "")
                     + (f"; partly by lowering the RF force's level ({'; '.join(lower)})" if lower else "") + ".")
    text = " ".join(lines)
    worse = ad[ad["adaptive_to_plan"] > 1.05]
    if not worse.empty:
        w = worse.iloc[0]
        xt = float((worse["rmsd_adaptive_rf_only_N"] / worse["rmsd_adaptive_N"]).mean()) if "rmsd_adaptive_rf_only_N" in worse else float("nan")
        hill = float((worse["rmsd_adaptive_hill_N"] / worse["rmsd_adaptive_N"]).mean()) if "rmsd_adaptive_hill_N" in worse else float("nan")
        text += (
            f" Where learning makes the RF force less flat, removing the crosstalk scales its RMSD by {xt:.2f} and the nominal Hill "
            f"model by {hill:.2f} (1: no change). The law flattens the EMG, i.e. the RF's activation; the force is activation times "
            f"the body's capacity, which on {w['body']} (seat {w['support']}) falls to {w['rf_capacity_ratio']:.2f} of its 90° value "
            f"at 45°, while the nominal Hill model's force-length changes by a factor {w['nominal_hill_fl_ratio']:.2f} over the "
            "range. A flat EMG is then a falling RF force. Whether a real RF behaves like this body's is the open question; only a "
            "measured force-length relation of the person's RF would settle it, which no session measures."
        )
    return text
