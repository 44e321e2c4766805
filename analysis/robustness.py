"""Model robustness: what the planned force profiles do to bodies the planner never saw.

The device plans with the nominal nine-muscle model; a simulated subject responds with its own body
(:func:`subjects.bodies.make_body`). This module asks the question without the noise of a session: a
*quasi-static* evaluation (fresh muscles, no fatigue, no co-contraction, no movement dynamics) of a
cylinder force profile on one subject's body, seated as recorded, with the device as it was fitted
to that subject (the runner records the device's torques per newton on the plan's 0.5 deg knee grid
in the ``device_fit`` metadata, so nothing here imports ``protocol``).

For every recorded subject (rebuilt from the seed and id in its metadata through ``subjects``),
both bodies and every support rule, and every f5d of the plan, it compares the true RF force under
the planned profile and under its constant-torque benchmark (the planned knee torque at the initial
angle, held, derived with the plan's own lever as the planner derives it):

``true_rf_reduction = mean over subjects of 1 - RMSD_plan / RMSD_constant``, each RMSD of the true
RF force about its own mean over the range, and ``true_rf_mean_N`` the cohort mean of the true RF
force under the plan.

**The adaptive mode** (``--adapt``, issue 17) is evaluated the same way: starting from the plan, the
SAME update law the session runs (:func:`subjects.adaptive_law.update_profile`, shared so that this
module need not import ``protocol``) is iterated for :data:`ADAPT_REPS` repetitions against the
body's quasi-static response, each repetition's EMG being what the session's electrode model
(:mod:`subjects.emg`) would pick up noise-free: the envelope of the target's excitation plus the
subject's vasti crosstalk, ``sqrt(e(u_RF)^2 + (x e(u_VI))^2)`` (two independent Gaussian carriers;
``e`` the subject's amplitude-activation curve, ``x`` its crosstalk fraction). The law's
sensitivity S is the planner's (:func:`subjects.adaptive_law.nominal_sensitivity`: the nominal
model and seat rule, with the device as fitted), its limits the plan's and the subject clamp's.
Three variants: ``adaptive`` (the default ``proportional`` EMG model), ``adaptive_hill`` (the
``hill`` EMG model; quasi-static, so only its force-length factor acts), and ``adaptive_rf_only``,
a diagnostic no electrode can give: the RF's own EMG without crosstalk, which separates what the
crosstalk costs from what the EMG-force relation costs. Each reports the true RF force's RMSD
averaged over the last :data:`analysis.adaptive.LAST_REPS` repetitions (the issue's measure). A
subject, body and rule where the muscles cannot meet the plan's demand (``n_infeasible``: forces
then only the closest achievable) is not iterated. What it leaves out: the EMG noise, fatigue, movement (force-velocity) and the device's tracking,
which the simulated sessions have (``bench/adaptive.py``).

What this can show: whether a plan made with one model still flattens the force of a muscle whose
moment arms, strengths and recruitment differ (the paper's section-5 question), and how much that
depends on how the seat carries the thigh. What it cannot show: that any of these bodies is a real
person's; the bodies share the cohort's anthropometry, and the answer is only as good as the
independent model (Rajagopal et al. 2016 / Lai 2017 / Uhlrich 2022) and static optimisation.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from subjects.errors import IsotonicError

__all__ = ["RobustnessInput", "robustness_input", "evaluated", "evaluate_force_profile", "constant_torque_force_N", "subject_robustness",
           "cohort_robustness", "BENCHMARK_F5D_N", "ADAPT_REPS", "ADAPT_VARIANTS", "noise_free_envelope"]

#: The benchmark sets of the paper (N): always evaluated, with the plan's other f5d.
BENCHMARK_F5D_N = (200.0, 550.0)
_BODIES = ("rajagopal2023", "nine-muscle")
_SUPPORTS = ("planner", "contact", "none")
_REFINE = 8
# A constant-torque RF force flatter than this (RMSD, N, plus a fraction of its mean; e.g. RF
# saturated along most of the range) leaves nothing to reduce: that subject's reduction is None
# rather than a ratio of near-zero deviations.
_FLAT_N = 1e-3
_FLAT_FRACTION = 1e-3
#: Repetitions of the adaptive iteration: the paper's set of 10.
ADAPT_REPS = 10
#: The adaptive variants evaluated: (name, EMG model of the update, crosstalk in the EMG).
ADAPT_VARIANTS = (("adaptive", "proportional", True), ("adaptive_hill", "hill", True), ("adaptive_rf_only", "proportional", False))


def _load(v: Any) -> Any:
    for _ in range(2):
        if isinstance(v, (str, bytes)):
            try:
                v = json.loads(v)
            except ValueError:
                return v
    return v


@dataclass(frozen=True)
class RobustnessInput:
    """What one recorded session contributes (small and picklable).

    ``device_knee_deg`` (M,) ascending and ``device_torque_per_N`` (M, 3): hip, knee, ankle torques
    per newton of cylinder force at the fitted mount (TABLE III signs); ``plan`` the attached plan.
    """

    subject: str
    seed: int
    subject_id: int
    seated_hip_flexion_deg: float
    ankle_dorsiflexion_deg: float
    device_knee_deg: np.ndarray
    device_torque_per_N: np.ndarray
    plan: Mapping[str, Any]
    nominal_model: Mapping[str, Any]
    planner_support: Mapping[str, Any]
    body: str
    support: str
    #: The recorded ``adapt`` settings of an adaptive session (``{}``: open loop; the update law's
    #: defaults are used).
    adapt_settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    #: :func:`subject_robustness` rows for the default bodies and rules, when already evaluated
    #: (:func:`evaluated`: in the folder analysis's worker processes, so subjects run in parallel).
    rows: tuple | None = None


def robustness_input(session: Any) -> RobustnessInput | None:
    """The robustness input of a session, or None when it lacks what is needed (a rig session, or a
    recording made before the runner recorded the fitted device)."""
    from analysis.phases import attached_plan
    meta = getattr(session, "metadata", None) or {}
    fit = _load(meta.get("device_fit"))
    ses = _load(meta.get("session")) or {}
    raw_plan = (getattr(session, "attachments", None) or {}).get("plan.json")
    if not isinstance(fit, Mapping) or "moment_arms" not in fit or raw_plan is None or "seed" not in ses:
        return None
    arms = _load(fit["moment_arms"])
    model = _load(meta.get("model")) or {}
    body = _load(meta.get("body")) or {}
    geometry = _load(model.get("geometry")) or {}
    label = str(ses.get("subject", ""))
    try:
        sid = int(label.split("-")[-1])
        knee = np.asarray(arms["knee_deg"], float)
        torque = np.stack([np.asarray(arms[k], float) for k in ("hip_Nm_per_N", "knee_Nm_per_N", "ankle_Nm_per_N")], axis=1)
        return RobustnessInput(
            subject=label, seed=int(ses["seed"]), subject_id=sid, seated_hip_flexion_deg=float(_load(fit["seated_hip_flexion_deg"])),
            ankle_dorsiflexion_deg=float(_load(fit["ankle_dorsiflexion_deg"])), device_knee_deg=knee, device_torque_per_N=torque,
            plan=attached_plan(session.attachments), nominal_model=_load(model.get("nominal_model")) or {},
            planner_support=geometry.get("support") or {}, body=str(body.get("body", "")), support=str(body.get("support", "")),
            adapt_settings=_load((_load(meta.get("adapt")) or {}).get("settings")) or {},
        )
    except (KeyError, TypeError, ValueError):
        return None


def evaluated(inp: RobustnessInput | None) -> RobustnessInput | None:
    """``inp`` with its :func:`subject_robustness` rows (default bodies and rules) computed, for
    :func:`cohort_robustness` to collect; None stays None."""
    if inp is None or inp.rows is not None:
        return inp
    return dataclasses.replace(inp, rows=tuple(subject_robustness(inp)))


def evaluate_force_profile(body, knee_flexion_deg, actuator_force_N, device_torque_per_N, *, hip_flexion_deg: float,
                           ankle_dorsiflexion_deg: float):
    """Quasi-static response of one body to cylinder force profiles: one batched solve.

    Parameters
    ----------
    body : subjects.body.Body
        The body with its own support rule (fresh muscles: fatigue is not applied here).
    knee_flexion_deg : array_like, shape (M,)
        Knee angles (deg of flexion).
    actuator_force_N : array_like, shape (M,) or (P, M)
        Cylinder force at each angle (N; < 0 pulls, resisting extension), for one or P profiles.
    device_torque_per_N : array_like, shape (M, 3)
        Device hip, knee, ankle torques per newton at those angles (TABLE III signs).
    hip_flexion_deg, ankle_dorsiflexion_deg : float
        The seated posture (deg).

    Returns
    -------
    subjects.body.BodyResponse
        T = M (or P * M, profile after profile) rows. The body's own steps of
        :meth:`subjects.body.Body.respond` without fatigue and co-contraction, with the muscles'
        geometry read isometrically at every angle (no fibre velocity, excitation = activation):
        the muscles' geometry is computed once for the M angles and shared by the P profiles.
    """
    return _QuasiStatic(body, knee_flexion_deg, device_torque_per_N, hip_flexion_deg, ankle_dorsiflexion_deg)(actuator_force_N)


def _fine_grid(knee: np.ndarray) -> np.ndarray:
    """``knee`` (M,) with each interval split into :data:`_REFINE` (``np.linspace`` of each interval,
    endpoint excluded, then the last angle), shape ((M - 1) * _REFINE + 1,)."""
    M = knee.size
    if M > 1 and np.all((knee[1:] - knee[:-1]) / _REFINE != 0.0):
        # Every interval in one linspace: each interval the same numbers as alone (numpy treats a
        # zero step differently, and then for the whole array at once: those go one at a time).
        return np.concatenate([np.linspace(knee[:-1], knee[1:], _REFINE, endpoint=False, axis=1).ravel(), knee[-1:]])
    if M > 1:
        return np.concatenate([np.linspace(knee[i], knee[i + 1], _REFINE, endpoint=False) for i in range(M - 1)] + [knee[-1:]])
    return knee


class _QuasiStatic:
    """:func:`evaluate_force_profile` for one body, sweep and posture: the muscles' geometry once,
    then any number of force profiles (the adaptive iteration solves ten in a row)."""

    def __init__(self, body, knee_flexion_deg, device_torque_per_N, hip_flexion_deg: float, ankle_dorsiflexion_deg: float,
                 shared: "_QuasiStatic | None" = None) -> None:
        knee = np.asarray(knee_flexion_deg, float)
        per_N = np.asarray(device_torque_per_N, float)
        if knee.ndim != 1 or per_N.shape != (knee.size, 3):
            raise IsotonicError("a force profile needs knee angles (M,), forces (M,) or (P, M) and device torques per newton (M, 3)")
        self.body, self.knee, self.per_N = body, knee, per_N
        self.hip, self.ankle = float(hip_flexion_deg), float(ankle_dorsiflexion_deg)
        # ``shared``: another _QuasiStatic of the same subject's body, sweep, device and posture (a
        # body's muscle geometry does not depend on its seat rule): its geometry and tiled inputs
        # are used, computed once for all rules.
        if shared is None:
            self.geo, self._tiles = self._geometry(), {}
        else:
            self.geo, self._tiles = shared.geo, shared._tiles

    def _geometry(self):
        knee = self.knee
        # Isometric at every angle. The body solves its passive fibre equilibrium every
        # _EQUILIBRIUM_STRIDE samples and interpolates (sized for 200 Hz movement: < 9 deg apart); on a
        # 0.5 deg grid that would be 20 deg apart, so read it on a grid _REFINE times finer and keep
        # every _REFINE-th row.
        fine = _fine_grid(knee)
        geo = self.body.geometry(np.full(fine.size, self.hip), fine, np.full(fine.size, self.ankle))
        keep = np.arange(0, fine.size, _REFINE)
        return type(geo)(moment_arms_m=geo.moment_arms_m[keep], max_active_force_N=geo.max_active_force_N[keep],
                         passive_force_N=geo.passive_force_N[keep], clipped_samples=geo.clipped_samples)

    def _tiled(self, P: int):
        """The geometry, angles and device torques per newton repeated for P profiles (the same P
        recurs for every repetition of the adaptive iteration: built once; read only)."""
        cache = self._tiles
        if P not in cache:
            geo, M = self.geo, self.knee.size
            tile = lambda a: np.tile(a, (P,) + (1,) * (a.ndim - 1))  # noqa: E731
            # (The moment arms are tiled only for a full response, _full_geometry: the adaptive
            # repetitions' batches never read them.)
            tiled = type(geo)(moment_arms_m=None, max_active_force_N=tile(geo.max_active_force_N),
                              passive_force_N=tile(geo.passive_force_N), clipped_samples=geo.clipped_samples * P)
            hip_all, knee_all, ankle_all = np.tile(np.full(M, self.hip), P), np.tile(self.knee, P), np.tile(np.full(M, self.ankle), P)
            # The leg's weight at these postures and the recruitment's moments per activation (fresh
            # muscles) do not depend on the force profile nor on the seat rule: once per body and P.
            from subjects.leg import gravity_torques

            gravity = gravity_torques(self.body.subject.model, hip_all, knee_all, ankle_all)
            if "fixed" not in cache:
                cache["fixed"] = self.body._fixed_problem(geo, np.ones((M, len(self.body.muscles))))
            fixed = cache["fixed"].tiled(P, tiled)
            cache[P] = (tiled, hip_all, knee_all, ankle_all, tile(self.per_N), gravity, fixed)
        return cache[P]

    def __call__(self, actuator_force_N, *, drive_only: bool = False):
        """The BodyResponse of the profiles (``drive_only``: only what the adaptive iteration reads,
        :class:`_Drive`, the same numbers)."""
        body, knee = self.body, self.knee
        force = np.atleast_2d(np.asarray(actuator_force_N, float))
        if force.shape[1:] != knee.shape:
            raise IsotonicError("a force profile needs knee angles (M,), forces (M,) or (P, M) and device torques per newton (M, 3)")
        P, M = force.shape
        geo, hip_all, knee_all, ankle_all, per_N_all, gravity, fixed = self._tiled(P)
        demand, pressed = body.demand(hip_all, knee_all, ankle_all, per_N_all * force.reshape(-1)[:, None], gravity_Nm=gravity)
        # fs of 1 mHz: da/dt between angles vanishes, so the excitation equals the activation.
        if drive_only:
            return _Drive(*body._quasi_static_drive(fixed, demand, 1e-3))
        T = P * M
        if ("full", P) not in self._tiles:
            full = dataclasses.replace(geo, moment_arms_m=np.tile(self.geo.moment_arms_m, (P, 1, 1)))
            self._tiles[("full", P)] = dataclasses.replace(fixed, geo=full)
        forces, activation, feasible, moments, residual = body._recruit_fixed(self._tiles[("full", P)], demand)
        return body._response(forces, activation, feasible, moments, residual, demand, pressed, np.ones((T, 6)), 1e-3, geo.clipped_samples)


@dataclass(frozen=True)
class _Drive:
    """The fields of a quasi-static BodyResponse that the adaptive iteration reads (T,) each."""

    rf_force_N: np.ndarray
    feasible: np.ndarray
    target_excitation: np.ndarray
    crosstalk_excitation: np.ndarray


def constant_torque_force_N(set_plan: Mapping[str, Any]) -> np.ndarray:
    """The benchmark's cylinder force for a planned set (the planner's derivation, paper 4.2): the
    planned knee torque at the initial angle held over the range with the plan's own lever,
    ``F = -tau_0 / r_knee`` (``knee_moment_arm_m`` > 0; a push extends the knee)."""
    tau0 = float(np.asarray(set_plan["knee_torque_Nm"], float)[0])
    return -tau0 / np.asarray(set_plan["knee_moment_arm_m"], float)


def _rmsd(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean((x - np.mean(x)) ** 2)))


def _rmsd_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_rmsd` and ``np.mean`` of every row (last axis) of ``x`` (..., M) at once, bit for bit:
    numpy sums each row along the last axis as it sums that row alone, when the rows' samples are
    adjacent in memory (C order, or a reversed view of it; tests/analysis/test_robustness.py)."""
    if x.ndim and abs(x.strides[-1]) != x.itemsize:
        x = np.ascontiguousarray(x)
    mean = np.mean(x, axis=-1)
    return np.sqrt(np.mean((x - mean[..., None]) ** 2, axis=-1)), mean


def noise_free_envelope(subject, target_excitation, crosstalk_excitation) -> np.ndarray:
    """The envelope the session's electrode model (:func:`subjects.emg.synthesize_emg`) gives
    without noise, up to its gain: ``sqrt(e(u_t)^2 + (x e(u_x))^2)``, the RMS of the target's carrier
    and the vasti's crosstalk carrier (independent, unit variance) scaled by the subject's amplitude
    curve ``e`` (:func:`subjects.emg.amplitude_of_activation`) and crosstalk fraction ``x``; a
    rectified-and-smoothed envelope is proportional to that RMS. Shapes (...,) -> (...,)."""
    from subjects.emg import amplitude_of_activation

    e = subject.emg
    own = amplitude_of_activation(target_excitation, e.nonlinearity)
    xt = e.crosstalk_fraction * amplitude_of_activation(crosstalk_excitation, e.nonlinearity)
    return np.sqrt(own**2 + xt**2)


def _adapt_settings(recorded: Mapping[str, Any], emg_model: str):
    """The update law's settings: the session's recorded ones (an adaptive session), else the
    law's defaults; with ``emg_model``."""
    from subjects.adaptive_law import AdaptSettings

    known = {f.name for f in dataclasses.fields(AdaptSettings)}
    kw = {k: v for k, v in (recorded or {}).items() if k in known and k != "emg_model"}
    return AdaptSettings(**kw, emg_model=emg_model)


class _AdaptiveSets:
    """What the adaptive iteration needs of a subject's planned sets, on the robustness grid
    (ascending knee): the desired force, the planner's sensitivity, the limits (plan and subject
    clamp) and the nominal Hill factor."""

    def __init__(self, inp: "RobustnessInput", nominal, planner_support, sets, plan_F: np.ndarray) -> None:
        from subjects.adaptive_law import hill_force_factor, nominal_sensitivity, plan_force_limits_N, subject_force_limits_N
        from subjects.moment_arms import moment_arms

        grid, per_N = inp.device_knee_deg, inp.device_torque_per_N
        hip, ankle = inp.seated_hip_flexion_deg, inp.ankle_dorsiflexion_deg
        muscle = str(inp.plan.get("muscle", "rectus_femoris"))
        self.grid = grid
        self.desired = np.stack([np.interp(grid, *_ascending(s["knee_deg"], s["desired_force_N"])) for s in sets])
        self.sensitivity = np.stack([nominal_sensitivity(nominal, planner_support, hip, grid, ankle, per_N, F, muscle=muscle) for F in plan_F])
        limits = inp.plan.get("limits") or {}
        lo, hi = plan_force_limits_N([s["actuator_force_N"] for s in (*inp.plan.get("sets", []), *inp.plan.get("benchmark", []))],
                                     float(limits.get("max_pull_N", np.inf)), float(limits.get("max_push_N", np.inf)))
        self.limits = []
        for F in plan_F:
            s_lo, s_hi = subject_force_limits_N(nominal, planner_support, hip, grid, ankle, per_N, F)
            self.limits.append((np.maximum(lo, s_lo), np.minimum(hi, s_hi)))
        arm = moment_arms(nominal, np.full(grid.shape, hip), grid, np.full(grid.shape, ankle), check=False)[:, 1, nominal.muscle_index("rectus_femoris")]
        self.hill = hill_force_factor(grid, np.zeros(grid.size), arm)  # quasi-static: no velocity
        self.start = np.stack([np.clip(F, *lim) for F, lim in zip(plan_F, self.limits)])

    def subset(self, keep: Sequence[int]) -> "_AdaptiveSets":
        """The same for the sets ``keep`` only."""
        out = object.__new__(_AdaptiveSets)
        out.grid, out.hill = self.grid, self.hill
        out.desired, out.sensitivity, out.start = self.desired[keep], self.sensitivity[keep], self.start[keep]
        out.limits = [self.limits[i] for i in keep]
        return out


def _ascending(knee, values) -> tuple[np.ndarray, np.ndarray]:
    knee = np.asarray(knee, float)
    order = np.argsort(knee)
    return knee[order], np.asarray(values, float)[order]


def _iterate_adaptive_rules(items: Sequence[tuple], subject, recorded_settings, sweep: np.ndarray) -> list[dict]:
    """The adaptive variants (:data:`ADAPT_VARIANTS`) for several seat rules of one body (``items``:
    ``(qs, sets, first_response)`` each): ``ADAPT_REPS`` repetitions of the update law against the
    quasi-static response, every variant and set of a rule solved in one batch per repetition, the
    rules side by side with one update of the law for all their rows (the law is row by row: each
    row gets what its rule alone gives). A rule whose profiles all stay in the dead band stops on
    its own. Returns, per rule and variant, the true RF force of each repetition (``(R, P, M)``,
    ascending knee) and whether every repetition was feasible (``(P,)``)."""
    from subjects.adaptive_law import update_profiles

    V = len(ADAPT_VARIANTS)
    settings = [_adapt_settings(recorded_settings, model) for _, model, _ in ADAPT_VARIANTS]
    # The variants' settings differ only in the EMG model, which the caller applies to the EMG (the
    # law itself does not read it): one batched update for every variant and set.
    law = settings[0]
    assert all(dataclasses.replace(s, emg_model=law.emg_model) == law for s in settings)
    states = []
    for qs, sets, first in items:
        P, M = sets.start.shape
        st = {
            "qs": qs, "sets": sets, "P": P, "M": M, "resp": first, "rf_reps": [], "feasible": np.ones(V * P, bool), "done": False,
            "F": np.tile(sets.start, (V, 1)),  # (V*P, M): variant after variant
            "desired": np.tile(sets.desired, (V, 1)), "sensitivity": np.tile(sets.sensitivity, (V, 1)),
            "lo": np.tile(np.stack([np.broadcast_to(np.asarray(lim[0], float), (M,)) for lim in sets.limits]), (V, 1)),
            "hi": np.tile(np.stack([np.broadcast_to(np.asarray(lim[1], float), (M,)) for lim in sets.limits]), (V, 1)),
            "with_crosstalk": np.repeat([crosstalk for _, _, crosstalk in ADAPT_VARIANTS], P)[:, None],
            "hill_rows": np.repeat([model == "hill" for _, model, _ in ADAPT_VARIANTS], P),
        }
        states.append(st)
    grid = items[0][1].grid if items else None
    stacked: dict = {}  # the law's fixed inputs of the rules still iterating, stacked once per such set
    for k in range(ADAPT_REPS):
        active = [st for st in states if not st["done"]]
        if not active:
            break
        emgs = []
        for st in active:
            VP, M = V * st["P"], st["M"]
            resp = st["resp"]
            if resp is None:
                resp = st["qs"](st["F"][:, sweep], drive_only=True)
            rf = resp.rf_force_N.reshape(VP, M)[:, ::-1]
            st["feasible"] &= resp.feasible.reshape(VP, M).all(axis=1)
            st["rf_reps"].append(rf)
            st["rf"] = rf
            if k == ADAPT_REPS - 1:
                st["done"] = True
                continue
            target = resp.target_excitation.reshape(VP, M)[:, ::-1]
            xt = resp.crosstalk_excitation.reshape(VP, M)[:, ::-1]
            # Element-wise, so the batch gives each row what the row alone gives (the RF-only
            # variant's EMG has no crosstalk).
            emg = noise_free_envelope(subject, target, np.where(st["with_crosstalk"], xt, 0.0))
            emg[st["hill_rows"]] = emg[st["hill_rows"]] * st["sets"].hill
            emgs.append(emg)
        if k == ADAPT_REPS - 1:
            break
        key = tuple(id(st) for st in active)
        if key not in stacked:
            stacked[key] = {name: np.concatenate([st[name] for st in active]) for name in ("desired", "sensitivity", "lo", "hi")}
        fixed = stacked[key]
        before = [st["F"] for st in active]
        F_all = update_profiles(np.concatenate(before), np.concatenate(emgs), fixed["desired"], fixed["sensitivity"], grid,
                                force_limits_low_N=fixed["lo"], force_limits_high_N=fixed["hi"], settings=law)
        row = 0
        for st, old in zip(active, before):
            F = F_all[row:row + old.shape[0]]
            row += old.shape[0]
            if np.array_equal(F, old):
                # Every profile is within the dead band: the response and the update repeat exactly.
                st["rf_reps"].extend([st["rf"]] * (ADAPT_REPS - 1 - k))
                st["done"] = True
                continue
            st["F"], st["resp"] = F, None
    out = []
    for st in states:
        P = st["P"]
        rf_all = np.stack(st["rf_reps"])  # (R, V*P, M)
        feasible = st["feasible"]
        out.append({name: (rf_all[:, v * P:(v + 1) * P], feasible[v * P:(v + 1) * P]) for v, (name, _, _) in enumerate(ADAPT_VARIANTS)})
    return out


def _planned_sets(plan: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    sets = [s for s in plan.get("sets", []) if s.get("method", "proposed") == "proposed"]
    return sorted(sets, key=lambda s: float(s["f5d_N"]))


def _nominal_model(d: Mapping[str, Any]):
    """The shipped model variant whose ``to_dict`` is ``d`` (the first when ``d`` is empty), or None."""
    variants = _shipped_models()
    if not d:
        return variants[0][0] if variants else None
    want = json.loads(json.dumps(d, default=float))
    for m, as_json in variants:
        if as_json == want:
            return m
    return None


def _shipped_models() -> list:
    """The shipped model's variants that load, ``(LegModel, its to_dict as JSON values)``, in the order
    tried: loaded once per process while the model file is unchanged (every subject asks)."""
    from subjects.model import default_model_path, load_model
    from subjects.tomlfile import built_while_unchanged

    def build() -> list:
        out = []
        for variant in ("corrected", "printed"):
            try:
                m = load_model(variant=variant)
            except IsotonicError:
                continue
            out.append((m, json.loads(json.dumps(m.to_dict(), default=float))))
        return out

    return built_while_unchanged("model variants", default_model_path(), build)


def subject_robustness(inp: RobustnessInput, bodies: Sequence[str] = _BODIES, supports: Sequence[str] = _SUPPORTS) -> list[dict]:
    """Per body, support rule and planned f5d: the subject's true RF force along the range under the
    plan and under constant torque, their RMSDs and the reduction (one dict each, ``knee_deg``
    ascending)."""
    from subjects.bodies import make_body
    from subjects.cohort import make_subject
    from subjects.leg import SeatSupport

    nominal = _nominal_model(inp.nominal_model)
    if nominal is None:
        return []  # the subject cannot be rebuilt: a session planned with a user's own model
    subject = make_subject(inp.seed, inp.subject_id, nominal=nominal)
    ps = inp.planner_support
    planner_support = SeatSupport(carries_leg_weight=bool(ps.get("carries_leg_weight", True)),
                                  device_hip_support=float(ps.get("device_hip_support", 0.0)))
    sets = _planned_sets(inp.plan)
    grid = inp.device_knee_deg
    if not sets:
        return []
    profiles = []
    for s in sets:
        knee = np.asarray(s["knee_deg"], float)
        order = np.argsort(knee)
        plan_F = np.interp(grid, knee[order], np.asarray(s["actuator_force_N"], float)[order])
        ct_F = np.interp(grid, knee[order], constant_torque_force_N(s)[order])
        profiles.append((float(s["f5d_N"]), plan_F, ct_F))
    out = []
    # Extension runs from flexed to extended: the sweep in that order (descending knee angle).
    sweep = np.argsort(-grid)
    knee_sweep, per_N = grid[sweep], inp.device_torque_per_N[sweep]
    # The adaptive mode adapts the RF's profile from the RF's EMG: only for plans that target it,
    # and at the benchmark levels (200 and 550 N, where the issue states its targets and constant
    # torque is there to compare with): each repetition is a 40-muscle solve, and ten of them for
    # every set would multiply the analysis's time.
    adapt_idx = [i for i, p in enumerate(profiles) if any(abs(p[0] - b) < 1e-6 for b in BENCHMARK_F5D_N)]
    adaptive = _AdaptiveSets(inp, nominal, planner_support, [sets[i] for i in adapt_idx], np.stack([profiles[i][1] for i in adapt_idx])) \
        if str(inp.plan.get("muscle", "rectus_femoris")) == "rectus_femoris" and adapt_idx else None
    from analysis.adaptive import LAST_REPS

    for body_name in bodies:
        first_qs, first_body, seated = None, None, []
        for rule in supports:
            if first_body is None:
                body = first_body = make_body(subject, body_name, support=rule, planner_support=planner_support, fatigue=False)
            else:
                body = first_body.with_support(rule)
            qs = _QuasiStatic(body, knee_sweep, per_N, inp.seated_hip_flexion_deg, inp.ankle_dorsiflexion_deg, first_qs)
            first_qs = first_qs or qs
            # Every profile of this body and rule in one batched solve (2 per f5d: plan, constant
            # torque; and the adaptive variants' first repetition).
            P = len(profiles)
            F = np.stack([q[sweep] for p in profiles for q in (p[1], p[2])])
            if adaptive is not None:
                F = np.concatenate([F, np.tile(adaptive.start, (len(ADAPT_VARIANTS), 1))[:, sweep]])
            resp = qs(F)
            rf = resp.rf_force_N.reshape(F.shape)[:, ::-1]  # back to ascending knee
            feas = resp.feasible.reshape(F.shape).all(axis=1)
            # How the body's RF capacity changes along the range (its force-length at the seated hip):
            # what a law that takes the EMG for the force cannot see.
            cap = qs.geo.max_active_force_N[:, body.index(body._rf)]  # sweep order: flexed -> extended
            capacity_ratio = float(cap[-1] / cap[0]) if cap[0] > 0 else None
            kept, first = [], None
            if adaptive is not None:
                # Where the body cannot meet the plan's demand the forces are only the closest
                # achievable: learning from them means nothing, and such solves are the slow ones.
                A = len(adapt_idx)
                kept = [a for a in range(A) if feas[2 * P + a]]
                if kept:
                    rows_of = [v * A + a for v in range(len(ADAPT_VARIANTS)) for a in kept]
                    first = _take_profiles(resp, [2 * P + r for r in rows_of], grid.size)
            seated.append((rule, qs, rf, feas, capacity_ratio, kept, first))
        # The adaptive iteration of every rule of this body, repetition by repetition side by side.
        iterated = [s for s in seated if s[5]]
        results = _iterate_adaptive_rules([(s[1], adaptive.subset(s[5]), s[6]) for s in iterated], subject, inp.adapt_settings,
                                          sweep) if iterated else []
        variants_of = {s[0]: v for s, v in zip(iterated, results)}
        for rule, qs, rf, feas, capacity_ratio, kept, _ in seated:
            variants = variants_of.get(rule, {})
            rmsd_rf, mean_rf = _rmsd_rows(rf)
            by_rep_of = {name: _rmsd_rows(rf_reps)[0] for name, (rf_reps, _) in variants.items()}
            for i, (f5d, _, _) in enumerate(profiles):
                plan_rf, ct_rf = rf[2 * i], rf[2 * i + 1]
                r_plan, r_ct = float(rmsd_rf[2 * i]), float(rmsd_rf[2 * i + 1])
                reducible = r_ct > _FLAT_N + _FLAT_FRACTION * abs(mean_rf[2 * i + 1])
                row = {
                    "subject": inp.subject, "body": body_name, "support": rule, "f5d_N": f5d, "knee_deg": grid,
                    "plan_rf_N": plan_rf, "constant_rf_N": ct_rf, "rmsd_plan_N": r_plan, "rmsd_constant_N": r_ct,
                    "reduction": (1.0 - r_plan / r_ct) if reducible else None, "feasible": bool(feas[2 * i] and feas[2 * i + 1]),
                    "rf_capacity_ratio": capacity_ratio,
                }
                if adaptive is not None:
                    row["nominal_hill_fl_ratio"] = float(adaptive.hill[0] / adaptive.hill[-1])  # ascending grid: extended / flexed
                if i in adapt_idx and adapt_idx.index(i) not in kept:
                    row["adaptive_skipped"] = "the body cannot meet the plan's demand (infeasible): not iterated"
                for name, (rf_reps, ok) in variants.items():
                    if i not in adapt_idx or adapt_idx.index(i) not in kept:
                        continue
                    a = kept.index(adapt_idx.index(i))
                    by_rep = by_rep_of[name][:, a].tolist()
                    last = float(np.mean(by_rep[-LAST_REPS:]))
                    row.update({f"{name}_rf_N": rf_reps[-1, a], f"rmsd_{name}_by_rep_N": by_rep, f"rmsd_{name}_N": last,
                                f"{name}_reduction": (1.0 - last / r_ct) if reducible else None, f"{name}_feasible": bool(ok[a])})
                out.append(row)
    return out


def _mean_or_none(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def _take_profiles(resp, profiles: Sequence[int], M: int):
    """The samples of the given profiles (each M rows, in that order) of a batched BodyResponse."""
    idx = (np.asarray(profiles, int)[:, None] * M + np.arange(M)).ravel()
    changes = {f.name: getattr(resp, f.name)[idx] for f in dataclasses.fields(resp)
               if isinstance(getattr(resp, f.name), np.ndarray) and getattr(resp, f.name).ndim >= 1}
    return dataclasses.replace(resp, **changes)


def cohort_robustness(inputs: Iterable[RobustnessInput | None], bodies: Sequence[str] = _BODIES,
                      supports: Sequence[str] = _SUPPORTS) -> tuple[list[dict], list[dict]]:
    """The ``robustness`` list of ``isotonic analyze --json`` and the per-subject curves behind it.

    Returns
    -------
    summary : list of dict
        One per body, support rule and f5d (ascending): ``body``, ``support``, ``f5d_N``,
        ``true_rf_reduction`` (cohort mean of 1 - RMSD_plan / RMSD_constant), ``true_rf_mean_N``
        (cohort mean of the true RF force under the plan), ``n_subjects``, ``n_reduction`` (subjects with a
        reduction: one whose constant-torque RF force is flat has none), ``n_infeasible``
        (subjects whose muscles could not meet the demand somewhere along either profile);
        ``rmsd_plan_N``, ``rmsd_constant_N`` (cohort means of the RMSDs, N); ``rf_capacity_ratio``
        (cohort mean of the body's RF maximal active force at the most extended angle over that at
        the most flexed, seated: its force-length along the range) and ``nominal_hill_fl_ratio``
        (the same ratio of the ``hill`` EMG model's nominal force-length); and per adaptive
        variant V of :data:`ADAPT_VARIANTS` (plans that target the RF, benchmark levels): ``n_V``
        (subjects evaluated: a subject whose body cannot meet the plan's demand is not iterated,
        ``n_adaptive_skipped_infeasible``), ``rmsd_V_N`` (their mean RMSD over the last five
        repetitions), ``V_to_constant_torque`` and ``V_to_plan`` (that over the same subjects' mean
        RMSD under constant torque / the plan), ``V_true_rf_reduction``
        (cohort mean of 1 - RMSD_V / RMSD_constant), ``V_true_rf_mean_N`` (cohort mean of the true
        RF force after the last repetition: flatness is about a curve's own mean, this is its
        level), ``rmsd_V_by_rep_N`` (the cohort's learning
        curve, one value per repetition) and ``n_V_infeasible``.
    curves : list of dict
        :func:`subject_robustness` rows of every subject (for the report's figure).
    """
    rows: list[dict] = []
    for inp in inputs:
        if inp is None:
            continue
        if inp.rows is not None and tuple(bodies) == _BODIES and tuple(supports) == _SUPPORTS:
            rows.extend(inp.rows)
        else:
            rows.extend(subject_robustness(inp, bodies, supports))
    summary = []
    keys = sorted({(r["body"], r["support"], r["f5d_N"]) for r in rows},
                  key=lambda k: (list(bodies).index(k[0]), list(supports).index(k[1]), k[2]))
    for b, s, f in keys:
        sel = [r for r in rows if (r["body"], r["support"], r["f5d_N"]) == (b, s, f)]
        red = [r["reduction"] for r in sel if r["reduction"] is not None]
        entry = {
            "body": b, "support": s, "f5d_N": f,
            "true_rf_reduction": float(np.mean(red)) if red else None,
            "true_rf_mean_N": float(np.mean([np.mean(r["plan_rf_N"]) for r in sel])),
            "n_subjects": len(sel), "n_reduction": len(red), "n_infeasible": sum(not r["feasible"] for r in sel),
            "rmsd_plan_N": float(np.mean([r["rmsd_plan_N"] for r in sel])),
            "rmsd_constant_N": float(np.mean([r["rmsd_constant_N"] for r in sel])),
            "rf_capacity_ratio": _mean_or_none([r.get("rf_capacity_ratio") for r in sel]),
            "nominal_hill_fl_ratio": _mean_or_none([r.get("nominal_hill_fl_ratio") for r in sel]),
        }
        skipped = sum("adaptive_skipped" in r for r in sel)
        if skipped:
            entry["n_adaptive_skipped_infeasible"] = skipped
        for name, _, _ in ADAPT_VARIANTS:
            # The ratios are over the subjects the variant was evaluated on (not those skipped).
            ev = [r for r in sel if f"rmsd_{name}_N" in r]
            if not ev:
                continue
            m = float(np.mean([r[f"rmsd_{name}_N"] for r in ev]))
            rmsd_ct = float(np.mean([r["rmsd_constant_N"] for r in ev]))
            rmsd_plan = float(np.mean([r["rmsd_plan_N"] for r in ev]))
            red_a = [r[f"{name}_reduction"] for r in ev if r[f"{name}_reduction"] is not None]
            entry.update({
                f"rmsd_{name}_N": m,
                f"{name}_to_constant_torque": m / rmsd_ct if rmsd_ct > 0 else None,
                f"{name}_to_plan": m / rmsd_plan if rmsd_plan > 0 else None,
                f"n_{name}": len(ev),
                f"{name}_true_rf_reduction": float(np.mean(red_a)) if red_a else None,
                f"{name}_true_rf_mean_N": float(np.mean([np.mean(r[f"{name}_rf_N"]) for r in ev])),
                f"rmsd_{name}_by_rep_N": [float(v) for v in np.mean([r[f"rmsd_{name}_by_rep_N"] for r in ev], axis=0)],
                f"n_{name}_infeasible": sum(not r[f"{name}_feasible"] for r in ev),
            })
        summary.append(entry)
    return summary, rows
