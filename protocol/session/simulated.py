"""The simulated plant: the session program's blocks on the simulated device and subject.

:class:`SimulatedPlant` simulates the whole session at :meth:`~SimulatedPlant.prepare`, in memory
and deterministically from the study seed (a resumption regenerates it and records only the
remaining blocks):

1. the subject's movements, block by block, each from its own stream;
2. the device (pneumatic plant, sensors and the controller code the rig runs) for every block with
   the cylinder at once, batched through the compiled loop (:func:`protocol.device.loop.simulate_device`);
3. the subject's response to the force the device actually applied, in session order, through
   ONE seam, :class:`SimulatedSubject` (the subject's own body, fatigue developing in sets and
   recovering in rests, co-contraction, EMG; the MVC trial). Another body plugs in there.
4. ``--adapt``: an adaptive set (:mod:`protocol.session.adapt`) replaces steps 2-3 for its block:
   repetition by repetition, the device loop with the profiles so far, the subject's response to
   that repetition, the update from its EMG; the other blocks stay batched, as above.

:meth:`~SimulatedPlant.run` then hands the blocks over in windows of at most
``protocol.session.program.WINDOW_S``, at real time times ``pace`` when ``pace > 0``. Simulated
rests advance the session clock without producing samples; the events mark them.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
from scipy import signal

from protocol.geometry import cylinder_kinematics
from protocol.session.program import (
    DEVICE_RATE_HZ,
    VIEW_ENVELOPE_HZ,
    VIEW_HIGHPASS_HZ,
    WINDOW_S,
    BlockSpec,
    PlantOutcome,
    SessionConfig,
    SessionProgram,
    Window,
    build_program,
    write_window,
)
from subjects.errors import IsotonicError
from subjects.leg import shank_pose

@dataclass
class SimulatedBlock:
    """One block as simulated: its spec, where it lies on the session clock, and its channels
    (arrays at 200 Hz unless noted)."""

    spec: BlockSpec
    t0_s: float
    duration_s: float
    device: Optional[dict[str, np.ndarray]] = None
    ground_truth: Optional[dict[str, np.ndarray]] = None
    emg_V: Optional[np.ndarray] = None
    envelope: Optional[dict[str, np.ndarray]] = None
    events: list[dict[str, Any]] = field(default_factory=list)
    # Warnings to log at the block's end, e.g. a simulated subject that could not meet the demand.
    warnings: list[str] = field(default_factory=list)
    # Adaptive sets (--adapt): the profile of each repetition (``write_adapt_profile`` keywords) and
    # timed log lines (t_s, level, message), e.g. a skipped update.
    adapt_profiles: list[dict[str, Any]] = field(default_factory=list)
    logs: list[tuple[float, str, str]] = field(default_factory=list)

    @property
    def kind(self) -> str:
        return self.spec.kind

    @property
    def key(self) -> str:
        return self.spec.key

    @property
    def rest_after_s(self) -> float:
        return self.spec.rest_after_s

    @property
    def set_index(self) -> int:
        return self.spec.set_index

    @property
    def label(self) -> str:
        return self.spec.label

    @property
    def method(self) -> str:
        return self.spec.method

    @property
    def f5d_N(self) -> float:
        return self.spec.f5d_N

    @property
    def end_s(self) -> float:
        """Session clock after the block and its rest."""
        return self.t0_s + self.duration_s + self.spec.rest_after_s


@dataclass
class SimulatedSession:
    """A whole simulated session in memory."""

    program: SessionProgram
    blocks: list[SimulatedBlock]
    subject: Any
    end_s: float
    #: ``--planning personalized``: the plan made after the MVC trial, and the ``planning`` record.
    personal_plan: Any = None
    planning: Optional[dict[str, Any]] = None

    @property
    def schedule(self):
        return self.program.schedule

    @property
    def plan(self):
        """The plan the sets ran (the personalised one with ``--planning personalized``)."""
        return self.personal_plan if self.personal_plan is not None else self.program.plan


# ----------------------------------------------------------------------------------------------
# The subject behind one seam


@dataclass
class BlockResponse:
    """What the subject did in one block: true forces and activations, raw EMG, warnings."""

    ground_truth: dict[str, np.ndarray]
    emg_V: np.ndarray
    warnings: list[str]
    #: MVC trial only: the knee-extension torque (N m, positive extends) the leg exerts on the locked
    #: device, shape (T,): what the force sensor measures (the muscles' torque less the leg's weight).
    device_knee_torque_Nm: Optional[np.ndarray] = None


class SimulatedSubject:
    """The simulated subject: the ONE place where the simulated plant asks the subject for its
    movement and its response to the force the device applies.

    The subject's own body (:func:`subjects.bodies.make_body`: ``config.body``, by default the
    40-muscle ``rajagopal2023`` leg, or the perturbed ``nine-muscle`` model) with its own seat rule
    (``config.support``) and fatigue (``config.fatigue``): static optimisation of the device's
    torques with co-contraction and joint-driven fatigue, synthetic EMG from the neural excitations
    of the muscle under the electrode and of the vasti (crosstalk), and the MVC trial. The planner
    never sees this body: it plans with the nominal nine-muscle model.
    """

    def __init__(self, config: SessionConfig, nominal_model, support, target_muscle: str = "rectus_femoris", cohort=None) -> None:
        from subjects.bodies import make_body
        from subjects.cohort import make_subject, subject_streams

        # cohort: the distributions the subject is drawn from (default the shipped cohort.toml;
        # a power sweep's --noise-scale passes scaled ones).
        self.subject = make_subject(config.seed, config.subject_id, nominal=nominal_model, config=cohort)
        self.streams = subject_streams(config.seed, config.subject_id)
        self.emg_fs_hz = config.emg_fs_hz
        self.support = support
        # The electrode sits on the plan's target muscle: in a body other than the nine-muscle model,
        # the muscle that TABLE I's lumped muscle stands for (bodies.toml [<body>.electrode]).
        from subjects.bodies import electrode_muscle

        body_name = getattr(config, "body", "rajagopal2023")
        electrode = electrode_muscle(body_name, target_muscle)
        self.body = make_body(self.subject, body_name, support=getattr(config, "support", "planner"),
                              planner_support=support, fatigue=getattr(config, "fatigue", True), target_muscle=electrode)
        self.state = self.body.fresh_state()
        self.device_fit = None  # set by simulate_session (protocol.fitting.DeviceFit)

    @property
    def label(self) -> str:
        return self.subject.label

    @property
    def body_model(self):
        """The model whose geometry places the subject's leg in the device (cylinder kinematics)."""
        return self.subject.model

    @property
    def seated_hip_flexion_deg(self) -> float:
        return self.subject.posture.hip_flexion_deg

    def movements(self, blocks: list[BlockSpec]) -> list[Any]:
        """The subject's movement for each block with the cylinder, in session order."""
        from subjects.movement import set_movement

        out = []
        for b in blocks:
            stream = self.streams["practice"] if b.kind == "practice" else self.streams["movement"]
            out.append(set_movement(self.subject, stream, b.reps))
        return out

    def _truth(self, resp) -> dict[str, np.ndarray]:
        from subjects.body import COMPARTMENTS

        knee_ext = [c[0] for c in COMPARTMENTS].index("knee_extension")
        return {
            "rf_force_N": resp.rf_force_N, "rf_activation": resp.rf_activation, "rf_excitation": resp.rf_excitation,
            "vasti_force_N": resp.vasti_force_N, "vasti_activation": resp.crosstalk_activation,
            "hamstrings_force_N": resp.hamstrings_force_N, "seat_hip_moment_Nm": resp.seat_hip_moment_Nm,
            # RF is a knee extensor: its capacity is the knee-extension compartment's (subjects.body).
            "rf_capacity": resp.capacity[:, knee_ext],
        }

    def respond(self, movement, applied_force_N: np.ndarray, kinematics, t0_s: float) -> BlockResponse:
        """The subject's response to the force the device applied over one block (fatigue carries on)."""
        from subjects.emg import synthesize_emg
        from subjects.leg import gravity_torques
        from subjects.response import cocontraction_factors

        s = self.subject
        device_torques = kinematics.torque_per_N * applied_force_N[:, None]
        factors = cocontraction_factors(s, self.streams["cocontraction"], movement.cycle_index)
        hip, knee, ankle = movement.hip_flexion_deg, movement.knee_flexion_deg, movement.ankle_dorsiflexion_deg
        # The leg's weight at the postures the device's kinematics posed (its sines, not again).
        pose = getattr(kinematics, "pose", None)
        gravity = None if pose is None else gravity_torques(self.body_model, hip, knee, ankle, pose=pose)
        resp, self.state = self.body.respond(hip, knee, ankle, device_torques, self.state, fs_hz=DEVICE_RATE_HZ, cocontraction_factor=factors,
                                             gravity_Nm=gravity)
        warnings = []
        if not np.all(resp.feasible):
            # The demand exceeds what the subject has left: it gives what it can (the forces closest
            # to the demand) and the shortfall is logged; the device keeps applying its force.
            short = ~resp.feasible
            warnings.append(
                f"{s.label} could not meet the muscle torques the device demanded for {short.mean():.0%} of the "
                f"samples (around {movement.knee_flexion_deg[short].mean():.0f} deg, up to "
                f"{np.abs(resp.residual_Nm[short]).max():.1f} N m short): it gave what it could"
            )
        # The electrode over the target muscle sees its excitation, with the vasti's as crosstalk.
        emg = synthesize_emg(s, self.streams["emg"], resp.target_excitation, resp.crosstalk_excitation,
                             activation_fs_hz=DEVICE_RATE_HZ, fs_hz=self.emg_fs_hz, t0_s=t0_s)
        truth = self._truth(resp)
        if resp.target_force_N is not None:
            truth["target_force_N"] = resp.target_force_N
        return BlockResponse(truth, emg.samples_V, warnings)

    def mvc_trial(self, t0_s: float):
        """The MVC trial against the locked device: (movement, response)."""
        mvc = self.body.mvc_trial(self.streams["mvc"], self.emg_fs_hz, state=self.state, t0_s=t0_s)
        cap = np.ones_like(mvc.rf_force_N)
        if self.body.fatigue:
            from subjects.body import COMPARTMENTS

            cap = cap * self.state.capacity[[c[0] for c in COMPARTMENTS].index("knee_extension")]
        truth = {
            "rf_force_N": mvc.rf_force_N, "rf_activation": mvc.rf_activation,
            "vasti_force_N": mvc.vasti_force_N, "vasti_activation": mvc.vasti_activation,
            "rf_capacity": cap,
        }
        # The torque the leg exerts on the locked device (the body's muscles less the leg's weight):
        # what the simulated force sensor reads (_mvc_device).
        return mvc.movement, BlockResponse(truth, mvc.emg.samples_V, [], device_knee_torque_Nm=getattr(mvc, "device_knee_torque_Nm", None))

    def rest(self, seconds: float) -> None:
        self.state = self.body.rest(self.state, seconds)

    def metadata(self) -> dict[str, Any]:
        """The ``subject`` metadata record: the subject's true parameters and body."""
        import json

        out = {"true_parameters": json.dumps(self.subject.to_dict(), default=float), "body": self.body.name,
               "support": self.body.support, "fatigue": self.body.fatigue}
        return out

    def participant(self, config: SessionConfig) -> dict[str, Any]:
        """The participants.tsv row: only what a lab measures of a person (stature to the mm, mass to
        0.1 kg, age); the hidden true parameters go to :meth:`ground_truth_row`."""
        a = self.subject.anthropometrics
        return {
            "participant_id": self.subject.label, "sex": a.sex, "age": round(a.age_years, 1),
            "height_m": round(a.height_m, 3), "body_mass_kg": round(a.body_mass_kg, 1),
            "backend": config.backend, "seed": config.seed,
        }

    def ground_truth_row(self, config: SessionConfig) -> dict[str, Any]:
        """The ``ground_truth.tsv`` row: the simulated subject's hidden true parameters."""
        s = self.subject
        return {"participant_id": s.label, "strength_scale": round(s.strength.strength_scale, 4),
                "moment_arm_scale": round(float(s.model.moment_arm_scale), 4), "seed": config.seed}


# ----------------------------------------------------------------------------------------------
# The whole session in memory


def simulate_session(config_or_program: SessionConfig | SessionProgram, progress: Optional[Callable[[str], None]] = None,
                     body: type = None, *, view_envelope: bool = True) -> SimulatedSession:
    """Simulate a whole session in memory, deterministically from the seed.

    ``body`` is the subject's class (default :class:`SimulatedSubject`): the one seam through
    which the plant asks the subject for its movements, its response to the applied force, its
    MVC trial and its recovery in rests. ``view_envelope=False`` leaves out the viewing-only
    envelope channel (:func:`view_envelope`; nothing analyses it: a session in memory skips it).
    """
    program = config_or_program if isinstance(config_or_program, SessionProgram) else build_program(config_or_program)
    config = program.config
    subject = (body or SimulatedSubject)(config, program.model, program.geometry.support, target_muscle=program.plan.muscle)
    moving = [b for b in program.blocks if b.kind != "mvc"]
    movements = subject.movements(moving)
    # Each movement's leg posed once: for the fit's final check, the device's kinematics and the
    # leg's weight in the body's demand (their sines and cosines were taken three times).
    poses = [shank_pose(subject.body_model, m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg) for m in movements]
    personalized = config.planning == "personalized"
    fitted = fit_subject(program, subject, movements, poses)
    noise = _device_noise(config, len(moving))
    # Nominal planning: every block with the cylinder in one batch. Personalised: the blocks before
    # the MVC trial now, the sets once the MVC has been measured and the sets planned.
    first = [i for i, b in enumerate(moving) if not (personalized and b.kind == "set")]
    device = _simulate_device_blocks(program, subject.body_model, subject.seated_hip_flexion_deg, [moving[i] for i in first],
                                     [movements[i] for i in first], [noise[i] for i in first], geometry=fitted,
                                     poses=[poses[i] for i in first]) if first else []
    by_key = {moving[i].key: (movements[i], dev) for i, dev in zip(first, device)}
    personal_plan = planning = None
    skipped: set[str] = set()
    # --adapt: the proposed sets run repetition by repetition (protocol.session.adapt); the rest
    # as simulated above.
    adaptive = _adaptive_labels(program)
    adapters: dict = {}

    blocks: list[SimulatedBlock] = []
    t = 0.0
    specs = list(program.blocks)
    k = 0
    while k < len(specs):
        spec = specs[k]
        k += 1
        if spec.kind == "set" and spec.key in skipped:
            continue
        if spec.kind == "mvc":
            mov, resp = subject.mvc_trial(t)
            block = SimulatedBlock(spec, t, mov.duration_s)
            mvc_dev = _mvc_device(program, subject, mov, resp)
            _fill_block(block, mov, mvc_dev, resp, config.emg_fs_hz, view_envelope)
            if personalized:
                personal_plan, planning, skipped, specs[k:] = _plan_after_mvc(program, subject, mvc_dev, specs[k:])
                block.warnings += [f"{a} skipped: {why}" for a, why in _json_pairs(planning["skipped_sets"])]
                if not isinstance(planning["mvc_knee_torque_Nm"], float):
                    block.warnings.append(f"the MVC reached the force sensor's range (+-{saturation_N(program):.0f} N): "
                                          "the personalised plan scales strength from body mass")
                sets = [(i, b) for i, b in enumerate(moving) if b.kind == "set" and b.key not in skipped]
                by_spec = {b.key: b for b in specs[k:]}
                dev_sets = _simulate_device_blocks(program, subject.body_model, subject.seated_hip_flexion_deg,
                                                   [by_spec[b.key] for _, b in sets], [movements[i] for i, _ in sets],
                                                   [noise[i] for i, _ in sets], geometry=fitted, poses=[poses[i] for i, _ in sets]) if sets else []
                by_key.update({b.key: (movements[i], dev) for (i, b), dev in zip(sets, dev_sets)})
            if adaptive:
                from protocol.session.adapt import make_adapters, mvc_reference_from_raw

                adapters = make_adapters(program, mvc_reference_from_raw(resp.emg_V, config.emg_fs_hz), config.emg_fs_hz)
        elif spec.key in adaptive:
            block, resp = _simulate_adaptive(program, subject, spec, moving, movements, adapters, t, geometry=fitted,
                                             kinematics=by_key[spec.key][1][1])
        else:
            mov, (dev, kin) = by_key[spec.key]
            resp = subject.respond(mov, dev["force_actual_N"], kin, t)
            block = SimulatedBlock(spec, t, mov.duration_s)
            _fill_block(block, mov, dev, resp, config.emg_fs_hz, view_envelope)
        block.warnings = [f"{spec.key}: {w}" for w in resp.warnings] + block.warnings
        blocks.append(block)
        t = block.end_s
        subject.rest(spec.rest_after_s)
        if progress and spec.kind != "mvc":
            progress(spec.key)
    return SimulatedSession(program, blocks, subject, t, personal_plan, planning)


def _json_pairs(text: str) -> list[tuple[str, str]]:
    import json

    return [(d["set"], d["reason"]) for d in json.loads(text)]


def _adaptive_labels(program: SessionProgram) -> list[str]:
    if program.config.protocol.adapt_gain is None:
        return []
    from protocol.session.adapt import adaptive_labels

    return adaptive_labels(program)


def _simulate_adaptive(program: SessionProgram, subject, spec: BlockSpec, moving: list[BlockSpec], movements, adapters, t0_s: float,
                       geometry=None, kinematics=None):
    """An adaptive set, repetition by repetition (:func:`protocol.session.adapt.simulate_adaptive_block`),
    with the block's own sensor-noise stream (the one the batched run gives it)."""
    from protocol.session.adapt import simulate_adaptive_block
    from subjects.cohort import stream_seed_sequence

    if spec.key not in adapters:
        raise IsotonicError(f"adaptive set {spec.key} runs before the MVC trial: there is no EMG reference to adapt with")
    config = program.config
    b = next(i for i, x in enumerate(moving) if x.key == spec.key)
    mov = movements[b]
    seed = stream_seed_sequence(config.seed, config.subject_id, "device").spawn(len(moving))[b]

    def run_device(reference):
        return _simulate_device_blocks(program, subject.body_model, subject.seated_hip_flexion_deg, [spec], [mov], geometry=geometry,
                                       reference=reference, noise_seeds=[seed])[0][0]

    # The subject's cylinder kinematics do not depend on the force: the batched run's.
    kin = kinematics if kinematics is not None else _simulate_device_blocks(
        program, subject.body_model, subject.seated_hip_flexion_deg, [spec], [mov], geometry=geometry, noise_seeds=[seed])[0][1]
    dev, (truth, emg_V, warnings), records, logs = simulate_adaptive_block(mov, kin, t0_s, adapters[spec.key], subject, run_device,
                                                                           config.emg_fs_hz, DEVICE_RATE_HZ)
    resp = BlockResponse(truth, emg_V, warnings)
    block = SimulatedBlock(spec, t0_s, mov.duration_s)
    _fill_block(block, mov, dev, resp, config.emg_fs_hz)
    block.adapt_profiles = records
    block.logs = logs
    return block, resp


def fit_subject(program: SessionProgram, subject, movements, poses=None):
    """Fit the device to the subject over its whole movement (:func:`protocol.fitting.fit_device`);
    the subject keeps the fit (``device_fit``) for the metadata. Returns the fitted geometry.
    ``poses``: each movement's :func:`subjects.leg.shank_pose` (the subject's model), if known.

    Raises :class:`protocol.fitting.DeviceFitError` when the subject cannot be fitted."""
    from protocol.fitting import fit_device, load_fit_limits

    if not movements:
        return program.geometry
    cat = lambda name: np.concatenate([getattr(m, name) for m in movements])
    fit = fit_device(program.geometry, program.model, subject.body_model, cat("knee_flexion_deg"), cat("hip_flexion_deg"),
                     cat("ankle_dorsiflexion_deg"), seated_hip_flexion_deg=subject.seated_hip_flexion_deg,
                     stroke_m=program.pneumatics.stroke_m, limits=load_fit_limits(program.config.geometry_path),
                     who=program.subject_label, poses=poses)
    if hasattr(subject, "device_fit"):
        subject.device_fit = fit
    return fit.geometry


def _device_noise(config: SessionConfig, n: int) -> list[np.random.Generator]:
    """One sensor-noise stream per block with the cylinder, in session order, so a block's noise does
    not depend on the batch it is simulated in."""
    from subjects.cohort import stream_seed_sequence

    return [np.random.Generator(np.random.PCG64(s)) for s in stream_seed_sequence(config.seed, config.subject_id, "device").spawn(n)]


def _mvc_device(program: SessionProgram, subject, mov, resp: BlockResponse) -> Optional[dict[str, np.ndarray]]:
    """The MVC trial's device channels, as the rig records them: the cylinder locked (valves
    closed, rod still), the load cell reading the force the leg exerts through the cylinder's lever,
    the chambers holding that force, the tracker reading the knee; no force reference (NaN).
    ``None`` when the subject's seam gives no torque on the device."""
    from protocol.device.controller import estimate_force_N
    from protocol.device.sensors import force_reading_N, pressure_reading_Pa, tracker_knee_angle_deg
    from subjects.cohort import stream_seed_sequence

    torque = resp.device_knee_torque_Nm
    if torque is None:
        return None
    config, sens, ctrl = program.config, program.sensors, program.controller
    rng = np.random.Generator(np.random.PCG64(stream_seed_sequence(config.seed, config.subject_id, "mvc_device")))
    fit = getattr(subject, "device_fit", None)  # the device as fitted to this subject
    kin = cylinder_kinematics(program.geometry if fit is None else fit.geometry, subject.body_model, mov.knee_flexion_deg,
                              mov.hip_flexion_deg, mov.ankle_dorsiflexion_deg, seated_hip_flexion_deg=subject.seated_hip_flexion_deg)
    # The leg's extension torque is resisted by the cylinder: its torque on the knee (+ = flexion)
    # equals the leg's extension torque.
    force = torque / kin.torque_per_N[:, 1]
    atm = ctrl.atmospheric_pressure_Pa
    pa = (force + atm * ctrl.area_b_m2 + atm * ctrl.area_rod_m2) / ctrl.area_a_m2
    pb = np.full_like(pa, atm)
    low = pa < atm  # a pull: the rod-side chamber holds it
    pb = np.where(low, (atm * ctrl.area_a_m2 - force - atm * ctrl.area_rod_m2) / ctrl.area_b_m2, pb)
    pa = np.where(low, atm, pa)
    T = mov.n_samples
    normals = rng.standard_normal((3, T))
    knee = tracker_knee_angle_deg(sens, mov.knee_flexion_deg, rng, fs_hz=DEVICE_RATE_HZ)
    pa_m, pb_m = pressure_reading_Pa(sens, pa, normals[0]), pressure_reading_Pa(sens, pb, normals[1])
    nan = np.full(T, np.nan)
    return {
        "knee_flexion_deg": knee, "knee_velocity_deg_s": np.gradient(knee, 1.0 / DEVICE_RATE_HZ),
        "hip_flexion_deg": mov.hip_flexion_deg, "ankle_dorsiflexion_deg": mov.ankle_dorsiflexion_deg,
        "rod_position_m": kin.rod_position_m, "rod_velocity_m_s": np.zeros(T),
        "pressure_a_Pa": pa_m, "pressure_b_Pa": pb_m, "force_estimated_N": estimate_force_N(ctrl, pa_m, pb_m),
        "force_sensor_N": force_reading_N(sens, force, normals[2]), "force_reference_N": nan,
        "valve_a_V": nan, "valve_b_V": nan,  # closed: the rig records its closed_V, the simulation has no valve voltages here
        "force_actual_N": force,
    }


def saturation_N(program: SessionProgram) -> float:
    """Where the load cell's reading saturates (N): the ADC's range ends times its N/V."""
    daq = program.sensors.daq
    return min(abs(daq.range_min_V), abs(daq.range_min_V + (2**daq.bits - 1) * daq.lsb_V)) * program.sensors.force.scale_N_per_V


def _plan_after_mvc(program: SessionProgram, subject, mvc_dev: Optional[dict], rest: list[BlockSpec]):
    """``--planning personalized``: plan from the measured values and the recorded MVC; the
    remaining blocks with the personalised polynomials (skipped sets left out)."""
    import dataclasses

    from protocol.session.personal import measured_values, mvc_torque_Nm, plan_for_participant, planning_metadata

    if mvc_dev is None:
        raise IsotonicError("--planning personalized needs a simulated MVC trial that records the force sensor")
    values = measured_values(subject.participant(program.config))
    mvc = mvc_torque_Nm(mvc_dev["force_sensor_N"], mvc_dev["knee_flexion_deg"], values, program.model, program.geometry, DEVICE_RATE_HZ,
                        saturation_N=saturation_N(program))
    personal, skipped = plan_for_participant(program, values, mvc)
    labels = {s.label for s in (*personal.sets, *personal.benchmark)}
    out = []
    for b in rest:
        if b.kind != "set":
            out.append(b)
        elif b.label in labels:
            p = personal.by_label(b.label)
            out.append(dataclasses.replace(b, poly_coeffs=tuple(map(float, p.poly_coeffs)), f5d_N=p.f5d_N,
                                           return_poly_coeffs=tuple(map(float, p.phase_poly_coeffs("eccentric")))))
    dropped = {b.label for b in rest if b.kind == "set" and b.label not in labels}
    record = planning_metadata(values, mvc, skipped)
    return personal, record, dropped, out


def _simulate_device_blocks(program: SessionProgram, subject_model, seated_hip_deg, blocks: list[BlockSpec], movements, noise=None,
                            geometry=None, reference=None, noise_seeds=None, poses=None):
    """Run the closed loop for every block with the cylinder at once (B = blocks), each padded to the
    longest by holding its last posture; ``noise``: one Generator per block (default: the session's,
    :func:`_device_noise`, or from ``noise_seeds``, the blocks' seed sequences); ``geometry`` is the
    device as fitted to the subject (default the program's); ``poses`` the movements' legs already
    posed (:func:`subjects.leg.shank_pose`, ``subject_model``). Returns per block (columns, subject's
    cylinder kinematics).

    ``reference`` (measured knee (B, T) -> force (B, T)) replaces the blocks' polynomials (adaptive
    sets); by default each tick's phase picks the extension's or the return's polynomial."""
    from protocol.device.loop import simulate_device
    from protocol.device.phases import measured_velocity_deg_s, movement_phase, phase_reference_force_N, return_windows
    config, pneumatics = program.config, program.pneumatics
    n = len(movements)
    T = max(m.n_samples for m in movements)
    knee = np.empty((n, T))
    rod_x = np.empty((n, T))
    rod_v = np.zeros((n, T))
    kins = []
    for b, mov in enumerate(movements):
        kin = cylinder_kinematics(
            program.geometry if geometry is None else geometry, subject_model, mov.knee_flexion_deg, mov.hip_flexion_deg, mov.ankle_dorsiflexion_deg,
            seated_hip_flexion_deg=seated_hip_deg, pose=None if poses is None else poses[b],
        )
        x = kin.rod_position_m
        if np.any(x < 0) or np.any(x > pneumatics.stroke_m):
            raise IsotonicError(
                f"the simulated subject's movement takes the rod to {x.min() * 100:.1f}-{x.max() * 100:.1f} cm, outside the "
                f"cylinder's 0-{pneumatics.stroke_m * 100:.0f} cm stroke; check the geometry TOML"
            )
        L = mov.n_samples
        knee[b, :L], knee[b, L:] = mov.knee_flexion_deg, mov.knee_flexion_deg[-1]
        rod_x[b, :L], rod_x[b, L:] = x, x[-1]
        rod_v[b, :L] = kin.dlength_dknee_m_per_deg * mov.knee_velocity_deg_s
        kins.append(kin)
    coeffs = np.array([b.poly_coeffs for b in blocks], dtype=float)
    return_coeffs = np.array([b.eccentric_coeffs for b in blocks], dtype=float)
    # One sensor-noise stream per block, so a block's noise does not depend on the batch it is in.
    if noise is None:
        noise = _device_noise(config, n) if noise_seeds is None else [np.random.Generator(np.random.PCG64(s)) for s in noise_seeds]
    if reference is None:
        def reference(measured_knee: np.ndarray) -> np.ndarray:
            # The controller's phase on the measured knee selects the extension's or the return's
            # polynomial (protocol.device.phases, the rule the rig's tick loop runs too).
            return phase_reference_force_N(coeffs, return_coeffs, measured_knee,
                                           movement_phase(measured_velocity_deg_s(measured_knee, DEVICE_RATE_HZ), measured_knee))

    run = simulate_device(
        pneumatics, program.controller, reference, rod_x, rod_v, noise, sensors=program.sensors, knee_flexion_deg=knee,
    )
    # Where the controller saw each repetition's return (the phase rule on the measured knee).
    velocity = measured_velocity_deg_s(run.knee_flexion_measured_deg, DEVICE_RATE_HZ)
    phase = movement_phase(velocity, run.knee_flexion_measured_deg)
    out = []
    for b, mov in enumerate(movements):
        L = mov.n_samples
        measured = run.knee_flexion_measured_deg[b, :L]
        cols = {
            "knee_flexion_deg": measured,
            "knee_velocity_deg_s": np.gradient(measured, 1.0 / DEVICE_RATE_HZ),
            "hip_flexion_deg": mov.hip_flexion_deg,
            "ankle_dorsiflexion_deg": mov.ankle_dorsiflexion_deg,
            "rod_position_m": rod_x[b, :L],
            "rod_velocity_m_s": rod_v[b, :L],
            "pressure_a_Pa": run.pressure_a_measured_Pa[b, :L],
            "pressure_b_Pa": run.pressure_b_measured_Pa[b, :L],
            "force_estimated_N": run.force_estimated_N[b, :L],
            "force_sensor_N": run.force_sensor_N[b, :L],
            "force_reference_N": run.force_reference_N[b, :L],
            "valve_a_V": run.valve_a_V[b, :L],
            "valve_b_V": run.valve_b_V[b, :L],
            "force_actual_N": run.force_actual_N[b, :L],
        }
        # Not recorded as columns: where the controller saw each repetition's return (events).
        cols["_returns"] = return_windows(measured, velocity[b, :L], phase[b, :L], mov.rep_end_idx)
        out.append((cols, kins[b]))
    return out


def device_fit_metadata(program: SessionProgram, subject, fit) -> dict[str, Any]:
    """The ``device_fit`` metadata record: the fitted cuff and pivot, and the device's torques per
    newton about hip, knee and ankle on the plan's 0.5 deg knee grid at the fitted mount and the
    subject's seated hip angle (what ``analysis.robustness`` turns force profiles into torques with)."""
    import json

    from protocol.fitting import device_moment_arms

    grid = np.sort(np.asarray(program.plan.sets[0].knee_deg, float))
    arms = device_moment_arms(fit.geometry, subject.body_model, grid, seated_hip_flexion_deg=subject.seated_hip_flexion_deg,
                              ankle_dorsiflexion_deg=program.geometry.ankle_dorsiflexion_deg)
    return {**{k: json.dumps(v) for k, v in fit.to_dict().items()}, "seated_hip_flexion_deg": subject.seated_hip_flexion_deg,
            "ankle_dorsiflexion_deg": program.geometry.ankle_dorsiflexion_deg, "moment_arms": json.dumps(arms)}


@functools.lru_cache(maxsize=8)
def _view_filters(fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The viewing envelope's high-pass and low-pass, designed once per rate (sosfilt does not modify them)."""
    hp = signal.butter(1, VIEW_HIGHPASS_HZ, btype="high", fs=fs_hz, output="sos")
    lp = signal.butter(2, VIEW_ENVELOPE_HZ, btype="low", fs=fs_hz, output="sos")
    return hp, lp


def view_envelope(emg_V: np.ndarray, fs_hz: float, t0_s: float, t_s: np.ndarray) -> np.ndarray:
    """Causal envelope for viewing (see ``VIEW_HIGHPASS_HZ``), sampled at ``t_s``; the rig runs the
    same chain tick by tick (``protocol.session.rig.OnlineEnvelope``)."""
    hp, lp = _view_filters(float(fs_hz))
    env = signal.sosfilt(lp, np.abs(signal.sosfilt(hp, emg_V))) if emg_V.size else emg_V
    idx = np.clip(np.round((t_s - t0_s) * fs_hz).astype(int), 0, max(env.size - 1, 0))
    return env[idx] if env.size else np.zeros_like(t_s)


def _fill_block(block: SimulatedBlock, mov, dev: Optional[dict], resp: BlockResponse, emg_fs_hz: float, envelope: bool = True) -> None:
    spec = block.spec
    t = block.t0_s + mov.t_s
    if dev is not None:
        set_index = np.full(t.size, spec.set_index, dtype=np.int64)
        rep = mov.rep_index.astype(np.int64) if spec.kind == "set" else np.full(t.size, -1, dtype=np.int64)
        block.device = {"t_s": t, **{k: v for k, v in dev.items() if k not in ("force_actual_N", "_returns")}, "set_index": set_index,
                        "rep_index": rep}
    block.ground_truth = {"t_s": t, **resp.ground_truth}
    block.emg_V = resp.emg_V
    block.envelope = {"t_s": t, "envelope_V": view_envelope(resp.emg_V, emg_fs_hz, block.t0_s, t)} if envelope else None
    end = block.t0_s + block.duration_s
    if spec.kind == "mvc":
        block.events.append(dict(t_s=block.t0_s, kind="mvc_start", message="isometric maximal knee extension against the locked device"))
        block.events.append(dict(t_s=end, kind="mvc_end"))
    else:
        common = spec.common
        block.events.append(dict(t_s=block.t0_s, kind=spec.start_kind, **common))
        if spec.kind == "set":
            for r, (a, b) in enumerate(zip(mov.rep_start_idx, mov.rep_end_idx)):
                block.events.append(dict(t_s=float(t[a]), kind="rep_start", rep_index=r, **common))
                block.events.append(dict(t_s=float(t[b - 1]), kind="rep_end", rep_index=r, **common))
            for r, a, b in (dev.get("_returns", []) if dev is not None else []):
                block.events.append(dict(t_s=float(t[a]), kind="return_start", rep_index=r, **common))
                block.events.append(dict(t_s=float(t[b]), kind="return_end", rep_index=r, **common))
        block.events.append(dict(t_s=end, kind=spec.end_kind, **common))
    if spec.rest_after_s > 0:
        block.events.append(dict(t_s=end, kind="rest_start", message=f"{spec.rest_after_s:.1f} s"))
        block.events.append(dict(t_s=block.end_s, kind="rest_end"))


def block_windows(block: SimulatedBlock, emg_fs_hz: float, window_s: float = WINDOW_S):
    """The block as windows of at most ``window_s``: each window carries its stretch of every
    channel and the events up to its last sample; the block's remaining events and its warnings
    come with the last one."""
    events = sorted(block.events, key=lambda e: e["t_s"])
    profiles = sorted(block.adapt_profiles, key=lambda p: p["t_s"])
    timed_logs = sorted(block.logs, key=lambda x: x[0])
    t = block.ground_truth["t_s"]
    n_per = max(1, int(round(window_s * DEVICE_RATE_HZ)))
    emg_per_tick = int(round(emg_fs_hz / DEVICE_RATE_HZ))
    k = kp = kl = 0
    starts = list(range(0, t.size, n_per)) or [0]
    for i, a in enumerate(starts):
        b = min(a + n_per, t.size)
        last = i == len(starts) - 1
        w = Window(emg_t0_s=block.t0_s + a / DEVICE_RATE_HZ, emg_fs_hz=emg_fs_hz)
        while k < len(events) and (last or (b > a and events[k]["t_s"] <= t[b - 1] + 1e-9)):
            w.events.append(events[k])
            k += 1
        while kp < len(profiles) and (last or (b > a and profiles[kp]["t_s"] <= t[b - 1] + 1e-9)):
            w.adapt_profiles.append(profiles[kp])
            kp += 1
        while kl < len(timed_logs) and (last or (b > a and timed_logs[kl][0] <= t[b - 1] + 1e-9)):
            w.logs.append(timed_logs[kl])
            kl += 1
        if b > a:
            if block.device is not None:
                w.device = {c: v[a:b] for c, v in block.device.items()}
            w.ground_truth = {c: v[a:b] for c, v in block.ground_truth.items()}
            if block.envelope is not None:
                w.envelope = {c: v[a:b] for c, v in block.envelope.items()}
            w.emg_V = block.emg_V[a * emg_per_tick:b * emg_per_tick]
        if last:
            w.logs += [(block.t0_s + block.duration_s, "warning", m) for m in block.warnings]
        yield (float(t[b - 1]) if b > a else block.t0_s), w


# ----------------------------------------------------------------------------------------------
# The plant


class SimulatedPlant:
    """The simulated device and subject as a plant of the session program
    (:class:`protocol.session.program.Plant`)."""

    backend = "sim"
    device_rate_hz = DEVICE_RATE_HZ

    def __init__(self, config: SessionConfig, progress: Optional[Callable[[str], None]] = None, body: type = None) -> None:
        self.config = config
        self.emg_fs_hz = config.emg_fs_hz
        self.progress = progress  # called with each simulated block's key (the slow part)
        self.body = body  # the subject's class (default SimulatedSubject)
        self.session: Optional[SimulatedSession] = None
        # Longest window handed to the sink (s): WINDOW_S for files and live views; a sink in memory
        # (protocol.virtual) takes whole blocks.
        self.window_s = WINDOW_S
        # Record the viewing-only envelope (files, live views); a session in memory for analysis only need not.
        self.view_envelope = True

    def prepare(self, program: SessionProgram, *, resumed_from: Optional[Path]) -> None:
        self.program = program
        self.session = simulate_session(program, self.progress, self.body, view_envelope=self.view_envelope)

    def excluded_participant(self) -> dict[str, Any]:
        """The participants.tsv row of a subject who got no session (the subject's own columns)."""
        from subjects.cohort import make_subject

        program = getattr(self, "program", None)
        subject = SimulatedSubject.__new__(SimulatedSubject)
        subject.subject = make_subject(self.config.seed, self.config.subject_id, nominal=None if program is None else program.model)
        return SimulatedSubject.participant(subject, self.config)

    def extra_metadata(self) -> dict[str, dict[str, Any]]:
        out = {"subject": self.session.subject.metadata()}
        if self.session.planning is not None:
            out["planning"] = self.session.planning
        fit = getattr(self.session.subject, "device_fit", None)
        if fit is not None:
            out["device_fit"] = device_fit_metadata(self.session.program, self.session.subject, fit)
        return out

    def participant(self) -> dict[str, Any]:
        return self.session.subject.participant(self.config)

    def ground_truth_row(self) -> dict[str, Any]:
        row = getattr(self.session.subject, "ground_truth_row", None)
        return row(self.config) if row is not None else {"participant_id": self.config.subject_label}

    @property
    def session_plan(self):
        """The plan the session ran: the personalised one with ``--planning personalized``."""
        return self.session.plan if self.session is not None else None

    def start_s(self, first: Optional[BlockSpec]) -> float:
        if first is None:
            return self.session.end_s
        keys = [b.key for b in self.session.program.blocks]
        later = set(keys[keys.index(first.key):])  # the first block may be a set skipped as infeasible
        return next((b.t0_s for b in self.session.blocks if b.key in later), self.session.end_s)

    def open_sink(self, path: Path, *, overwrite: bool):
        from sessions.writer import SessionWriter

        return SessionWriter(path, overwrite=overwrite, epoch_ns=0)

    def run(self, blocks: list[BlockSpec], sink, progress: Optional[Callable[[str], None]]) -> PlantOutcome:
        pace = self.config.pace
        simulated = {b.key: b for b in self.session.blocks}
        todo = [simulated[b.key] for b in blocks if b.key in simulated]  # a set skipped as infeasible has none
        t_first = todo[0].t0_s if todo else self.session.end_s
        wall0 = time.monotonic()
        for block in todo:
            for t_end, window in block_windows(block, self.emg_fs_hz, self.window_s):
                if pace > 0:  # hand each window over when the session clock reaches its end
                    delay = (t_end - t_first) / pace - (time.monotonic() - wall0)
                    if delay > 0:
                        time.sleep(delay)
                write_window(sink, window)
        return PlantOutcome(self.session.end_s)

    def close(self) -> None:
        pass
