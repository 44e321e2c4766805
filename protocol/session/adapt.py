"""Adaptive isotonic exercise in the session (``--adapt [--adapt-gain G]``, issue 17).

The update law is :mod:`protocol.adaptive` (first-order iterative learning control). This module
wires it into a session, the same code for both plants:

- :func:`planner_sensitivity`: the planner's own ∂f_target/∂F, a central finite difference of
  :func:`protocol.planning.predicted_force_N` (nominal model, the plan's grid) about the planned
  profile, ± :data:`SENSITIVITY_STEP_N`;
- :func:`plan_force_limits`: what an update may never exceed: the cylinder's capacity and the largest
  pull and push any set of the plan asks for (an update can lower a force to zero, never raise it
  beyond what the plan already applies somewhere);
- :class:`SetAdapter`: one adaptive set. It holds the profile *as a table on the plan's grid* and the
  controller follows it by linear interpolation at the measured knee angle (held at the grid's ends).
  Why the table and not a refitted 4th-order polynomial: the ILC correction is local (a Gaussian
  Q-filter of 2°), which a quartic over 45° cannot represent, and the planner's own fit already
  misses the table by up to ``poly_max_error_N``; a refit would add that error to every update and
  turn a local correction into a global one. ``np.interp`` on 91 points costs about a microsecond,
  well inside the 200 Hz tick. After each repetition :meth:`SetAdapter.update` runs the analysis's
  own EMG chain (:func:`analysis.emg.linear_envelope` band-pass/rectify/2 Hz low-pass,
  :func:`analysis.emg.normalise` by the session's MVC reference from :func:`analysis.emg.mvc_reference`)
  on that repetition's raw EMG only (from :data:`EMG_PAD_S` before its start, data already recorded,
  to its end), bins it by the measured knee angle and applies :func:`protocol.adaptive.update_profile`;
  a repetition whose EMG is unusable (:func:`protocol.adaptive.check_repetition_emg`) leaves the
  profile unchanged and says why.
- :func:`simulate_adaptive_block`: the simulated plant's repetition-by-repetition loop (device loop
  for repetition k, the subject's response and EMG, the update, repetition k+1).

Proposed-method sets adapt; the constant-torque benchmark and the practice stay open loop.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from protocol.adaptive import AdaptSettings, AdaptUpdate, binned_envelope, check_repetition_emg, hill_force_factor, update_profile
from subjects.adaptive_law import SAFE_MVC_FRACTION, nominal_sensitivity, plan_force_limits_N, subject_force_limits_N
from subjects.errors import IsotonicError

__all__ = [
    "EMG_FULL_SCALE_V", "EMG_PAD_S", "SENSITIVITY_STEP_N", "SetAdapter", "adapt_metadata", "adaptive_labels",
    "make_adapters", "mvc_reference_from_raw", "plan_force_limits", "planner_sensitivity", "rf_knee_moment_arm_m", "simulate_adaptive_block",
    "subject_limits",
]

#: The EMG input range (±V) for the saturation check: the example rig samples the Myopac Jr.'s
#: analog output at ±5 V (``protocol/data/rig-example.toml`` ``[ai.emg]``); the simulated EMG is
#: recorded on the same scale.
EMG_FULL_SCALE_V = 5.0
#: Raw EMG before a repetition's start that its envelope is computed with (s): already recorded
#: when the repetition starts, it lets the band-pass and the 2 Hz low-pass settle before the range
#: the update bins (a 2 Hz low-pass needs about half a second).
EMG_PAD_S = 1.0
#: Half-width of the central difference of the planner's predicted target force (N of actuator
#: force): small against the profile (hundreds of N) and large against the solver's tolerance.
SENSITIVITY_STEP_N = 5.0


def adaptive_labels(program) -> list[str]:
    """Labels of the sets of ``program`` that adapt: the proposed sets when ``--adapt`` is on."""
    if program.config.protocol.adapt_gain is None:
        return []
    return [s.label for s in program.plan.sets if s.method == "proposed"]


def settings_of(program) -> AdaptSettings:
    """The update law's settings of a session (the gain from ``--adapt-gain``, the EMG-to-force
    assumption from ``--adapt-emg-model``)."""
    protocol = program.config.protocol
    return AdaptSettings(gain=float(protocol.adapt_gain), emg_model=str(getattr(protocol, "adapt_emg_model", "proportional")))


def adapt_metadata(program) -> dict[str, Any]:
    """The ``adapt`` metadata record: settings, sets, limits, and how the controller follows."""
    lo, hi = plan_force_limits(program.plan)
    return {
        "settings": json.dumps(dataclasses.asdict(settings_of(program))),
        "sets": json.dumps(adaptive_labels(program)),
        "force_limits_N": json.dumps([lo, hi]),
        "subject_limit": json.dumps({"safe_fraction_of_max_knee_moment": SAFE_MVC_FRACTION,
                                     "source": "planner model's maximal knee moments (subjects.adaptive_law.subject_force_limits_N)"}),
        "law": "P-type ILC with Q-filter (protocol.adaptive): F_{k+1} = clip(F_k + sat(Q[-L e_k fbar / S]))",
        "reference": "profile table on the plan's grid, linear interpolation at the measured knee angle",
        "emg_chain": "analysis.emg.linear_envelope on the repetition's raw EMG, normalised by the session's MVC reference",
    }


def planner_sensitivity(model, geometry, set_plan, step_N: float = SENSITIVITY_STEP_N) -> np.ndarray:
    """∂f_target/∂F of the planner's model along the set's grid (dimensionless).

    Central difference of the planner's prediction (the set's target muscle) about the planned
    actuator force, with the planner's nominal lever: :func:`subjects.adaptive_law.nominal_sensitivity`,
    the computation of :func:`protocol.planning.predicted_force_N` (one implementation, which the
    robustness evaluation runs too).

    Parameters
    ----------
    model, geometry
        The nominal model and the device geometry the plan was made with.
    set_plan : protocol.planning.SetPlan
    step_N : float
        Half-width of the difference, N.

    Returns
    -------
    ndarray, shape (G,)
        On ``set_plan.knee_deg``; negative where more pull (F < 0) loads the target more.
    """
    from protocol.planning import _grid

    knee = np.asarray(set_plan.knee_deg, dtype=float)
    grid = _grid(model, geometry, knee)
    return nominal_sensitivity(model, geometry.support, geometry.hip_flexion_deg, knee, geometry.ankle_dorsiflexion_deg, grid.b,
                               np.asarray(set_plan.actuator_force_N, dtype=float), muscle=set_plan.muscle, step_N=step_N)


def plan_force_limits(the_plan) -> tuple[float, float]:
    """(lowest, highest) actuator force an adaptive profile may take, N (< 0 pulls).

    The cylinder's capacity (``limits.max_pull_N``, ``limits.max_push_N``) and the plan's own
    largest pull and push over all its sets: an update never applies more than the plan already
    does somewhere; it can always lower the force to zero.
    """
    return plan_force_limits_N([s.actuator_force_N for s in (*the_plan.sets, *the_plan.benchmark)],
                               the_plan.limits.max_pull_N, the_plan.limits.max_push_N)


def subject_limits(model, geometry, set_plan) -> tuple[np.ndarray, np.ndarray]:
    """The subject-feasibility clamp of a set on its grid (:func:`subjects.adaptive_law.subject_force_limits_N`
    with the planner's model, seat rule, posture and device lever), N."""
    from protocol.planning import _grid

    knee = np.asarray(set_plan.knee_deg, dtype=float)
    grid = _grid(model, geometry, knee)
    return subject_force_limits_N(model, geometry.support, geometry.hip_flexion_deg, knee, geometry.ankle_dorsiflexion_deg, grid.b,
                                  np.asarray(set_plan.actuator_force_N, float))


def rf_knee_moment_arm_m(model, geometry, knee_deg: np.ndarray) -> np.ndarray:
    """The rectus femoris' knee moment arm of the planner's model at the seated posture (TABLE III
    sign), m, for the ``hill`` EMG model."""
    from subjects.moment_arms import moment_arms

    knee = np.asarray(knee_deg, dtype=float)
    A = moment_arms(model, np.full(knee.shape, geometry.hip_flexion_deg), knee, np.full(knee.shape, geometry.ankle_dorsiflexion_deg), check=False)
    return A[:, 1, model.muscle_index("rectus_femoris")]


def mvc_reference_from_raw(emg_V: np.ndarray, fs_hz: float) -> float:
    """The session's MVC reference (V) from the MVC trial's raw EMG: the analysis's envelope and
    its best sustained second (:func:`analysis.emg.mvc_reference`)."""
    from analysis.emg import EnvelopeParams, linear_envelope, mvc_reference

    params = EnvelopeParams()
    return mvc_reference(linear_envelope(np.asarray(emg_V, float), fs_hz, params), fs_hz, params)


@dataclass
class SetAdapter:
    """The profile of one adaptive set, repetition by repetition.

    Attributes
    ----------
    set_index, label : the set
    grid_knee_deg : ndarray, shape (G,)
        The plan's grid, in the plan's order (90 -> 45 deg).
    planned_force_N : ndarray, shape (G,)
        The planned table, where the profile starts (clipped to the limits); ``actuator_force_N`` is
        the profile the next repetition uses.
    desired_force_N, sensitivity : ndarray, shape (G,)
    force_limits_N : (low, high)
        The plan's limits (floats, N).
    settings : AdaptSettings
    subject_limits_N : (low, high) of ndarray, shape (G,), optional
        The subject-feasibility clamp (:func:`subject_limits`); the update keeps within both.
    rf_knee_moment_arm_m : ndarray, shape (G,), optional
        Needed by the ``hill`` EMG model (:func:`rf_knee_moment_arm_m`).
    mvc_reference_V : float
    emg_fs_hz : float
    history : list of dict
        Per repetition: ``rep_index``, ``actuator_force_N``, ``step_N``, ``emg_error`` (the profile
        it used and how it came about).

    On the rig :meth:`update` runs in a worker thread while the tick loop calls
    :meth:`reference_N` and :meth:`start_repetition`: the profile, its step and its error are one
    tuple replaced in a single assignment, so the loop never sees a half-made update.
    """

    set_index: int
    label: str
    grid_knee_deg: np.ndarray
    planned_force_N: np.ndarray
    desired_force_N: np.ndarray
    sensitivity: np.ndarray
    force_limits_N: tuple[float, float]
    settings: AdaptSettings
    mvc_reference_V: Optional[float]
    emg_fs_hz: float
    full_scale_V: float = EMG_FULL_SCALE_V
    history: list[dict[str, Any]] = field(default_factory=list)
    subject_limits_N: Optional[tuple[np.ndarray, np.ndarray]] = None
    rf_knee_moment_arm_m: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        g = np.asarray(self.grid_knee_deg, dtype=float)
        self._order = np.argsort(g)
        self._x = g[self._order]
        lo, hi = self.force_limits_N
        n = g.size
        self._state = (np.clip(np.asarray(self.planned_force_N, dtype=float), lo, hi), np.zeros(n), np.full(n, np.nan))
        if self.mvc_reference_V is not None and not (np.isfinite(self.mvc_reference_V) and self.mvc_reference_V > 0):
            raise IsotonicError(f"adaptive set {self.label}: the MVC reference is {self.mvc_reference_V!r} V; the EMG cannot be normalised")
        if self.settings.emg_model == "hill" and self.rf_knee_moment_arm_m is None:
            raise IsotonicError(f"adaptive set {self.label}: --adapt-emg-model hill needs the rectus femoris' moment arm")
        # What an update may take at each grid angle: the plan's limits and the subject's.
        s_lo, s_hi = self.subject_limits_N if self.subject_limits_N is not None else (np.full(n, -np.inf), np.full(n, np.inf))
        self._limits = (np.maximum(lo, np.asarray(s_lo, float)), np.minimum(hi, np.asarray(s_hi, float)))

    @property
    def actuator_force_N(self) -> np.ndarray:
        """The profile the next repetition uses, N, shape (G,)."""
        return self._state[0]


    # The controller's side: cheap, called per tick (rig) or per block (simulation). --------------
    def reference_N(self, knee_flexion_deg, profile_N: Optional[np.ndarray] = None):
        """Actuator force reference (N) at measured knee angles: linear interpolation of the
        profile table (``profile_N``, default the current one), held at the grid's ends."""
        p = self.actuator_force_N if profile_N is None else profile_N
        return np.interp(knee_flexion_deg, self._x, np.asarray(p, float)[self._order])

    def start_repetition(self, rep_index: int) -> dict[str, Any]:
        """Note that repetition ``rep_index`` uses the current profile; returns its history entry
        (what ``/adapt/profile`` records)."""
        force, step, error = self._state
        entry = {"rep_index": int(rep_index), "actuator_force_N": force.copy(), "step_N": step.copy(), "emg_error": error.copy()}
        self.history.append(entry)
        return entry

    # The update, between repetitions. -----------------------------------------------------------
    def update(self, knee_flexion_deg: np.ndarray, t_s: np.ndarray, emg_V: np.ndarray, emg_t0_s: float) -> AdaptUpdate:
        """The profile for the next repetition from the one just finished.

        Parameters
        ----------
        knee_flexion_deg, t_s : ndarray, shape (T,)
            The repetition's device ticks: measured knee angle (deg) and session time (s).
        emg_V : ndarray, shape (N,)
            Raw EMG from ``emg_t0_s`` (s) at ``emg_fs_hz``, covering the repetition (and up to
            :data:`EMG_PAD_S` before it).

        Returns
        -------
        AdaptUpdate
            ``skipped`` says why the profile was left unchanged (bad EMG, too little range).
        """
        from analysis.emg import EnvelopeParams, linear_envelope, normalise, resample_to_clock

        if self.mvc_reference_V is None:
            n = self.actuator_force_N.size
            return AdaptUpdate(self.actuator_force_N.copy(), np.zeros(n), np.full(n, np.nan), "no MVC reference yet")
        knee = np.asarray(knee_flexion_deg, dtype=float)
        t = np.asarray(t_s, dtype=float)
        x = np.asarray(emg_V, dtype=float)
        fs = self.emg_fs_hz
        t_emg = emg_t0_s + np.arange(x.size) / fs
        in_rep = (t_emg >= t[0] - 0.5 / fs) & (t_emg <= t[-1] + 0.5 / fs) if t.size else np.zeros(x.size, bool)
        reason = check_repetition_emg(x[in_rep], full_scale_V=self.full_scale_V)
        upd: Optional[AdaptUpdate] = None
        if reason is None:
            try:
                env = normalise(linear_envelope(x, fs, EnvelopeParams()), self.mvc_reference_V)
            except IsotonicError as exc:  # too short to filter
                reason = f"EMG not usable: {exc}"
            else:
                norm = resample_to_clock(t_emg, env, t)
                reason = check_repetition_emg(x[in_rep], full_scale_V=self.full_scale_V, envelope_norm=norm)
                if reason is None:
                    binned = binned_envelope(knee, norm, self.grid_knee_deg)
                    if self.settings.emg_model == "hill":
                        # The force estimate: the envelope (as activation) times the nominal Hill
                        # factors at the knee velocity measured in this repetition's bins.
                        velocity = binned_envelope(knee, np.gradient(knee, t) if t.size > 1 else np.zeros_like(knee), self.grid_knee_deg)
                        binned = binned * hill_force_factor(self.grid_knee_deg, velocity, self.rf_knee_moment_arm_m)
                    upd = update_profile(self.actuator_force_N, binned, self.desired_force_N, self.sensitivity, self.grid_knee_deg,
                                         force_limits_N=self._limits, settings=self.settings)
                    reason = upd.skipped
        if upd is None or upd.skipped is not None:
            n = self.actuator_force_N.size
            upd = AdaptUpdate(self.actuator_force_N.copy(), np.zeros(n), np.full(n, np.nan), reason)
        self._state = (upd.actuator_force_N, upd.step_N, upd.error)
        return upd


def make_adapters(program, mvc_reference_V: Optional[float], emg_fs_hz: float, full_scale_V: float = EMG_FULL_SCALE_V) -> dict[str, SetAdapter]:
    """One :class:`SetAdapter` per adaptive set of ``program`` (by label), from its plan and the
    session's MVC reference (``None``: set later, before the first update, as on the rig)."""
    labels = adaptive_labels(program)
    if not labels:
        return {}
    settings = settings_of(program)
    limits = plan_force_limits(program.plan)
    if settings.emg_model == "hill" and program.plan.muscle != "rectus_femoris":
        raise IsotonicError(f"--adapt-emg-model hill is a nominal Hill model of the rectus femoris; the plan targets {program.plan.muscle}: "
                            "use --adapt-emg-model proportional")
    index = {s.label: s.index for s in program.schedule.sets}
    out = {}
    for label in labels:
        sp = program.plan.by_label(label)
        arm = rf_knee_moment_arm_m(program.model, program.geometry, sp.knee_deg) if settings.emg_model == "hill" else None
        out[label] = SetAdapter(
            set_index=index.get(label, -1), label=label, grid_knee_deg=np.asarray(sp.knee_deg, float),
            planned_force_N=np.asarray(sp.actuator_force_N, float), desired_force_N=np.asarray(sp.desired_force_N, float),
            sensitivity=planner_sensitivity(program.model, program.geometry, sp), force_limits_N=limits, settings=settings,
            mvc_reference_V=None if mvc_reference_V is None else float(mvc_reference_V), emg_fs_hz=float(emg_fs_hz),
            full_scale_V=full_scale_V, subject_limits_N=subject_limits(program.model, program.geometry, sp), rf_knee_moment_arm_m=arm,
        )
    return out


def profile_record(adapter: SetAdapter, entry: dict[str, Any], t_s: float) -> dict[str, Any]:
    """Keyword arguments of ``SessionWriter.write_adapt_profile`` for one history entry."""
    return dict(t_s=float(t_s), set_index=adapter.set_index, rep_index=entry["rep_index"], knee_flexion_deg=adapter.grid_knee_deg,
                actuator_force_N=entry["actuator_force_N"], step_N=entry["step_N"], emg_error=entry["emg_error"])


def skipped_message(adapter: SetAdapter, rep_index: int, reason: str) -> str:
    """The ``/log`` line of a repetition whose EMG left the profile unchanged."""
    return f"{adapter.label} rep {rep_index}: adaptive update skipped, profile unchanged ({reason})"


# ----------------------------------------------------------------------------------------------
# The simulated plant's loop


def _slice_movement(mov, a: int, b: int):
    """The samples [a, b) of a movement, its time from their start and its repetitions renumbered
    to those that start there."""
    T = mov.n_samples
    changes = {}
    for f in dataclasses.fields(mov):
        v = getattr(mov, f.name)
        if isinstance(v, np.ndarray) and v.shape[:1] == (T,) and f.name not in ("rep_start_idx", "rep_end_idx"):
            changes[f.name] = v[a:b]
    changes["t_s"] = mov.t_s[a:b] - mov.t_s[a]
    keep = (mov.rep_start_idx >= a) & (mov.rep_start_idx < b)
    changes["rep_start_idx"] = mov.rep_start_idx[keep] - a
    changes["rep_end_idx"] = np.minimum(mov.rep_end_idx[keep], b) - a
    return dataclasses.replace(mov, **changes)


def _slice_kinematics(kin, a: int, b: int, T: int):
    """The samples [a, b) of the cylinder kinematics, its posed leg (``pose``, reused for the leg's
    weight at the same samples) included."""
    def per_sample(obj):
        return {f.name: getattr(obj, f.name)[a:b] for f in dataclasses.fields(obj)
                if isinstance(getattr(obj, f.name), np.ndarray) and getattr(obj, f.name).shape[:1] == (T,)}

    changes = per_sample(kin)
    pose = getattr(kin, "pose", None)
    if pose is not None:
        changes["pose"] = dataclasses.replace(pose, **per_sample(pose))
    return dataclasses.replace(kin, **changes)


def simulate_adaptive_block(
    mov, kin, t0_s: float, adapter: SetAdapter, subject, run_device: Callable[[Callable[[np.ndarray], np.ndarray]], dict[str, np.ndarray]],
    emg_fs_hz: float, device_rate_hz: float,
):
    """Simulate an adaptive set repetition by repetition.

    For repetition k: the device loop runs with repetitions 0..k's profiles (the whole block again:
    the loop is causal and its noise stream fixed, so everything up to repetition k's end is what the
    earlier runs gave); the subject responds to the force of chunk k (its repetition, hold, return and
    pause, from its start to the next repetition's) with its state carried on; the update from
    repetition k's EMG gives repetition k+1's profile.

    Parameters
    ----------
    mov, kin : the block's movement and the subject's cylinder kinematics
    t0_s : float
        Session time of the block's first sample.
    adapter : SetAdapter
    subject
        The simulated subject (its ``respond`` seam).
    run_device : callable
        ``run_device(reference)`` runs the device loop over the block with ``reference``
        (measured knee (1, T) -> force (1, T), N) and returns its columns (with ``force_actual_N``).
    emg_fs_hz, device_rate_hz : float

    Returns
    -------
    device : dict of columns of the last run
    response : (ground_truth, emg_V, warnings), the chunks' responses joined (what
        ``protocol.session.simulated.BlockResponse`` holds)
    records : list of ``write_adapt_profile`` keyword dicts, one per repetition
    logs : list of (t_s, level, message): the skipped updates
    """
    T = mov.n_samples
    starts = np.asarray(mov.rep_start_idx, dtype=int)
    R = starts.size
    if R == 0:
        raise IsotonicError(f"adaptive set {adapter.label} has no repetitions")
    bounds = [0, *starts[1:].tolist(), T]
    t = t0_s + mov.t_s
    profiles: list[np.ndarray] = []
    records, logs = [], []
    parts: list = []
    emg_parts: list[np.ndarray] = []
    emg_per_tick = int(round(emg_fs_hz / device_rate_hz))
    dev = None

    def reference(measured: np.ndarray) -> np.ndarray:
        out = np.empty_like(measured, dtype=float)
        for k in range(R):
            a, b = bounds[k], bounds[k + 1]
            out[:, a:b] = adapter.reference_N(measured[:, a:b], profiles[min(k, len(profiles) - 1)])
        return out

    for k in range(R):
        entry = adapter.start_repetition(k)
        profiles.append(entry["actuator_force_N"])
        records.append(profile_record(adapter, entry, float(t[starts[k]])))
        dev = run_device(reference)
        a, b = bounds[k], bounds[k + 1]
        resp = subject.respond(_slice_movement(mov, a, b), dev["force_actual_N"][a:b], _slice_kinematics(kin, a, b, T), t0_s + a / device_rate_hz)
        parts.append(resp)
        emg_parts.append(np.asarray(resp.emg_V))
        if k == R - 1:
            break
        r0, r1 = int(starts[k]), int(mov.rep_end_idx[k])
        emg = np.concatenate(emg_parts)
        e0 = max(0, int(round((t[r0] - t0_s - EMG_PAD_S) * device_rate_hz)) * emg_per_tick)
        upd = adapter.update(dev["knee_flexion_deg"][r0:r1], t[r0:r1], emg[e0:r1 * emg_per_tick], t0_s + e0 / emg_fs_hz)
        if upd.skipped is not None:
            logs.append((float(t[r1 - 1]), "warning", skipped_message(adapter, k, upd.skipped)))
    truth = {key: np.concatenate([p.ground_truth[key] for p in parts]) for key in parts[0].ground_truth}
    warnings = [w for p in parts for w in p.warnings]
    return dev, (truth, np.concatenate(emg_parts), warnings), records, logs


# ----------------------------------------------------------------------------------------------
# The rig: the updates in a worker thread, while the leg returns


def recorded_mvc_reference(folder) -> Optional[float]:
    """The MVC reference (V) of a session's recorded MVC trial(s) (resuming an adaptive session on
    the rig), or None when none was recorded."""
    from analysis.segmentation import mvc_windows
    from sessions.reader import read_session

    session = read_session(folder, allow_truncated=True)
    t, x, fs = session.emg_t_s, session.emg_V, session.emg_fs_hz
    refs = []
    for t0, t1 in mvc_windows(session.events):
        sel = (t >= t0) & (t <= t1)
        if sel.sum() > fs:
            refs.append(mvc_reference_from_raw(x[sel], fs))
    return max(refs) if refs else None


class RigAdaptation:
    """Adaptive sets on the rig.

    The 200 Hz tick loop only reads the profile (:meth:`SetAdapter.reference_N`, ~1 µs), notes
    each repetition's start and hands each finished repetition's ticks and raw EMG to
    :meth:`submit`, which queues them; a worker thread runs the update (the analysis's EMG chain,
    binning, the ILC law: a few ms) while the leg returns, never inside a tick. The MVC reference is
    computed the same way from the MVC trial's raw EMG (:meth:`submit_mvc`). A repetition that
    starts before its update is done uses the profile as it is then (and the update lands for the
    one after); :meth:`poll` gives the finished updates so that the loop logs the skipped ones.

    Parameters
    ----------
    program : SessionProgram
    emg_fs_hz : float
        The rig's raw EMG rate.
    full_scale_V : float
        The EMG input range (±V).
    """

    def __init__(self, program, emg_fs_hz: float, full_scale_V: float = EMG_FULL_SCALE_V) -> None:
        import queue
        import threading

        # Everything slow happens here, before the loop: the planner's sensitivities.
        self.adapters = make_adapters(program, None, emg_fs_hz, full_scale_V)
        self.emg_fs_hz = float(emg_fs_hz)
        self.error: Optional[BaseException] = None
        self._jobs: "queue.SimpleQueue" = queue.SimpleQueue()
        self._done: "queue.SimpleQueue" = queue.SimpleQueue()
        self._idle = threading.Event()
        self._idle.set()
        self._pending = 0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="isotonic-adapt", daemon=True)
        self._thread.start()

    def adapter(self, label: str) -> Optional[SetAdapter]:
        return self.adapters.get(label)

    def set_mvc_reference(self, reference_V: float) -> None:
        """The session's MVC reference (V), e.g. from a recorded MVC trial when resuming."""
        if not (np.isfinite(reference_V) and reference_V > 0):
            raise IsotonicError(f"the MVC reference is {reference_V!r} V; the adaptive sets cannot normalise the EMG")
        for a in self.adapters.values():
            a.mvc_reference_V = float(reference_V)

    def _put(self, job) -> None:
        with self._lock:
            self._pending += 1
            self._idle.clear()
        self._jobs.put(job)

    def submit_mvc(self, emg_V) -> None:
        """Queue the MVC reference from the MVC trial's raw EMG (an array, or a list of per-tick
        blocks, that the loop no longer writes)."""
        self._put(("mvc", emg_V))

    def submit(self, adapter: SetAdapter, rep_index: int, knee_flexion_deg, t_s, emg_blocks, emg_t0_s: float) -> None:
        """Queue the update after repetition ``rep_index``: its ticks' measured knee (deg) and session
        times (s), and the raw EMG blocks (one per tick, from ``emg_t0_s``) — lists the loop hands
        over and no longer appends to."""
        self._put(("rep", adapter, rep_index, knee_flexion_deg, t_s, emg_blocks, emg_t0_s))

    def poll(self) -> list[tuple[SetAdapter, int, AdaptUpdate]]:
        """The updates finished since the last call (never blocks)."""
        import queue

        out = []
        while True:
            try:
                out.append(self._done.get_nowait())
            except queue.Empty:
                return out

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Wait until every queued job is done (tests; never from the tick loop)."""
        return self._idle.wait(timeout_s)

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                if job[0] == "mvc":
                    x = np.concatenate([np.asarray(b, float).ravel() for b in job[1]]) if isinstance(job[1], list) else job[1]
                    self.set_mvc_reference(mvc_reference_from_raw(np.asarray(x, float), self.emg_fs_hz))
                else:
                    _, adapter, rep_index, knee, t, blocks, emg_t0 = job
                    emg = np.concatenate([np.asarray(b, float).ravel() for b in blocks]) if blocks else np.zeros(0)
                    upd = adapter.update(np.asarray(knee, float), np.asarray(t, float), emg, emg_t0)
                    self._done.put((adapter, rep_index, upd))
            except BaseException as exc:  # an update that fails leaves the profile as it is
                self.error = exc
                if job[0] == "rep":
                    n = job[1].actuator_force_N.size
                    self._done.put((job[1], job[2], AdaptUpdate(job[1].actuator_force_N.copy(), np.zeros(n), np.full(n, np.nan),
                                                                f"update failed: {exc}")))
            finally:
                with self._lock:
                    self._pending -= 1
                    if self._pending == 0:
                        self._idle.set()
