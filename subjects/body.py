"""A simulated subject's own body: the muscles that respond to the device, chosen by name.

Two bodies share one interface (:class:`Body`), made by name by :func:`subjects.bodies.make_body`:

* ``nine-muscle``: the paper's nine-muscle model perturbed for the subject (its own TABLE II segments,
  strengths, moment-arm scale; :mod:`subjects.cohort`), with the static optimisation and null-space
  co-contraction of :func:`subjects.response.true_forces`. With the planner's support rule and no
  fatigue its forces are those of ``true_forces``.
* ``rajagopal2023``: the 40 right-leg muscle-tendon units of Rajagopal et al. (2016) with the changes
  of Lai et al. (2017) and Uhlrich et al. (2022), from the shipped OpenSim table
  (:mod:`subjects.musculotendon_table`), scaled to the subject; Hill-type muscles with a rigid tendon
  (:mod:`subjects.hill`); recruitment by static optimisation over the 40 muscles balancing hip
  flexion, hip adduction, hip rotation, knee and ankle (:mod:`subjects.recruitment`).

Both bodies share the subject's anthropometry (segment lengths and masses, so gravity is the same),
its strength draws per muscle group and its fatigability. The planner never sees either: it plans
with the nominal nine-muscle model.

Sign conventions
----------------
Inputs are the runner's: flexion-positive angles (deg) and the device's joint torques in TABLE III
signs (hip extension, knee flexion, ankle plantarflexion positive), as
:func:`subjects.response.respond_with_fatigue` takes them. Internally and in every moment arm this
module returns, the OpenSim convention holds: a moment arm is positive when the muscle turns the
coordinate the positive way (hip flexion, hip adduction, hip internal rotation, knee flexion, ankle
dorsiflexion). TABLE III's hip and ankle rows therefore change sign; its knee row (positive = knee
flexor) does not.

Support rules (the seat under the thigh; it pushes, it never pulls)
------------------------------------------------------------------
``planner``: the planner's :class:`subjects.leg.SeatSupport` (the geometry TOML's ``[support]``), the
seat's moment clipped to ``[0, applied extension moment]``; ``contact``: the seat carries whatever
extension moment the leg's weight and the device press into it, so the muscles' net hip-flexion
moment may not exceed that moment (an inequality row of the optimisation); ``none``: eq. (3)
literally, the thigh free and the hip muscles holding everything.

Fatigue (``fatigue=True``)
--------------------------
Per joint and direction (``subjects/data/bodies.toml`` ``[fatigue]``): six three-compartment models
(hip flexion/extension, knee flexion/extension, ankle dorsi/plantarflexion) driven by the joint's
relative load, each muscle's capacity that of its group's compartment; graded recovery at low loads.

Neural excitation
-----------------
``u = a + tau da/dt`` inverts first-order activation dynamics (tau from ``bodies.toml``): the EMG of
the target muscle and the vasti's crosstalk follow ``u``, the force follows ``a``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numba import njit

from subjects.cohort import Subject
from subjects.errors import IsotonicError
from subjects.fatigue import DEFAULT_DT_S, FatigueParameters, FatigueState, capacity_at_samples, rest as fatigue_rest, simulate
from subjects.leg import SeatSupport, gravity_torques
from subjects.recruitment import solve_recruitment
from subjects.fields import Quantity, Schema, check_document
from subjects.tomlfile import read_toml

BODY_NAMES = ("rajagopal2023", "nine-muscle")
DEFAULT_BODY = "rajagopal2023"
SUPPORT_RULES = ("planner", "contact", "none")
#: Rows of the moment-arm matrices this module returns (OpenSim coordinates of the right leg).
COORDINATES = ("hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle")
#: The six fatigue compartments: (name, OpenSim row, direction sign).
COMPARTMENTS = (
    ("hip_flexion", 0, 1.0),
    ("hip_extension", 0, -1.0),
    ("knee_flexion", 3, 1.0),
    ("knee_extension", 3, -1.0),
    ("ankle_dorsiflexion", 4, 1.0),
    ("ankle_plantarflexion", 4, -1.0),
)
_COMPARTMENT_NAMES = tuple(c[0] for c in COMPARTMENTS)
# Row order handed to the solver: hip flexion last, so the contact rule can make it an inequality.
_SOLVER_ROWS = (1, 2, 3, 4, 0)
_MIN_CAPACITY = 1e-3


# ----------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class BodiesConfig:
    """``subjects/data/bodies.toml``."""

    activation_time_constant_s: float
    deactivation_time_constant_s: float
    low_load_threshold: float
    compartment_of_group: Mapping[str, str]
    reference_posture_deg: tuple[float, float, float]
    unchecked_joints: tuple[str, ...]
    bodies: Mapping[str, Mapping[str, Any]]


def default_bodies_path() -> Path:
    return Path(str(resources.files("subjects") / "data" / "bodies.toml"))


# Every number of bodies.toml, declared once (issue 14), checked before the bodies are built.
# Activation 5-25 ms and deactivation 30-100 ms cover the literature (Zajac 1989, Thelen 2003);
# 0.5 s refuses a typo in units. The OpenSim grid lies within the joints' anatomical ranges.
BODIES_FIELDS: Schema = {
    "activation_dynamics": {
        "activation_time_constant_s": Quantity("s", 0.0, 0.5, low_open=True),
        "deactivation_time_constant_s": Quantity("s", 0.0, 0.5, low_open=True),
    },
    "fatigue": {"low_load_threshold": Quantity("", 0.0, 1.0, low_open=True, high_open=True)},
    "fatigue.reference_posture_deg": {
        "hip": Quantity("deg", -60.0, 150.0),
        "knee": Quantity("deg", -20.0, 160.0),
        "ankle": Quantity("deg", -90.0, 90.0),
    },
    "rajagopal2023": {
        "grid_hip_flexion_deg": Quantity("deg", -60.0, 150.0, count=2),
        "grid_knee_flexion_deg": Quantity("deg", -20.0, 160.0, count=2),
        "grid_ankle_dorsiflexion_deg": Quantity("deg", -90.0, 90.0, count=2),
    },
}


@lru_cache(maxsize=4)
def load_bodies_config(path: str | None = None) -> BodiesConfig:
    """Load ``bodies.toml`` (``None``: the shipped one)."""
    file_path = default_bodies_path() if path is None else Path(path)
    return bodies_config_from_dict(read_toml(file_path, "bodies"), f"bodies file {file_path}")


def bodies_config_from_dict(doc: Mapping[str, Any], where: str = "bodies") -> BodiesConfig:
    """Build a :class:`BodiesConfig` from a parsed ``bodies.toml`` (see :func:`load_bodies_config`)."""
    check_document(doc, BODIES_FIELDS, where)
    file_path = where.removeprefix("bodies file ")
    try:
        ad, fat = doc["activation_dynamics"], doc["fatigue"]
        ref = fat["reference_posture_deg"]
        cfg = BodiesConfig(
            activation_time_constant_s=float(ad["activation_time_constant_s"]),
            deactivation_time_constant_s=float(ad["deactivation_time_constant_s"]),
            low_load_threshold=float(fat["low_load_threshold"]),
            compartment_of_group=dict(fat["compartment_of_group"]),
            reference_posture_deg=(float(ref["hip"]), float(ref["knee"]), float(ref["ankle"])),
            unchecked_joints=tuple(str(j) for j in fat["unchecked_joints"]),
            bodies={name: doc[name] for name in BODY_NAMES},
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise IsotonicError(f"bodies file {file_path}: missing or malformed entry ({exc!r})") from None
    if not (cfg.activation_time_constant_s > 0 and cfg.deactivation_time_constant_s > 0 and cfg.low_load_threshold > 0):
        raise IsotonicError(f"bodies file {file_path}: time constants and the low-load threshold must be positive")
    bad = {str(v) for v in cfg.compartment_of_group.values()} - set(_COMPARTMENT_NAMES)
    if bad:
        raise IsotonicError(f"bodies file {file_path}: unknown fatigue compartments {sorted(bad)}; use {', '.join(_COMPARTMENT_NAMES)}")
    return cfg


# ----------------------------------------------------------------------------------------------
# Small array functions


def excitation_from_activation(activation, fs_hz: float, tau_activation_s: float, tau_deactivation_s: float) -> np.ndarray:
    """Neural excitation ``u = a + tau da/dt`` of first-order activation dynamics, clipped to [0, 1].

    Parameters
    ----------
    activation : array_like, shape (T,) or (T, m)
        Activation history at ``fs_hz`` (0..1).
    fs_hz : float
    tau_activation_s, tau_deactivation_s : float
        Time constant while activation rises and while it falls (s).

    Returns
    -------
    ndarray, same shape: the excitation that, through ``da/dt = (u - a) / tau``, gives ``activation``.
    """
    a = np.asarray(activation, float)
    if a.shape[0] < 2:
        return np.clip(a.copy(), 0.0, 1.0)
    da = np.gradient(a, 1.0 / fs_hz, axis=0)
    tau = np.where(da > 0.0, tau_activation_s, tau_deactivation_s)
    return np.clip(a + tau * da, 0.0, 1.0)


def _excitation_of_column(activation: np.ndarray, fs_hz: float, tau_activation_s: float, tau_deactivation_s: float) -> np.ndarray:
    """:func:`excitation_from_activation` of one history (T,), the same numbers: ``np.gradient``'s
    central differences inside and one-sided at the ends, written out (its per-call set-up costs
    more than the arithmetic at a few hundred samples)."""
    a = activation
    if a.shape[0] < 2:
        return np.clip(a.copy(), 0.0, 1.0)
    dx = 1.0 / fs_hz
    da = np.empty_like(a)
    da[1:-1] = (a[2:] - a[:-2]) / (2.0 * dx)
    da[0] = (a[1] - a[0]) / dx
    da[-1] = (a[-1] - a[-2]) / dx
    tau = np.where(da > 0.0, tau_activation_s, tau_deactivation_s)
    return np.clip(a + tau * da, 0.0, 1.0)


def activation_from_excitation(excitation, fs_hz: float, tau_activation_s: float, tau_deactivation_s: float, a0: float = 0.0) -> np.ndarray:
    """Integrate ``da/dt = (u - a) / tau(u > a)`` (exact exponential step per sample), shape (T,)."""
    u = np.asarray(excitation, float)
    out = np.empty_like(u)
    a = float(a0)
    dt = 1.0 / fs_hz
    for k in range(u.shape[0]):  # test and reference use only; bodies never integrate forward
        tau = tau_activation_s if u[k] > a else tau_deactivation_s
        a = u[k] + (a - u[k]) * math.exp(-dt / tau)
        out[k] = a
    return out


def joint_relative_load(moments_Nm: np.ndarray, moment_arms_m: np.ndarray, max_active_force_N: np.ndarray) -> np.ndarray:
    """Relative load of each fatigue compartment, shape (T, 6), 0..1.

    Parameters
    ----------
    moments_Nm : ndarray, shape (T, 5)
        The muscles' net moments (OpenSim rows :data:`COORDINATES`).
    moment_arms_m : ndarray, shape (T, 5, n)
    max_active_force_N : ndarray, shape (T, n) or (n,)
        Fresh maximal active force per muscle at the posture.

    The maximal moment in a direction is what every muscle turning the joint that way gives at full
    activation (antagonists silent): ``sum_i max(0, s r_i) F_i``.
    """
    A = np.ascontiguousarray(moment_arms_m, dtype=float)
    F = np.ascontiguousarray(np.broadcast_to(np.asarray(max_active_force_N, float), (A.shape[0], A.shape[2])))
    out = np.empty((A.shape[0], len(COMPARTMENTS)))
    _relative_load(np.ascontiguousarray(moments_Nm, dtype=float), A, F, _COMPARTMENT_ROWS, _COMPARTMENT_SIGNS, out)
    return out


_COMPARTMENT_ROWS = np.array([c[1] for c in COMPARTMENTS], np.int64)
_COMPARTMENT_SIGNS = np.array([c[2] for c in COMPARTMENTS])


@njit(cache=True)
def _relative_load(moments, A, F, rows, signs, out):
    T, _, n = A.shape
    for t in range(T):
        for c in range(rows.shape[0]):
            j = rows[c]
            s = signs[c]
            cap = 0.0
            for i in range(n):
                r = s * A[t, j, i]
                if r > 0.0:
                    cap += r * F[t, i]
            m = s * moments[t, j]
            out[t, c] = min(max(m, 0.0) / cap, 1.0) if cap > 0.0 else 0.0


@njit(cache=True)
def _assemble(A, F_act, F_pas, rows, M, passive_moments):
    """M[t, r, i] = A[t, rows[r], i] F_act[t, i]; passive_moments[t, j] = sum_i A[t, j, i] F_pas[t, i]."""
    T, k, n = A.shape
    for t in range(T):
        for r in range(rows.shape[0]):
            j = rows[r]
            for i in range(n):
                M[t, r, i] = A[t, j, i] * F_act[t, i]
        for j in range(k):
            s = 0.0
            for i in range(n):
                s += A[t, j, i] * F_pas[t, i]
            passive_moments[t, j] = s


@njit(cache=True, error_model="numpy")
def _room(f_avail, forces, pattern, out):
    """``np.where(pattern > 0, (f_avail - forces) / pattern, np.inf).min(axis=1)``, sample by sample
    (a NaN gives NaN, as numpy's minimum)."""
    T, n = forces.shape
    for t in range(T):
        m = np.inf
        for i in range(n):
            if pattern[t, i] > 0:
                v = (f_avail[t, i] - forces[t, i]) / pattern[t, i]
                if np.isnan(v):
                    m = v
                    break
                if v < m:
                    m = v
        out[t] = m


@njit(cache=True, error_model="numpy")
def _add_pattern(forces, level, pattern, f_avail, new_forces, activation):
    """``new_forces = forces + level[:, None] * pattern``; ``activation = new_forces / f_avail``."""
    T, n = forces.shape
    for t in range(T):
        for i in range(n):
            f = forces[t, i] + level[t] * pattern[t, i]
            new_forces[t, i] = f
            activation[t, i] = f / f_avail[t, i]


@njit(cache=True)
def _opensim_rows_of_terms(values, joints, muscles, scale, scaled, A):
    """TABLE III moment arms in OpenSim rows (T, 5, n) from the terms of
    :func:`subjects.moment_arms.moment_arm_terms` ((m, T), unscaled), in one pass: the numbers of
    :func:`subjects.moment_arms.moment_arms` (each element, the zeros too, times ``scale`` where
    ``scaled``) put in OpenSim rows: hip flexion ``-A3[:, 0]`` (TABLE III: + hip extensor; -0.0
    where zero), adduction and rotation 0, knee ``A3[:, 1]`` (+ knee flexor in both), ankle
    dorsiflexion ``-A3[:, 2]`` (TABLE III: + plantarflexor)."""
    T, _, n = A.shape
    zero = 0.0 * scale if scaled else 0.0
    for t in range(T):
        for i in range(n):
            A[t, 0, i] = -zero
            A[t, 1, i] = 0.0
            A[t, 2, i] = 0.0
            A[t, 3, i] = zero
            A[t, 4, i] = -zero
        for q in range(values.shape[0]):
            v = values[q, t] * scale if scaled else values[q, t]
            j = joints[q]
            if j == 0:
                A[t, 0, muscles[q]] = -v
            elif j == 1:
                A[t, 3, muscles[q]] = v
            else:
                A[t, 4, muscles[q]] = -v


def _block_mean(values: np.ndarray, fs_hz: float, dt_s: float) -> np.ndarray:
    per = max(1, int(round(fs_hz * dt_s)))
    n = values.shape[0]
    k = -(-n // per)
    pad = k * per - n
    if pad:
        values = np.concatenate([values, np.repeat(values[-1:], pad, axis=0)])
    return values.reshape(k, per, -1).mean(axis=1)


# ----------------------------------------------------------------------------------------------
# Response and state


@dataclass(frozen=True)
class BodyState:
    """Fatigue state of the six joint compartments (:data:`COMPARTMENTS`)."""

    fatigue: FatigueState

    @property
    def capacity(self) -> np.ndarray:
        """Residual capacity per compartment, shape (6,)."""
        return self.fatigue.capacity


@dataclass(frozen=True)
class BodyResponse:
    """Ground truth per sample (every array has T rows).

    Attributes
    ----------
    rf_force_N, rf_activation, rf_excitation : ndarray, shape (T,)
        Rectus femoris force (active + passive, N), activation and neural excitation (0..1).
    vasti_force_N, hamstrings_force_N : ndarray, shape (T,)
        Summed forces of the vasti and of the hamstrings (biceps short head included), N.
    seat_hip_moment_Nm : ndarray, shape (T,)
        Extension moment the seat carries (it pushes the thigh up), N m; >= 0: the seat never pulls.
    target_muscle : str
        The muscle under the EMG electrode.
    target_activation, target_excitation : ndarray, shape (T,)
        Its activation and excitation (what drives the EMG).
    crosstalk_activation, crosstalk_excitation : ndarray, shape (T,)
        The vasti's (force-weighted) activation and excitation: the crosstalk source.
    feasible : ndarray of bool, shape (T,)
        False where the demand exceeds what the muscles can give; their forces then come closest.
    residual_Nm : ndarray, shape (T, 3)
        Muscle moments minus demand about hip flexion, knee flexion, ankle dorsiflexion (OpenSim
        signs); for the contact rule the hip entry is the excess over what the seat allows.
    capacity : ndarray, shape (T, 6)
        Fatigue capacity of each compartment (1 without fatigue).
    muscle_torques_Nm : ndarray, shape (T, 3)
        The muscles' net moments about hip, knee, ankle in TABLE III signs (as
        :attr:`subjects.response.Response.muscle_torques_Nm`).
    clipped_samples : int
        Samples whose posture lay outside the body's table and were clipped to it.
    """

    rf_force_N: np.ndarray
    rf_activation: np.ndarray
    rf_excitation: np.ndarray
    vasti_force_N: np.ndarray
    hamstrings_force_N: np.ndarray
    seat_hip_moment_Nm: np.ndarray
    target_muscle: str
    target_activation: np.ndarray
    target_excitation: np.ndarray
    crosstalk_activation: np.ndarray
    crosstalk_excitation: np.ndarray
    feasible: np.ndarray
    residual_Nm: np.ndarray
    capacity: np.ndarray
    muscle_torques_Nm: np.ndarray
    clipped_samples: int = 0
    #: Force of the muscle under the electrode (N), shape (T,).
    target_force_N: np.ndarray | None = None


@dataclass(frozen=True)
class Geometry:
    """What a body's muscles can do at T postures (OpenSim rows :data:`COORDINATES`)."""

    moment_arms_m: np.ndarray  # (T, 5, n)
    max_active_force_N: np.ndarray  # (T, n): fresh force at full activation (f-l, f-v, pennation)
    passive_force_N: np.ndarray  # (T, n)
    clipped_samples: int = 0
    #: Rows of ``moment_arms_m`` (:data:`COORDINATES`) that are zero at every posture because the
    #: body has no moment arms about them (written so), e.g. the nine-muscle model's hip adduction
    #: and rotation: the recruitment leaves them out without looking (solve_recruitment_rows).
    zero_coordinates: tuple[int, ...] = ()


@dataclass(frozen=True)
class _FixedProblem:
    """:meth:`Body._fixed_problem`: a recruitment's demand-free parts at fixed postures and capacity."""

    geo: Geometry
    F_act: np.ndarray  # (T, n): capacity times the fresh maximal active force
    moments: Any  # subjects.recruitment.PreparedMoments, solver row order
    passive_moments: np.ndarray  # (T, 5), COORDINATES order

    def tiled(self, P: int, geo: Geometry) -> "_FixedProblem":
        """The same problem for the T postures repeated P times (``geo``: this one's geometry so
        tiled): every entry is per posture, so the copies are the numbers building it again gives."""
        from subjects.recruitment import PreparedMoments

        tile = lambda a: np.tile(a, (P,) + (1,) * (a.ndim - 1))  # noqa: E731
        return _FixedProblem(geo=geo, F_act=tile(self.F_act), moments=PreparedMoments(tile(self.moments.M), self.moments.zero_rows.copy()),
                             passive_moments=tile(self.passive_moments))


# ----------------------------------------------------------------------------------------------
# The bodies


class Body:
    """The interface the session engine calls; see :func:`subjects.bodies.make_body`.

    Attributes
    ----------
    name : str
    subject : Subject
    muscles : tuple of str
    support : str
    fatigue : bool
    """

    name: str = ""

    def __init__(self, subject: Subject, *, support: str = "planner", planner_support: SeatSupport = SeatSupport(), fatigue: bool = True,
                 target_muscle: str | None = None, config: BodiesConfig | None = None) -> None:
        if support not in SUPPORT_RULES:
            raise IsotonicError(f"unknown support rule {support!r}; use one of {', '.join(SUPPORT_RULES)}")
        self.subject = subject
        self.support = support
        self.planner_support = planner_support
        self.fatigue = bool(fatigue)
        self.config = load_bodies_config() if config is None else config
        own = self.config.bodies[self.name]
        self._vasti = tuple(own["vasti"])
        self._hamstrings = tuple(own["hamstrings"])
        self._rf = str(own["target_muscle"])
        self.target_muscle = self._rf if target_muscle is None else str(target_muscle)
        for m in (self.target_muscle, *self._vasti, *self._hamstrings):
            if m not in self.muscles:
                raise IsotonicError(f"the {self.name} body has no muscle {m!r}; its muscles are {', '.join(self.muscles)}")
        self._fatigue_params = self._compartment_fatigue_parameters()

    def with_support(self, support: str) -> "Body":
        """This body (the same subject, muscles, strengths and settings) on another support rule,
        without building it again (the robustness evaluation seats each body three ways)."""
        if support not in SUPPORT_RULES:
            raise IsotonicError(f"unknown support rule {support!r}; use one of {', '.join(SUPPORT_RULES)}")
        other = copy.copy(self)
        other.support = support
        return other

    # --- to be provided by each body
    muscles: tuple[str, ...] = ()

    def geometry(self, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, *, fs_hz: float | None = None) -> Geometry:
        raise NotImplementedError

    def _groups(self) -> tuple[str, ...]:
        raise NotImplementedError

    # --- shared
    def index(self, muscle: str) -> int:
        try:
            return self.muscles.index(muscle)
        except ValueError:
            raise IsotonicError(f"the {self.name} body has no muscle {muscle!r}") from None

    def _compartment_fatigue_parameters(self) -> FatigueParameters:
        """Rates of each compartment: those the subject's fatigue draws gave its group's muscles."""
        s = self.subject
        nominal_groups = [m.group for m in s.model.muscles]
        group_of_compartment = {v: k for k, v in self.config.compartment_of_group.items()}
        F, R = [], []
        for name in _COMPARTMENT_NAMES:
            i = nominal_groups.index(group_of_compartment[name])
            F.append(s.fatigue.fatigue_rate_per_s[i])
            R.append(s.fatigue.recovery_rate_per_s[i])
        f = s.fatigue
        return FatigueParameters(
            fatigue_rate_per_s=tuple(F), recovery_rate_per_s=tuple(R), rest_recovery_multiplier=f.rest_recovery_multiplier,
            develop_gain_per_s=f.develop_gain_per_s, relax_gain_per_s=f.relax_gain_per_s, rest_threshold=f.rest_threshold,
            low_load_threshold=self.config.low_load_threshold,
        )

    def compartment_of_muscles(self) -> np.ndarray:
        """Index into :data:`COMPARTMENTS` of each muscle's fatigue compartment, shape (n,)."""
        if not hasattr(self, "_compartment_cache"):
            groups = self._groups()
            h, k, a = self.config.reference_posture_deg
            arm_hip = self.geometry([h], [k], [a]).moment_arms_m[0, 0]
            out = []
            for g, r in zip(groups, arm_hip):
                name = self.config.compartment_of_group.get(g)
                if name is None:
                    name = "hip_flexion" if r > 0 else "hip_extension"
                out.append(_COMPARTMENT_NAMES.index(name))
            self._compartment_cache = np.array(out, int)
        return self._compartment_cache

    def fresh_state(self) -> BodyState:
        return BodyState(FatigueState.fresh(len(COMPARTMENTS)))

    def rest(self, state: BodyState, duration_s: float) -> BodyState:
        """The state after a rest of ``duration_s`` seconds (closed form)."""
        if not self.fatigue:
            return state
        return BodyState(fatigue_rest(self._fatigue_params, state.fatigue, duration_s))

    def demand(self, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, device_torques_Nm, *,
               gravity_Nm: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The muscles' moment demand (T, 5) in OpenSim rows and the seat's bound.

        ``gravity_Nm`` (T, 3), optional: :func:`subjects.leg.gravity_torques` of this subject at these
        postures, when already known (the robustness evaluation asks at the same postures again and
        again); the same numbers either way.

        Returns
        -------
        demand : ndarray, shape (T, 5)
            Hip flexion, hip adduction (0), hip rotation (0), knee flexion, ankle dorsiflexion moments
            the muscles must produce (N m). For the contact rule the hip entry is the *largest* hip
            flexion moment the muscles may produce (what the seat's contact allows).
        pressed : ndarray, shape (T,)
            The hip extension moment the leg's weight and the device apply (TABLE III hip of g + device).
        """
        if gravity_Nm is None:
            gravity_Nm = gravity_torques(self.subject.model, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg)
        g = np.atleast_2d(gravity_Nm)
        dev = np.asarray(device_torques_Nm, float)
        if dev.shape != g.shape:
            raise IsotonicError(f"device torques must have shape {g.shape} (one hip/knee/ankle row per sample, TABLE III signs), got {dev.shape}")
        ext = g + dev  # TABLE III signs: hip extension, knee flexion, ankle plantarflexion
        pressed = ext[:, 0]
        if self.support == "planner":
            sup = self.planner_support
            carried = sup.device_hip_support * np.maximum(dev[:, 0], 0.0) + (g[:, 0] if sup.carries_leg_weight else 0.0)
            carried = np.clip(carried, 0.0, np.maximum(pressed, 0.0))  # a seat only pushes
            hip_ext_muscles = -(pressed - carried)
        elif self.support == "none":
            hip_ext_muscles = -pressed
        else:  # contact: muscles' hip flexion moment <= pressed
            hip_ext_muscles = -pressed
        out = np.zeros((g.shape[0], 5))
        out[:, 0] = -hip_ext_muscles  # flexion-positive
        out[:, 3] = -ext[:, 1]  # knee flexion: same sign in both conventions
        out[:, 4] = ext[:, 2]  # ankle dorsiflexion = -(plantarflexion demand -ext)
        return out, pressed

    def respond(self, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, device_torques_Nm, state: BodyState, *,
                fs_hz: float = 200.0, cocontraction_factor: np.ndarray | float | None = 1.0, dt_s: float = DEFAULT_DT_S,
                gravity_Nm: np.ndarray | None = None) -> tuple[BodyResponse, BodyState]:
        """The body's response over a stretch of samples (a set, a practice block) and the state after it.

        Parameters
        ----------
        hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg : array_like, shape (T,)
            The subject's posture (flexion-positive degrees) at ``fs_hz``.
        device_torques_Nm : array_like, shape (T, 3)
            External device torques on hip, knee, ankle (TABLE III signs).
        state : BodyState
        fs_hz : float
            Sample rate (the device's 200 Hz): fibre velocities and excitations are time derivatives.
        cocontraction_factor : array_like, shape (T,), or float, or None
            Repetition (and set) factor of the co-contraction level
            (:func:`subjects.response.cocontraction_factors`); None: pure static optimisation.
        gravity_Nm : ndarray, shape (T, 3), optional
            :func:`subjects.leg.gravity_torques` at these postures when already known (:meth:`demand`).
        """
        hip = np.atleast_1d(np.asarray(hip_flexion_deg, float))
        knee = np.atleast_1d(np.asarray(knee_flexion_deg, float))
        ankle = np.atleast_1d(np.asarray(ankle_dorsiflexion_deg, float))
        T = hip.shape[0]
        dev = np.reshape(np.asarray(device_torques_Nm, float), (T, 3))
        demand, pressed = self.demand(hip, knee, ankle, dev, gravity_Nm=gravity_Nm)
        geo = self.geometry(hip, knee, ankle, fs_hz=fs_hz)
        comp = self.compartment_of_muscles()
        factor = None if cocontraction_factor is None else np.broadcast_to(np.asarray(cocontraction_factor, float), (T,))

        # The joints' relative load of the demand: drives fatigue and the co-contraction floors.
        demand_load = joint_relative_load(demand, geo.moment_arms_m, geo.max_active_force_N)

        def solve(cap_comp: np.ndarray):
            cap = np.clip(cap_comp[:, comp], _MIN_CAPACITY, 1.0)
            return self._recruit(geo, demand, cap, factor, demand_load)

        ones = np.ones((T, len(COMPARTMENTS)))
        if not self.fatigue:
            cap_comp = ones
            sol = solve(cap_comp)
            final = state
        else:
            if self.support == "contact":
                # The hip moment the muscles give depends on the solution: a first solve at the start capacity.
                first = solve(np.broadcast_to(state.capacity, (T, len(COMPARTMENTS))))
                load = joint_relative_load(first[3], geo.moment_arms_m, geo.max_active_force_N)
            else:
                load = demand_load  # the muscles' net moment (passive included) equals the demand
            blocks = _block_mean(load, fs_hz, dt_s)
            steps, final_f = simulate(self._fatigue_params, state.fatigue, blocks, dt_s)
            cap_comp = capacity_at_samples(steps, T, fs_hz, dt_s)
            sol = solve(cap_comp)
            final = BodyState(final_f)
        forces, activation, feasible, moments, residual = sol
        return self._response(forces, activation, feasible, moments, residual, demand, pressed, cap_comp, fs_hz, geo.clipped_samples), final

    def _recruit(self, geo: Geometry, demand: np.ndarray, cap: np.ndarray, factor, load: np.ndarray | None = None):
        """Forces (T, n), activations (T, n), feasible (T,), muscle moments (T, 5), residual (T, 3)."""
        A = geo.moment_arms_m
        F_act = cap * geo.max_active_force_N
        rows = list(_SOLVER_ROWS)
        if factor is None and geo.zero_coordinates:
            rec, b = self._solve_given_rows(geo, demand, F_act)
            lower, ineq = None, self.support == "contact"
        else:
            M, b, lower, ineq = self.recruitment_problem(geo, demand, cap, factor, load)
            rec = solve_recruitment(M, b, lower, inequality=ineq)
        x = rec.activation
        # M x - b: the solver's residual (its inequality row is max(0, .) where inactive, and the max
        # below covers the active samples too), recomputed only where some samples were solved again.
        solved = rec.residual
        if lower is not None and not np.all(rec.feasible):
            # A floor that makes the demand unreachable is dropped for those samples (effort first).
            bad = ~rec.feasible
            again = solve_recruitment(M[bad], b[bad], None, inequality=ineq)
            x = x.copy()
            x[bad] = again.activation
            feas = rec.feasible.copy()
            feas[bad] = again.feasible
            solved = np.einsum("tji,ti->tj", M, x) - b
        else:
            feas = rec.feasible
        forces = x * F_act + geo.passive_force_N
        res = np.empty_like(b)
        res[:, rows] = solved  # back to COORDINATES order
        if ineq:
            res[:, 0] = np.maximum(res[:, 0], 0.0)
        moments = np.einsum("tji,ti->tj", A, forces)
        return forces, x, feas, moments, res[:, [0, 3, 4]]

    def _solve_given_rows(self, geo: Geometry, demand: np.ndarray, F_act: np.ndarray):
        """:meth:`recruitment_problem` (no co-contraction floors) and its :func:`solve_recruitment`
        without the solver rows of ``geo.zero_coordinates``: only the other rows of ``M`` are
        assembled and solved (:func:`subjects.recruitment.solve_recruitment_rows`), the same
        Recruitment and ``b``, bit for bit. Saves building the zero rows, looking for them over every
        sample and copying the other rows out (~7 ms a nine-muscle session)."""
        from subjects.recruitment import solve_recruitment_rows

        A = np.ascontiguousarray(geo.moment_arms_m)
        T, k, n = A.shape
        positions = [r for r, j in enumerate(_SOLVER_ROWS) if j not in geo.zero_coordinates]
        M_rows = np.empty((T, len(positions), n))
        passive = np.empty((T, k))
        _assemble(A, np.ascontiguousarray(F_act), np.ascontiguousarray(geo.passive_force_N), np.array([_SOLVER_ROWS[r] for r in positions], np.int64),
                  M_rows, passive)
        b = self.active_demand(demand, passive)[:, list(_SOLVER_ROWS)]
        return solve_recruitment_rows(M_rows, positions, k, b, inequality=self.support == "contact"), b

    def _fixed_problem(self, geo: Geometry, cap: np.ndarray) -> "_FixedProblem":
        """What :meth:`recruitment_problem` builds that does not depend on the demand (no
        co-contraction): the moments per activation, checked once, and the passive moments, for
        :meth:`_recruit_fixed` to solve any number of demands at the same postures and capacity."""
        from subjects.recruitment import prepare_moments

        A = np.ascontiguousarray(geo.moment_arms_m)
        T, k, n = A.shape
        M = np.empty((T, k, n))
        passive = np.empty((T, k))
        F_act = cap * geo.max_active_force_N
        _assemble(A, np.ascontiguousarray(F_act), np.ascontiguousarray(geo.passive_force_N), np.array(_SOLVER_ROWS, np.int64), M, passive)
        return _FixedProblem(geo=geo, F_act=F_act, moments=prepare_moments(M), passive_moments=passive)

    def _solve_fixed(self, fixed: "_FixedProblem", demand: np.ndarray):
        b = self.active_demand(demand, fixed.passive_moments)[:, list(_SOLVER_ROWS)]
        return solve_recruitment(fixed.moments, b, None, inequality=self.support == "contact"), b

    def _recruit_fixed(self, fixed: "_FixedProblem", demand: np.ndarray):
        """:meth:`_recruit` ``(geo, demand, cap, None)`` (no co-contraction) of a
        :meth:`_fixed_problem`, bit for bit."""
        geo = fixed.geo
        rec, b = self._solve_fixed(fixed, demand)
        x = rec.activation
        forces = x * fixed.F_act + geo.passive_force_N
        res = np.empty_like(b)
        res[:, list(_SOLVER_ROWS)] = rec.residual  # back to COORDINATES order
        if self.support == "contact":
            res[:, 0] = np.maximum(res[:, 0], 0.0)
        moments = np.einsum("tji,ti->tj", geo.moment_arms_m, forces)
        return forces, x, rec.feasible, moments, res[:, [0, 3, 4]]

    def _quasi_static_drive(self, fixed: "_FixedProblem", demand: np.ndarray, fs_hz: float):
        """Of :meth:`_response` after :meth:`_recruit_fixed`, only ``rf_force_N``, ``feasible``,
        ``target_excitation`` and ``crosstalk_excitation`` (what an iteration on the EMG reads),
        bit for bit: the same element-wise operations on only the muscles' columns they need."""
        cfg = self.config
        rec, _ = self._solve_fixed(fixed, demand)
        x, F_act, passive = rec.activation, fixed.F_act, fixed.geo.passive_force_N
        rf, tgt = self.index(self._rf), self.index(self.target_muscle)
        vi = [self.index(m) for m in self._vasti]
        rf_force = x[:, rf] * F_act[:, rf] + passive[:, rf]
        weights = x[:, vi] * F_act[:, vi] + passive[:, vi]
        act_vi = x[:, vi]
        wsum = weights.sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            xt = np.where(wsum > 0, (act_vi * weights).sum(axis=1) / wsum, act_vi.mean(axis=1))
        ta, td = cfg.activation_time_constant_s, cfg.deactivation_time_constant_s
        return (rf_force, np.asarray(rec.feasible, bool), _excitation_of_column(x[:, tgt], fs_hz, ta, td),
                _excitation_of_column(xt, fs_hz, ta, td))

    def recruitment_problem(self, geo: Geometry, demand: np.ndarray, cap: np.ndarray, factor, load: np.ndarray | None = None):
        """The static optimisation this body solves: ``M`` (T, 5, n), ``b`` (T, 5) in solver row order
        (hip adduction, rotation, knee, ankle, hip flexion), activation floors (T, n) or None, and
        whether the last row is an inequality (:func:`subjects.recruitment.solve_recruitment`).
        ``load`` is the joints' relative load of the demand (:func:`joint_relative_load`), if known."""
        A = np.ascontiguousarray(geo.moment_arms_m)
        T, k, n = A.shape
        M = np.empty((T, k, n))
        passive = np.empty((T, k))
        _assemble(A, np.ascontiguousarray(cap * geo.max_active_force_N), np.ascontiguousarray(geo.passive_force_N),
                  np.array(_SOLVER_ROWS, np.int64), M, passive)
        b = self.active_demand(demand, passive)[:, list(_SOLVER_ROWS)]
        if factor is None:
            lower = None
        else:
            lower = self._cocontraction_floor(geo, joint_relative_load(demand, A, geo.max_active_force_N) if load is None else load, factor)
        return M, b, lower, self.support == "contact"

    def active_demand(self, demand: np.ndarray, passive_moments: np.ndarray) -> np.ndarray:
        """What the muscles' *active* forces must produce, shape (T, 5), from the demand and the passive moments.

        * Knee and ankle: the demand minus the passive forces' moments.
        * Hip adduction and rotation: zero. The passive forces' moments about them (stretched hip
          rotators and abductors at deep flexion) are carried by the hip's passive structures and the
          thigh's contact with the seat; the active forces must balance among themselves, so no
          adductor or gluteus acts as a free hip flexor.
        * Hip flexion: ``none`` and ``contact``: the muscles' net moment, passive included, is the
          demand (``contact``: may not exceed it). ``planner``: the seat also carries the extension
          moment with which the passive muscles (stretched hamstrings) press the thigh into it, as it
          carries the leg's weight; a passive flexion moment is left to the muscles.
        """
        b = demand - passive_moments
        b[:, 1:3] = 0.0
        if self.support == "planner":
            b[:, 0] = demand[:, 0] - np.maximum(passive_moments[:, 0], 0.0)
        return b

    def _cocontraction_floor(self, geo: Geometry, load: np.ndarray, factor: np.ndarray) -> np.ndarray | None:
        return None

    def _response(self, forces, activation, feasible, moments, residual, demand, pressed, cap_comp, fs_hz, clipped) -> BodyResponse:
        cfg = self.config
        ta, td = cfg.activation_time_constant_s, cfg.deactivation_time_constant_s
        rf = self.index(self._rf)
        tgt = self.index(self.target_muscle)
        vi = [self.index(m) for m in self._vasti]
        hs = [self.index(m) for m in self._hamstrings]
        # Force-weighted activation of the vasti: what a single crosstalk source stands for.
        weights = forces[:, vi]
        wsum = weights.sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            xt = np.where(wsum > 0, (activation[:, vi] * weights).sum(axis=1) / wsum, activation[:, vi].mean(axis=1))
        drive = excitation_from_activation(np.stack([activation[:, rf], activation[:, tgt], xt], axis=1), fs_hz, ta, td)
        # What the seat carries: the extension moment pressed into it minus what the hip muscles hold
        # (their net moment, passive included).
        seat = np.maximum(pressed - moments[:, 0], 0.0) if self.support != "none" else np.zeros(forces.shape[0])
        table3 = np.stack([-moments[:, 0], moments[:, 3], -moments[:, 4]], axis=1)
        return BodyResponse(
            rf_force_N=forces[:, rf], rf_activation=activation[:, rf], rf_excitation=drive[:, 0],
            vasti_force_N=forces[:, vi].sum(axis=1), hamstrings_force_N=forces[:, hs].sum(axis=1), seat_hip_moment_Nm=seat,
            target_muscle=self.target_muscle, target_activation=activation[:, tgt], target_excitation=drive[:, 1],
            crosstalk_activation=xt, crosstalk_excitation=drive[:, 2], feasible=np.asarray(feasible, bool), residual_Nm=residual,
            capacity=np.asarray(cap_comp, float), muscle_torques_Nm=table3, clipped_samples=int(clipped),
            target_force_N=forces[:, tgt],
        )

    def mvc_trial(self, rng: np.random.Generator, fs_hz: float = 2000.0, *, state: BodyState | None = None, t0_s: float = 0.0):
        """The isometric MVC trial with this body (:class:`subjects.emg.MvcTrial`).

        The knee extensors are driven to ``effort * mvc_activation * trial_effort``: ``mvc_activation``
        the subject's voluntary activation, ``trial_effort`` this trial's sub-maximal effort
        (``cohort.toml`` ``[emg.mvc_trial_effort]``, drawn from ``rng`` after the movement). Forces are the
        body's at the trial posture with the state's capacity; the EMG follows the excitations.
        """
        from subjects.emg import MvcTrial, synthesize_emg
        from subjects.movement import DEVICE_RATE_HZ, mvc_movement

        s = self.subject
        mov = mvc_movement(s, rng, fs_hz=DEVICE_RATE_HZ)
        trial_effort = mvc_trial_effort(s, rng)
        drive = mov.effort * s.emg.mvc_activation * trial_effort
        geo = self.geometry(mov.hip_flexion_deg, mov.knee_flexion_deg, mov.ankle_dorsiflexion_deg, fs_hz=DEVICE_RATE_HZ)
        comp = self.compartment_of_muscles()
        cap_comp = np.ones(len(COMPARTMENTS)) if state is None or not self.fatigue else state.capacity
        cap = np.clip(cap_comp[comp], _MIN_CAPACITY, 1.0)
        forces = drive[:, None] * cap[None, :] * geo.max_active_force_N + geo.passive_force_N
        rf, tgt = self.index(self._rf), self.index(self.target_muscle)
        vi = [self.index(m) for m in self._vasti]
        u = excitation_from_activation(drive, DEVICE_RATE_HZ, self.config.activation_time_constant_s, self.config.deactivation_time_constant_s)
        emg = synthesize_emg(s, rng, u, u, activation_fs_hz=DEVICE_RATE_HZ, fs_hz=fs_hz, t0_s=t0_s)
        del tgt
        # The locked device holds the muscles' knee-extension moment less the leg's weight moment
        # (the moment the muscles need to hold the leg still; subjects.leg.gravity_torques, TABLE III
        # signs as protocol.personalize reads an MVC).
        from subjects.leg import gravity_torques

        # Only the knee extensors push (the trial drives them); every muscle's passive force counts.
        knee = COORDINATES.index("knee_angle")
        extensor = np.array([g == "knee_extensors" for g in self._groups()])
        pushing = np.where(extensor[None, :], forces, geo.passive_force_N)
        muscles_Nm = -(pushing * geo.moment_arms_m[:, knee, :]).sum(axis=1)
        weight_Nm = gravity_torques(s.model, mov.hip_flexion_deg, mov.knee_flexion_deg, mov.ankle_dorsiflexion_deg)[:, 1]
        return MvcTrial(movement=mov, rf_activation=drive, vasti_activation=drive.copy(), rf_force_N=forces[:, rf],
                        vasti_force_N=forces[:, vi].sum(axis=1), emg=emg, device_knee_torque_Nm=muscles_Nm - weight_Nm)

    # --- description (the CLI)
    def describe(self, hip_flexion_deg: float, knee_flexion_deg: float, ankle_dorsiflexion_deg: float) -> dict[str, Any]:
        """Moment arms and muscle parameters at one posture (``isotonic subjects body --json``)."""
        raise NotImplementedError


def mvc_trial_effort(subject: Subject, rng: np.random.Generator) -> float:
    """This MVC trial's effort relative to the subject's best (<= 1): ``exp(-|N(0, sd)|)``."""
    sd = getattr(subject.emg, "mvc_trial_effort_sd", 0.0)
    return float(math.exp(-abs(sd * rng.standard_normal()))) if sd > 0 else 1.0


class NineMuscleBody(Body):
    """The subject's perturbed nine-muscle model (TABLE I-III scaled by :mod:`subjects.cohort`)."""

    name = "nine-muscle"

    def __init__(self, subject: Subject, **kw) -> None:
        self.muscles = tuple(subject.model.muscle_names)
        super().__init__(subject, **kw)

    def _groups(self) -> tuple[str, ...]:
        return tuple(m.group for m in self.subject.model.muscles)

    def geometry(self, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg, *, fs_hz: float | None = None) -> Geometry:
        from subjects.moment_arms import moment_arm_terms

        # TABLE III's terms placed straight into the OpenSim rows (postures (T,)): moment_arms'
        # zeroed (T, 3, n) array, its scaling pass and the copy into OpenSim rows are not made.
        model = self.subject.model
        values, joints, muscles = moment_arm_terms(model, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg)
        values = values.reshape(values.shape[0], -1)
        T, n = values.shape[1], len(model.muscles)
        A = np.empty((T, 5, n))
        scale = float(model.moment_arm_scale)
        _opensim_rows_of_terms(values, joints, muscles, scale, scale != 1.0, A)
        return Geometry(moment_arms_m=A, max_active_force_N=np.broadcast_to(self.subject.f_max_N, (T, n)).copy(), passive_force_N=np.zeros((T, n)),
                        zero_coordinates=(COORDINATES.index("hip_adduction"), COORDINATES.index("hip_rotation")))

    def _recruit(self, geo: Geometry, demand: np.ndarray, cap: np.ndarray, factor, load=None):
        from subjects.response import cocontraction_pattern_rows

        forces, x, feas, moments, res = super()._recruit(geo, demand, cap, None)
        if factor is None:
            return forces, x, feas, moments, res
        # The null-space hamstrings-quadriceps pattern of subjects.response.true_forces, unchanged
        # (TABLE III's hip row is minus OpenSim's hip-flexion row, its knee row OpenSim's knee row).
        model = self.subject.model
        f_avail = cap * geo.max_active_force_N
        c = self.subject.cocontraction
        knee_ext = [model.muscle_index("rectus_femoris"), model.muscle_index("vastus_intermedius")]
        agonist = forces[:, knee_ext].sum(axis=1) / f_avail[:, knee_ext].sum(axis=1)
        level = (c.base_activation + c.gain * agonist) * factor
        pattern = cocontraction_pattern_rows(model, geo.moment_arms_m, 0, True, 3, False, f_avail)
        room = np.empty(forces.shape[0])
        _room(f_avail, forces, pattern, room)
        level = np.clip(np.minimum(level, room), 0.0, None)
        new_forces, activation = np.empty_like(forces), np.empty_like(forces)
        _add_pattern(forces, np.ascontiguousarray(level), pattern, f_avail, new_forces, activation)
        return new_forces, activation, feas, moments, res

    def describe(self, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg) -> dict[str, Any]:
        A = self.geometry([hip_flexion_deg], [knee_flexion_deg], [ankle_dorsiflexion_deg]).moment_arms_m[0] + 0.0  # no -0.0
        return {
            "body": self.name,
            "muscles": list(self.muscles),
            "moment_arms_m": A[[0, 3, 4]].tolist(),
            "max_isometric_force_N": self.subject.f_max_N.tolist(),
            "optimal_fiber_length_m": None,
            "tendon_slack_length_m": None,
            "pennation_at_optimal_rad": None,
            "other_coordinates": ["hip_adduction", "hip_rotation"],
            "other_moment_arms_m": None,
        }
