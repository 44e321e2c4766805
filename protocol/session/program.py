"""The session program, built once and run against a plant (simulated or the rig).

A session is a sequence of *blocks* (:class:`BlockSpec`): practice repetitions, the MVC trial, then
the sets in the randomised order of :mod:`protocol.session.schedule`, with rests between them.
:func:`build_program` derives them from the configuration and the study seed; :func:`run_program`
runs them against a :class:`Plant`:

1. refuses to record over a session unless resuming or overwriting, and takes the session's lock
   (two recordings of one session at once: the second refuses);
2. on ``--resume``: refuses any option whose value differs from what the session's metadata
   recorded (:data:`RECORDED_OPTIONS`, one list that later options join), and continues at the
   first block without its end event, in a *new segment file* (nothing recorded is touched; the
   reader drops the earlier segment's partial block and joins the segments);
3. asks the plant to get ready (the simulated plant simulates the session, the rig opens the
   hardware and runs its pre-flight check: nothing is recorded if it fails);
4. writes the metadata, the plan, the segment's first event, then lets the plant run the
   remaining blocks: each plant hands over :class:`Window` s of at most :data:`WINDOW_S` carrying
   every channel and the raw EMG with its sample rate, which :func:`write_window` records;
5. ends the session (or records the plant's fault) and updates the sidecar and participants.tsv.

The two plants: :class:`protocol.session.simulated.SimulatedPlant` (batched, compiled device
loop; the simulated subject behind one seam) and :class:`protocol.session.rig.RigPlant` (DAQ +
Fastrak, 200 Hz tick loop, watchdog).
"""

from __future__ import annotations

import errno
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Protocol

import numpy as np

from protocol.geometry import DeviceGeometry, load_geometry
from protocol.planning import Plan, check_plan_matches, cylinder_limits, load_plan, plan as make_plan, software_version
from protocol.session.schedule import ProtocolSettings, Schedule, draw_schedule
from subjects.errors import IsotonicError
from subjects.model import DEFAULT_VARIANT, LegModel, load_model

DEVICE_RATE_HZ = 200.0
EMG_RATES_HZ = (2000.0, 8000.0)
SESSION = 1
# Short fixed rests around the MVC trial (s): after practice, and between the MVC and the first set.
PRACTICE_REST_S = 30.0
#: ``--planning``: one nominal plan for everybody, or each session's own after its MVC trial.
PLANNING_MODES = ("nominal", "personalized")
MVC_REST_S = 60.0
#: Longest stretch a plant hands over at once (s): what a crash can lose before it is written, and
#: the latency of a live view.
WINDOW_S = 0.25
#: The lock file of a session being recorded, in the cohort folder (not in the session's own folder,
#: which must hold recordings only): ``DIR/.sub-NN_ses-NN.recording.lock``.
LOCK_NAME = ".{subject}_ses-{session:02d}.recording.lock"
# The online envelope recorded for viewing (Foxglove), causal as a live display must be, the same
# on both plants: 1 Hz high-pass (electrode offset), rectify, 2 Hz 2nd-order Butterworth low-pass.
# The analysis recomputes its own zero-phase envelope from the raw stream.
VIEW_HIGHPASS_HZ = 1.0
VIEW_ENVELOPE_HZ = 2.0


@dataclass(frozen=True)
class SessionConfig:
    """Everything that defines one session.

    Attributes
    ----------
    subject_id : int
        1-based subject number (``sub-NN``).
    seed : int
        The study seed; every random stream of the session derives from it.
    out_dir : Path
        Cohort folder; the session goes to ``out_dir/sub-NN/ses-01/``.
    backend : str
        ``sim`` (simulated plant and subject) or ``hardware``.
    protocol : ProtocolSettings
    emg_fs_hz : float
        Raw EMG rate: 2000 (default) or 8000 Hz (the paper's amplifier); on the rig the board's rate.
    model_path, variant, geometry_path, device_path, plan_path
        Inputs; ``None`` uses the shipped files (and plans with them).
    pace : float
        Simulated sessions only: 0 writes as fast as possible; > 0 writes the recording at that
        multiple of real time (1 = as it would happen), so that a viewer can follow it live.
    rig_path : Path, optional
        Hardware sessions: the rig TOML (channels, tracker, limits).
    muscle, profiles, return_mode
        What the session plans when no ``plan_path`` is given (``--muscle``, ``--profile`` texts of
        :func:`protocol.profiles.parse_profile`, one per set, default TABLE IV's constant forces,
        ``--return``); see :func:`protocol.planning.plan`.
    planning : str
        ``nominal`` (the plan above, the same for everybody) or ``personalized`` (each session plans
        after its MVC trial from what was measured: :mod:`protocol.session.personal`).
    """

    subject_id: int
    seed: int
    out_dir: Path
    backend: str = "sim"
    protocol: ProtocolSettings = ProtocolSettings()
    emg_fs_hz: float = 2000.0
    model_path: Optional[Path] = None
    variant: str = DEFAULT_VARIANT
    geometry_path: Optional[Path] = None
    device_path: Optional[Path] = None
    plan_path: Optional[Path] = None
    pace: float = 0.0
    rig_path: Optional[Path] = None
    #: Simulated subject's body (``subjects.body.BODY_NAMES``), its seat rule and whether it tires.
    body: str = "rajagopal2023"
    support: str = "planner"
    fatigue: bool = True
    muscle: str = "rectus_femoris"
    profiles: tuple[str, ...] = ()
    return_mode: str = "hold"
    planning: str = "nominal"

    def __post_init__(self) -> None:
        if not isinstance(self.subject_id, int) or not 1 <= self.subject_id <= 999:
            raise IsotonicError(f"--subject must be a whole number from 1 to 999, got {self.subject_id!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise IsotonicError(f"--seed must be a non-negative whole number, got {self.seed!r}")
        if self.backend not in ("sim", "hardware"):
            raise IsotonicError(f"--backend must be 'sim' or 'hardware', got {self.backend!r}")
        if self.emg_fs_hz not in EMG_RATES_HZ:
            raise IsotonicError(f"--emg-rate must be 2000 or 8000 Hz, got {self.emg_fs_hz:g}")
        if not (isinstance(self.pace, (int, float)) and 0 <= self.pace < float("inf")):
            raise IsotonicError("--pace must be 0 (as fast as possible) or a positive multiple of real time")
        if self.planning not in PLANNING_MODES:
            raise IsotonicError(f"--planning must be one of {', '.join(PLANNING_MODES)}, got {self.planning!r}")
        if self.planning == "personalized" and self.backend != "sim":
            raise IsotonicError("--planning personalized runs in simulated sessions only for now (the rig plans before the session); "
                                "plan the participant with `isotonic plan --participant FILE --out PLAN` and run with --plan PLAN")
        if self.planning == "personalized" and getattr(self.protocol, "adapt_gain", None) is not None:
            raise IsotonicError("--planning personalized and --adapt do not combine yet (the adaptive sets start from the nominal plan); "
                                "choose one")
        object.__setattr__(self, "profiles", tuple(self.profiles))
        if self.plan_path is not None and (self.muscle != "rectus_femoris" or self.profiles or self.return_mode != "hold"):
            raise IsotonicError("--plan FILE already holds the muscle, the profiles and the return; leave out --muscle, --profile and --return")
        from subjects.body import BODY_NAMES, SUPPORT_RULES

        if self.body not in BODY_NAMES:
            raise IsotonicError(f"--body must be one of {', '.join(BODY_NAMES)}, got {self.body!r}")
        if self.support not in SUPPORT_RULES:
            raise IsotonicError(f"--support must be one of {', '.join(SUPPORT_RULES)}, got {self.support!r}")

        from protocol.work import check_pace

        check_pace(self.pace, self.protocol)

    @property
    def subject_label(self) -> str:
        return f"sub-{self.subject_id:02d}"


# ----------------------------------------------------------------------------------------------
# Blocks


@dataclass(frozen=True)
class BlockSpec:
    """One block of the session, the same for both plants.

    Attributes
    ----------
    kind : str
        ``practice``, ``mvc`` or ``set``.
    key : str
        Identifies the block for resuming: ``practice``, ``mvc`` or the set label.
    set_index, label, method, f5d_N
        The set (``-1``, ``""``, ``""``, 0 for practice and MVC).
    rest_after_s : float
        Rest after the block (s).
    poly_coeffs : tuple of 5 floats, optional
        The plan's force polynomial the device applies (practice: the lowest set's).
    reps : int
        Repetitions (0 for the MVC).
    return_poly_coeffs : tuple of 5 floats, optional
        The polynomial of the return (eccentric phase, ``SetPlan.phase_poly_coeffs("eccentric")``:
        the planned return's, the extension's when held, zeros when released); ``None``: the same as
        ``poly_coeffs``.
    """

    kind: str
    key: str
    set_index: int = -1
    label: str = ""
    method: str = ""
    f5d_N: float = 0.0
    rest_after_s: float = 0.0
    poly_coeffs: Optional[tuple[float, ...]] = None
    reps: int = 0
    return_poly_coeffs: Optional[tuple[float, ...]] = None

    @property
    def eccentric_coeffs(self) -> Optional[tuple[float, ...]]:
        """The return's polynomial (``poly_coeffs`` when none is given)."""
        return self.poly_coeffs if self.return_poly_coeffs is None else self.return_poly_coeffs

    @property
    def start_kind(self) -> str:
        return f"{self.kind}_start" if self.kind != "set" else "set_start"

    @property
    def end_kind(self) -> str:
        return f"{self.kind}_end" if self.kind != "set" else "set_end"

    @property
    def common(self) -> dict[str, Any]:
        """The event fields that name the block's set."""
        return dict(set_index=self.set_index, set_label=self.label, method=self.method, f5d_N=self.f5d_N)


def set_list(the_plan: Plan, settings: ProtocolSettings) -> list[tuple[str, str, float]]:
    """(label, method, f5d) of the sets the schedule shuffles."""
    sets = [(s.label, s.method, s.f5d_N) for s in the_plan.sets]
    if settings.include_benchmark:
        sets += [(b.label, b.method, b.f5d_N) for b in the_plan.benchmark]
    return sets


def session_blocks(the_plan: Plan, schedule: Schedule, settings: ProtocolSettings) -> list[BlockSpec]:
    """Practice (against the lowest set), MVC, then the scheduled sets with their rests."""
    blocks: list[BlockSpec] = []
    if settings.practice_reps:
        low = min(the_plan.sets, key=lambda s: s.f5d_N)
        rest = settings.rest_s if settings.rest_s is not None else PRACTICE_REST_S
        blocks.append(BlockSpec("practice", "practice", rest_after_s=rest, poly_coeffs=tuple(map(float, low.poly_coeffs)),
                                reps=settings.practice_reps,
                                return_poly_coeffs=tuple(map(float, low.phase_poly_coeffs("eccentric")))))
    rest = settings.rest_s if settings.rest_s is not None else MVC_REST_S
    blocks.append(BlockSpec("mvc", "mvc", rest_after_s=rest))
    for s in schedule.sets:
        p = the_plan.by_label(s.label)
        blocks.append(BlockSpec("set", s.label, set_index=s.index, label=s.label, method=s.method, f5d_N=s.f5d_N,
                                rest_after_s=s.rest_after_s, poly_coeffs=tuple(map(float, p.poly_coeffs)),
                                reps=settings.reps_per_set, return_poly_coeffs=tuple(map(float, p.phase_poly_coeffs("eccentric")))))
    return blocks


# ----------------------------------------------------------------------------------------------
# The program


@dataclass(frozen=True)
class SessionProgram:
    """A session built from its configuration, before any plant runs it."""

    config: SessionConfig
    model: LegModel
    geometry: DeviceGeometry
    plan: Plan
    pneumatics: Any
    controller: Any
    sensors: Any
    schedule: Schedule
    blocks: tuple[BlockSpec, ...]

    @property
    def subject_label(self) -> str:
        return self.config.subject_label


def load_inputs(config: SessionConfig) -> tuple[LegModel, DeviceGeometry, Plan, Any, Any, Any]:
    """Nominal model, geometry, plan, pneumatics, controller and sensor parameters of a session."""
    from protocol.device.controller import load_controller_params
    from protocol.device.pneumatics import load_pneumatics
    from protocol.device.sensors import load_sensor_params

    model = load_model(config.model_path, variant=config.variant)
    geometry = load_geometry(config.geometry_path)
    pneumatics = load_pneumatics(config.device_path)
    controller = load_controller_params(config.device_path, pneumatics)
    sensors = load_sensor_params(config.device_path)
    if config.plan_path is not None:
        the_plan = load_plan(config.plan_path)
        check_plan_matches(the_plan, model, geometry)
        from protocol.plan_check import check_plan_forces

        check_plan_forces(the_plan, cylinder_limits(config.device_path), f"plan file {config.plan_path}")
    else:
        from protocol.planning import TABLE_IV_F5D_N
        from protocol.profiles import parse_profile

        profiles = [parse_profile(p) for p in config.profiles] or None
        the_plan = make_plan(model, geometry, cylinder_limits(config.device_path), TABLE_IV_F5D_N, muscle=config.muscle,
                             profiles=profiles, return_mode=config.return_mode)
    return model, geometry, the_plan, pneumatics, controller, sensors


def build_program(config: SessionConfig) -> SessionProgram:
    """Inputs, the schedule from the subject's ``protocol`` stream, and the blocks."""
    from subjects.cohort import subject_streams

    model, geometry, the_plan, pneumatics, controller, sensors = load_inputs(config)
    settings = config.protocol
    streams = subject_streams(config.seed, config.subject_id)
    schedule = draw_schedule(set_list(the_plan, settings), settings, streams["protocol"])
    return SessionProgram(config, model, geometry, the_plan, pneumatics, controller, sensors, schedule,
                          tuple(session_blocks(the_plan, schedule, settings)))


# plan_digest's results by plan identity (a plan is a frozen value): a sweep's virtual subjects
# share one plan object (protocol.virtual), and its canonical JSON costs ~6 ms a session.
_PLAN_DIGESTS: dict[int, tuple[Plan, str]] = {}


def plan_digest(the_plan: Plan) -> str:
    """SHA-256 of the plan's canonical JSON: what ``--plan`` contributes to a session."""
    import hashlib

    hit = _PLAN_DIGESTS.get(id(the_plan))
    if hit is not None and hit[0] is the_plan:
        return hit[1]
    digest = hashlib.sha256(json.dumps(the_plan.to_dict(), sort_keys=True, default=float).encode()).hexdigest()
    if len(_PLAN_DIGESTS) >= 8:  # a few plans at a time (the entries keep their plans alive)
        _PLAN_DIGESTS.clear()
    _PLAN_DIGESTS[id(the_plan)] = (the_plan, digest)
    return digest


def session_metadata(program: SessionProgram, *, backend: str, emg_fs_hz: float, device_rate_hz: float) -> dict[str, dict[str, Any]]:
    """The metadata records every session carries (a plant may add its own)."""
    from subjects.cohort import subject_seed_sequence

    config, schedule = program.config, program.schedule
    seq = subject_seed_sequence(config.seed, config.subject_id)
    return {
        "session": {
            "subject": program.subject_label, "session": f"ses-{SESSION:02d}", "backend": backend,
            "software_version": software_version(), "seed": config.seed,
            "subject_seed_entropy": str(seq.entropy), "subject_seed_spawn_key": list(seq.spawn_key),
            "emg_fs_hz": emg_fs_hz, "device_rate_hz": device_rate_hz,
        },
        "protocol": {
            "set_order": json.dumps(schedule.order), "rest_s": json.dumps(schedule.rests_s),
            "reps_per_set": config.protocol.reps_per_set, "practice_reps": config.protocol.practice_reps,
            "settings": json.dumps(config.protocol.to_dict()),
            "benchmark_placement": "shuffled with the proposed sets (protocol.session.schedule)",
            "plan_sha256": plan_digest(program.plan),
            "muscle": program.plan.muscle, "return_mode": program.plan.return_mode,
            "profiles": json.dumps([s.profile for s in program.plan.sets]), "planning": config.planning,
        },
        "model": {
            "nominal_model": json.dumps(program.model.to_dict()), "geometry": json.dumps(program.geometry.to_dict()),
            "pneumatics": json.dumps(program.pneumatics.to_dict()),
        },
        **_adapt_metadata(program),
        # The simulated subject's own body, seat rule and fatigue (simulated sessions only).
        **({"body": {"body": config.body, "support": config.support, "fatigue": bool(config.fatigue)}} if backend == "sim" else {}),
    }


def _adapt_metadata(program: SessionProgram) -> dict[str, dict[str, Any]]:
    """The ``adapt`` record of an adaptive session (none for the paper's open-loop protocol)."""
    if program.config.protocol.adapt_gain is None:
        return {}
    from protocol.session.adapt import adapt_metadata

    return {"adapt": adapt_metadata(program)}


# ----------------------------------------------------------------------------------------------
# Resuming: what must match the recording


@dataclass(frozen=True)
class RecordedOption:
    """An option whose value a session records, and which a resumption must repeat."""

    option: str  # as the user typed it, e.g. "--reps"
    section: str  # metadata record
    key: str  # field of that record
    # what this run would record: (program, session metadata of this run) -> value
    value: Callable[[SessionProgram, dict[str, dict[str, Any]]], Any]


def _meta(section: str, key: str) -> Callable[[SessionProgram, dict[str, dict[str, Any]]], Any]:
    return lambda program, meta: meta[section][key]


def _setting(name: str) -> Callable[[SessionProgram, dict[str, dict[str, Any]]], Any]:
    return lambda program, meta: program.config.protocol.to_dict()[name]


#: Every option a session records; a later option that changes a session joins this list.
RECORDED_OPTIONS: list[RecordedOption] = [
    RecordedOption("--backend", "session", "backend", _meta("session", "backend")),
    RecordedOption("--seed", "session", "seed", _meta("session", "seed")),
    RecordedOption("--emg-rate", "session", "emg_fs_hz", _meta("session", "emg_fs_hz")),
    RecordedOption("--reps", "protocol", "reps_per_set", _meta("protocol", "reps_per_set")),
    RecordedOption("--practice", "protocol", "practice_reps", _meta("protocol", "practice_reps")),
    RecordedOption("--rest-s", "protocol", "settings.rest_s", _setting("rest_s")),
    RecordedOption("--no-benchmark", "protocol", "settings.include_benchmark", _setting("include_benchmark")),
    RecordedOption("--plan", "protocol", "plan_sha256", _meta("protocol", "plan_sha256")),
    RecordedOption("--muscle", "protocol", "muscle", _meta("protocol", "muscle")),
    RecordedOption("--profile", "protocol", "profiles", _meta("protocol", "profiles")),
    RecordedOption("--return", "protocol", "return_mode", _meta("protocol", "return_mode")),
    RecordedOption("--planning", "protocol", "planning", _meta("protocol", "planning")),
    RecordedOption("--model/--variant", "model", "nominal_model", _meta("model", "nominal_model")),
    RecordedOption("--geometry", "model", "geometry", _meta("model", "geometry")),
    RecordedOption("--device", "model", "pneumatics", _meta("model", "pneumatics")),
    RecordedOption("--adapt/--adapt-gain", "protocol", "settings.adapt_gain", _setting("adapt_gain")),
    RecordedOption("--adapt-emg-model", "adapt", "settings.emg_model", lambda program, meta: program.config.protocol.adapt_emg_model),
    RecordedOption("--body", "body", "body", lambda program, meta: program.config.body),
    RecordedOption("--support", "body", "support", lambda program, meta: program.config.support),
    RecordedOption("--fatigue", "body", "fatigue", lambda program, meta: bool(program.config.fatigue)),
]


def _canonical(value: Any) -> Any:
    """A recorded value and a value about to be recorded, comparable (metadata stores strings, JSON
    inside strings, numbers as text)."""
    for _ in range(3):
        if isinstance(value, str):
            try:
                value = json.loads(value)
                continue
            except ValueError:
                return value
        break
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, dict):
        return {k: _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    return value


def _recorded_value(recorded: dict[str, dict[str, Any]], section: str, key: str) -> tuple[bool, Any]:
    record = recorded.get(section, {})
    head, _, rest = key.partition(".")
    if head not in record:
        return False, None
    value = record[head]
    if rest:
        value = _canonical(value)
        if not isinstance(value, dict) or rest not in value:
            return False, None
        value = value[rest]
    return True, value


def mismatched_options(program: SessionProgram, this_run: dict[str, dict[str, Any]], recorded: dict[str, dict[str, Any]]) -> list[str]:
    """The options of :data:`RECORDED_OPTIONS` whose value differs from the recording's, each as
    ``--option (recorded R, now N)``; options the recording lacks are not compared."""
    out = []
    for opt in RECORDED_OPTIONS:
        found, was = _recorded_value(recorded, opt.section, opt.key)
        if not found:
            continue
        now = opt.value(program, this_run)
        if _canonical(was) != _canonical(now):
            out.append(f"{opt.option} (recorded {_shown(was)}, now {_shown(now)})")
    return out


def _shown(value: Any) -> str:
    """A recorded option's value as a user typed it: whole numbers without ``.0`` (``--seed 4``,
    not 4.0: the comparison makes every number a float), long values cut at 40 characters."""
    def whole(v: Any) -> Any:
        if isinstance(v, float) and v.is_integer():
            return int(v)
        if isinstance(v, dict):
            return {k: whole(x) for k, x in v.items()}
        if isinstance(v, list):
            return [whole(x) for x in v]
        return v

    text = json.dumps(whole(_canonical(value)))
    return text[:40] + "..." if len(text) > 43 else text


@dataclass(frozen=True)
class RecordedProgress:
    """What a session on disk already holds."""

    done: frozenset[str]  # keys of blocks with their end event
    ended: bool
    metadata: dict[str, dict[str, Any]]


def recorded_progress(root: Path, subject_id: int) -> RecordedProgress:
    """Keys of completed blocks, whether the session ended, and its metadata."""
    from sessions.layout import session_dir
    from sessions.reader import read_session

    session = read_session(session_dir(root, subject_id, SESSION), allow_truncated=True)
    ev = session.events
    done: set[str] = set()
    ended = False
    if len(ev):
        ends = {"practice_end": "practice", "mvc_end": "mvc"}
        for k, label in zip(ev["kind"].tolist(), ev["set_label"].tolist()):
            if k in ends:
                done.add(ends[k])
            elif k == "set_end":
                done.add(label)
        ended = "session_end" in ev["kind"].tolist()
    # Sets a personalised plan skipped as infeasible (protocol.session.personal) are done: they never run.
    skipped = _canonical((session.metadata.get("planning") or {}).get("skipped_sets") or "[]")
    done.update(d["set"] for d in skipped if isinstance(d, dict) and "set" in d)
    return RecordedProgress(frozenset(done), ended, dict(session.metadata))


def prepare_output(config: SessionConfig, *, resume: bool, overwrite: bool) -> tuple[Path, list[Path]]:
    """Create the cohort folder and return it with the session's existing segments; refuse to
    record over an existing session unless resuming or overwriting."""
    from sessions.layout import session_dir, session_segments

    if resume and overwrite:
        raise IsotonicError("--resume and --overwrite exclude each other: resume keeps what was recorded, overwrite discards it")
    root = Path(config.out_dir)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IsotonicError(f"cannot create the output folder {root}: {exc.strerror or exc}") from None
    folder = session_dir(root, config.subject_id, SESSION)
    existing = session_segments(folder) if folder.is_dir() and any(folder.glob("*.mcap")) else []
    if existing and not (resume or overwrite):
        raise IsotonicError(f"{existing[0]} already exists; pass --resume to continue it or --overwrite to discard it")
    return root, existing


class SessionLock:
    """An exclusive lock on one session while it is being recorded (``flock`` on a file in the
    cohort folder; released by the kernel when the process dies, so a killed run leaves no stale
    lock)."""

    def __init__(self, root: Path, subject_label: str) -> None:
        self.path = Path(root) / LOCK_NAME.format(subject=subject_label, session=SESSION)
        self.subject_label = subject_label
        self._fd: Optional[int] = None

    def __enter__(self) -> "SessionLock":
        import fcntl

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise IsotonicError(f"cannot create the lock file {self.path}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise IsotonicError(
                    f"{self.subject_label} is being recorded by another run right now (lock {self.path}); wait for it to "
                    "finish, or stop it, then resume"
                ) from None
            raise
        self._fd = fd
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the flock
            self._fd = None


# ----------------------------------------------------------------------------------------------
# Plants and windows


@dataclass
class Window:
    """What a plant hands over at once: at most :data:`WINDOW_S` of every channel.

    ``device``, ``ground_truth`` (simulated sessions), ``envelope``: columns at the device rate,
    ``None`` when the window has none; ``emg_V`` raw EMG from ``emg_t0_s`` at ``emg_fs_hz``;
    ``events`` (keyword dicts of ``write_event``) and ``logs`` ((t_s, level, message)) of the window.
    """

    device: Optional[dict[str, np.ndarray]] = None
    ground_truth: Optional[dict[str, np.ndarray]] = None
    envelope: Optional[dict[str, np.ndarray]] = None
    emg_t0_s: float = 0.0
    emg_fs_hz: float = 0.0
    emg_V: Optional[np.ndarray] = None
    events: list[dict[str, Any]] = field(default_factory=list)
    logs: list[tuple[float, str, str]] = field(default_factory=list)
    #: Adaptive sets: the profiles of the repetitions that start in the window (keyword dicts of
    #: ``write_adapt_profile``).
    adapt_profiles: list[dict[str, Any]] = field(default_factory=list)


def write_window(sink, window: Window, log_name: str = "isotonic") -> None:
    """Record a window through ``sink`` (a :class:`sessions.writer.SessionWriter`, or an object
    with its methods): events first, then the sampled channels, then the log lines. The online
    envelope is recorded as the device state's ``emg_envelope_V`` (recording format 3), so it
    must be sampled at the device ticks (NaN when the plant has none)."""
    for e in window.events:
        sink.write_event(**e)
    for p in window.adapt_profiles:
        sink.write_adapt_profile(**p)
    if window.device is not None and len(window.device["t_s"]):
        t = window.device["t_s"]
        env = window.envelope
        if env is None:
            envelope_V = np.full(len(t), np.nan)
        elif len(env["t_s"]) == len(t) and np.array_equal(env["t_s"], t):
            envelope_V = env["envelope_V"]
        else:
            raise ValueError("the window's envelope is not sampled at its device ticks")
        sink.write_device_states({**window.device, "emg_envelope_V": envelope_V})
    if window.ground_truth is not None and len(window.ground_truth["t_s"]):
        sink.write_ground_truth(window.ground_truth)
    if window.emg_V is not None and window.emg_V.size:
        sink.write_emg(window.emg_t0_s, window.emg_fs_hz, window.emg_V)
    for t_s, level, message in window.logs:
        sink.write_log(t_s, level, message, name=log_name)


@dataclass
class PlantOutcome:
    """How a plant's run ended: the session clock at the end, and a fault (None: completed)."""

    end_s: float
    fault: Any = None
    error: Optional[BaseException] = None
    summary: dict[str, Any] = field(default_factory=dict)


class Plant(Protocol):
    """What the program needs from a plant."""

    backend: str
    #: The raw EMG's rate and the device rate this plant records (Hz).
    emg_fs_hz: float
    device_rate_hz: float

    def prepare(self, program: SessionProgram, *, resumed_from: Optional[Path]) -> None:
        """Get ready to run (simulate, open and check the hardware); raise IsotonicError to refuse
        before anything is recorded. ``resumed_from`` is the session folder when resuming."""

    def extra_metadata(self) -> dict[str, dict[str, Any]]:
        """Metadata records beyond :func:`session_metadata` (e.g. ``subject``, ``hardware``)."""

    def participant(self) -> dict[str, Any]:
        """The participants.tsv row."""

    def start_s(self, first: Optional[BlockSpec]) -> float:
        """Session clock at the segment's start."""

    def open_sink(self, path: Path, *, overwrite: bool):
        """The writer for the segment (``SessionWriter`` methods, and ``close()``)."""

    def run(self, blocks: list[BlockSpec], sink, progress: Optional[Callable[[str], None]]) -> PlantOutcome:
        """Run the blocks, handing over windows (:func:`write_window`) and the block events."""

    def close(self) -> None:
        """Release what :meth:`prepare` opened."""


def run_program(
    program: SessionProgram,
    plant: Plant,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: Optional[Callable[[str], None]] = None,
    live: Any = None,
) -> dict[str, Any]:
    """Run a session program against a plant and record it (see the module doc).

    ``live``: a :class:`sessions.live.LiveView`; every message recorded is also streamed to it (the
    file stays the reference: what the writer refuses is not streamed). It only watches: nothing a
    client sends reaches the session.

    Returns
    -------
    dict
        ``subject``, ``path``, ``status`` (``recorded``, ``resumed``, ``already complete``),
        ``set_order``, ``duration_s`` (session clock at the end, s), ``first_block``, plus what the
        plant's outcome adds (e.g. ``timing``).

    Raises
    ------
    IsotonicError
        An existing session without ``resume``/``overwrite``, a session being recorded by another
        run, a resumption with options that differ from the recording's (named), a plant that
        refuses to start.
    """
    from sessions.layout import next_segment, segment_path, session_dir, sidecar_path, upsert_participants, write_sidecar

    config = program.config
    root, existing = prepare_output(config, resume=resume, overwrite=overwrite)
    folder = session_dir(root, config.subject_id, SESSION)
    with SessionLock(root, program.subject_label):
        if resume:  # what was recorded may have changed while we waited for the lock
            root, existing = prepare_output(config, resume=resume, overwrite=overwrite)
        metadata = session_metadata(program, backend=plant.backend, emg_fs_hz=plant.emg_fs_hz, device_rate_hz=plant.device_rate_hz)
        resumed = bool(resume and existing)
        from_block = 0
        if resumed:
            recorded = recorded_progress(root, config.subject_id)
            differ = mismatched_options(program, metadata, recorded.metadata)
            was_order = _canonical(recorded.metadata.get("protocol", {}).get("set_order"))
            if not differ and was_order is not None and was_order != list(program.schedule.order):
                differ = [f"the set order (recorded {was_order}, now {program.schedule.order})"]
            if recorded.ended:
                if differ:
                    # Saying "already complete" would let the user believe these options were used.
                    raise IsotonicError(
                        f"{program.subject_label} is already complete, recorded with other options: " + "; ".join(differ)
                        + ". Pass --overwrite to record it again with these, or leave them out to keep the recording"
                    )
                return {"subject": program.subject_label, "path": str(existing[-1]), "status": "already complete",
                        "segments": len(existing)}
            if differ:
                raise IsotonicError(
                    f"cannot resume {program.subject_label}: these options differ from the recorded session: "
                    + "; ".join(differ) + ". Resume with the options of the first run"
                )
            from_block = next((i for i, b in enumerate(program.blocks) if b.key not in recorded.done), len(program.blocks))
        remaining = list(program.blocks[from_block:])
        first_key = remaining[0].key if remaining else "session_end"
        plant.prepare(program, resumed_from=folder if resumed else None)
        try:
            if resumed:
                path = next_segment(root, config.subject_id, SESSION, resume=True)
            else:
                for p in existing if overwrite else []:
                    p.unlink()
                path = segment_path(root, config.subject_id, SESSION, 1)
            t_start = plant.start_s(remaining[0] if remaining else None)
            sink = plant.open_sink(path, overwrite=overwrite and not resumed)
            if live is not None:
                sink = live.tee(sink)
            try:
                metadata.update(plant.extra_metadata())
                for name, values in metadata.items():
                    sink.add_metadata(name, values)
                sink.add_metadata("segment", {"resumed": resumed, "first_block": first_key})
                # The plan the session runs: a plant that plans during the session (--planning
                # personalized) says which; the nominal one is kept beside it.
                ran = getattr(plant, "session_plan", None)
                sink.add_attachment("plan.json", json.dumps((ran or program.plan).to_dict()).encode(), "application/json")
                if ran is not None and ran is not program.plan:
                    sink.add_attachment("nominal_plan.json", json.dumps(program.plan.to_dict()).encode(), "application/json")
                if resumed:
                    sink.write_event(t_start, "resume", message=f"resumed at {first_key}")
                    sink.write_log(t_start, "warning", f"session resumed at {first_key}; earlier blocks are in earlier segments")
                else:
                    sink.write_event(t_start, "session_start", message=f"{program.subject_label} seed {config.seed}")
                    sink.write_log(t_start, "info", f"session start: set order {program.schedule.order}")
                outcome = plant.run(remaining, sink, progress)
                if outcome.fault is None and outcome.error is None:
                    sink.write_event(outcome.end_s, "session_end")
                    sink.write_log(outcome.end_s, "info", "session end")
            finally:
                sink.close()
        finally:
            plant.close()
    if outcome.fault is not None or outcome.error is not None:
        return {"subject": program.subject_label, "path": str(path), "status": "stopped", "outcome": outcome}
    write_sidecar(sidecar_path(root, config.subject_id, SESSION), {
        **metadata["session"], "protocol": metadata["protocol"], "duration_s": outcome.end_s,
    })
    upsert_participants(root, [plant.participant()])
    truth = getattr(plant, "ground_truth_row", None)  # simulated subjects' hidden parameters, apart
    if truth is not None:
        from sessions.layout import GROUND_TRUTH_FILE

        upsert_participants(root, [truth()], GROUND_TRUTH_FILE)
    return {
        "subject": program.subject_label,
        "path": str(path),
        "status": "resumed" if resumed else "recorded",
        "set_order": program.schedule.order,
        "duration_s": outcome.end_s,
        "first_block": first_key,
        **outcome.summary,
    }
