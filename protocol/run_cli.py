"""``isotonic run`` (one session) and ``isotonic cohort`` (a simulated cohort in parallel)."""

from __future__ import annotations

import contextlib
import multiprocessing
import queue
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from subjects.errors import IsotonicError
from subjects.fields import Quantity, choice_option, path_option
from subjects.model import DEFAULT_VARIANT
from protocol.session.schedule import ProtocolSettings

# The session program (scipy, the simulators) is imported where it is used, so that `isotonic --help` starts fast.
if TYPE_CHECKING:
    from protocol.session.program import SessionConfig

# A study seed: numpy's SeedSequence takes any non-negative integer; 64 bits are plenty.
_SEED = Quantity("", 0, 2**64 - 1, integer=True)

# Options that `run` and `cohort` share (an OptionInfo is plain metadata, safe to reuse).
_REPS = Quantity("", 1, 100, integer=True).option(10, "--reps", help="Repetitions per set (the paper: 10); fewer for a quick look.")
_REST = Quantity("s", 0.0, 1800.0).option(None, "--rest-s", help="Rest between sets in seconds (default: drawn from 2-3 min as in the paper).")
_PRACTICE = Quantity("", 0, 20, integer=True).option(3, "--practice", help="Practice repetitions before the MVC trial.")
_MODEL = path_option(None, "--model", help="Nominal model TOML the device plans with.")
_EMG_RATE = Quantity("Hz", 2000.0, 8000.0).option(2000.0, "--emg-rate", help="Raw EMG rate, Hz: 2000 or 8000 (the paper's amplifier).")
_PLAN = path_option(None, "--plan", help="Plan file from `isotonic plan --out` (default: plan now).")
_VARIANT = typer.Option(DEFAULT_VARIANT, "--variant", help="Model variant: corrected or printed.")
_GEOMETRY = path_option(None, "--geometry", help="Device geometry TOML.")
_DEVICE = path_option(None, "--device", help="Pneumatics/sensors/controller TOML.")
# What the session plans without --plan (protocol.planning.plan), and how (protocol.session.personal).
_MUSCLE = typer.Option("rectus_femoris", "--muscle", help="Target muscle (TABLE I name, as `isotonic model moment-arms --json`); the simulated EMG electrode sits on it.")
_PROFILE = typer.Option(None, "--profile", help="Desired force per set, repeatable: constant:F, ramp:F1@A1,F2@A2 or table:FILE (default: TABLE IV's five constant forces).")
_RETURN = typer.Option("hold", "--return", help="The return movement (45 -> 90 deg): planned, hold (the extension's force) or release.")
_PLANNING = typer.Option("nominal", "--planning", help="nominal (one plan for everybody) or personalized (each session plans after its MVC trial from what was measured).")
_ADAPT = typer.Option(False, "--adapt", help="Adaptive sets: after each repetition the proposed sets correct their force profile "
                      "from the EMG (iterative learning control; off: the paper's open-loop protocol).")
_ADAPT_GAIN = Quantity(unit="", low=0.0, high=2.0, low_open=True, high_open=True, what="learning gain").option(
    None, "--adapt-gain", help="Learning gain of --adapt (default 0.5).")
#: The learning gain of ``--adapt`` without ``--adapt-gain`` (protocol.adaptive.AdaptSettings).
DEFAULT_ADAPT_GAIN = 0.5
_ADAPT_EMG_MODEL = choice_option(
    "proportional", ("proportional", "hill"), "--adapt-emg-model",
    help="What --adapt takes the EMG for: proportional (the target's force is proportional to its envelope at every angle) or "
         "hill (the envelope times a nominal Hill model's force-length and force-velocity at the measured knee velocity).")


def adapt_emg_model_option(adapt: bool, adapt_emg_model: str) -> str:
    """The session's ``adapt_emg_model`` from ``--adapt`` and ``--adapt-emg-model``."""
    if adapt_emg_model != "proportional" and not adapt:
        raise IsotonicError("--adapt-emg-model is an assumption of --adapt; add --adapt, or leave --adapt-emg-model out")
    return adapt_emg_model


def adapt_gain_option(adapt: bool, adapt_gain: Optional[float]) -> Optional[float]:
    """The session's ``adapt_gain`` from ``--adapt`` and ``--adapt-gain`` (None: open loop)."""
    if adapt_gain is not None and not adapt:
        raise IsotonicError("--adapt-gain is the learning gain of --adapt; add --adapt, or leave --adapt-gain out")
    if not adapt:
        return None
    return DEFAULT_ADAPT_GAIN if adapt_gain is None else float(adapt_gain)
_BODY = typer.Option("rajagopal2023", "--body", help="Simulated subject's own body: rajagopal2023 (40 OpenSim muscles) or nine-muscle (the perturbed planner model). The planner always plans with the nominal nine-muscle model.")
_SUPPORT = typer.Option("planner", "--support", help="How the seat carries the simulated subject's thigh: planner (the geometry TOML's rule), contact (it only pushes, up to what is pressed into it) or none (eq. 3 literally).")
_FATIGUE = typer.Option("on", "--fatigue", help="Simulated muscles tire (on) or not (off).")
_LIVE_PORT = Quantity(low=0, high=65535, integer=True).option(8765, "--live-port", help="TCP port of the live view (0: any free port).")


def _fatigue_flag(value: str) -> bool:
    if value not in ("on", "off"):
        raise IsotonicError(f"--fatigue must be on or off, got {value!r}")
    return value == "on"


def _config(subject: int, seed: int, out: Path, backend: str, reps: int, rest_s: Optional[float], practice: int, emg_rate: float,
            model: Optional[Path], variant: str, geometry: Optional[Path], device: Optional[Path], plan_file: Optional[Path],
            no_benchmark: bool, pace: float, rig: Optional[Path] = None, *, body: str = "rajagopal2023", support: str = "planner",
            fatigue: str = "on", adapt_gain: Optional[float] = None, muscle: str = "rectus_femoris", profiles: Optional[list[str]] = None,
            return_mode: str = "hold", planning: str = "nominal", adapt_emg_model: str = "proportional") -> "SessionConfig":
    from protocol.session.program import SessionConfig

    return SessionConfig(
        subject_id=subject, seed=seed, out_dir=out, backend=backend,
        protocol=ProtocolSettings(reps_per_set=reps, practice_reps=practice, rest_s=rest_s, include_benchmark=not no_benchmark,
                                  adapt_gain=adapt_gain, adapt_emg_model=adapt_emg_model),
        emg_fs_hz=emg_rate, model_path=model, variant=variant, geometry_path=geometry, device_path=device, plan_path=plan_file, pace=pace, rig_path=rig,
        body=body, support=support, fatigue=_fatigue_flag(fatigue),
        muscle=muscle, profiles=tuple(profiles or ()), return_mode=return_mode, planning=planning,
    )


def run_command(
    subject: int = Quantity("", 1, 999, integer=True).option(..., "--subject", help="Subject number (1-based): the session is written to DIR/sub-NN/ses-01/."),
    seed: int = _SEED.option(..., "--seed", help="Study seed: the same seed gives the same subject and the same bytes."),
    out: Path = path_option(..., "--out", kind="dir", help="Cohort folder to write into."),
    backend: str = choice_option("sim", ("sim", "hardware"), "--backend", help="sim (simulated device and subject) or hardware (the rig in --rig)."),
    reps: int = _REPS,
    rest_s: Optional[float] = _REST,
    practice: int = _PRACTICE,
    emg_rate: float = _EMG_RATE,
    resume: bool = typer.Option(False, "--resume", help="Continue a killed session at its first incomplete set, in a new segment file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Discard an existing recording of this session."),
    plan_file: Optional[Path] = _PLAN,
    model: Optional[Path] = _MODEL,
    variant: str = _VARIANT,
    geometry: Optional[Path] = _GEOMETRY,
    device: Optional[Path] = _DEVICE,
    no_benchmark: bool = typer.Option(False, "--no-benchmark", help="Leave out the constant-torque benchmark sets."),
    pace: float = Quantity("", 0.0, 1000.0).option(0.0, "--pace", help="Simulation only: write at this multiple of real time (0 = as fast as possible), to watch live; a session lasting over an hour is refused."),
    rig: Optional[Path] = path_option(None, "--rig", help="Hardware only: rig TOML (channels, tracker port, limits)."),
    muscle: str = _MUSCLE,
    profile: Optional[list[str]] = _PROFILE,
    return_mode: str = _RETURN,
    planning: str = _PLANNING,
    adapt: bool = _ADAPT,
    adapt_gain: Optional[float] = _ADAPT_GAIN,
    adapt_emg_model: str = _ADAPT_EMG_MODEL,
    body: str = _BODY,
    support: str = _SUPPORT,
    fatigue: str = _FATIGUE,
    live: bool = typer.Option(False, "--live", help="Stream the channels as they are recorded to a Foxglove WebSocket server (simulated sessions then run at --pace 1 unless told otherwise)."),
    live_port: int = _LIVE_PORT,
    live_host: str = typer.Option("127.0.0.1", "--live-host", help="Interface the live view listens on; anything but this machine (127.0.0.1) warns: whoever reaches it can watch."),
) -> None:
    """Run one subject through the protocol and record it to MCAP.

    Practice, an MVC trial, then the five sets of TABLE IV and the two constant-torque benchmark
    sets in a randomised order, 10 repetitions each from 90 to 45 degrees, with 2-3 min rests.

    Examples:

      isotonic run --subject 1 --seed 7 --out study

      isotonic run --subject 1 --seed 7 --out quick --reps 2 --rest-s 0

      isotonic run --subject 1 --seed 7 --out study --resume

      isotonic run --subject 1 --seed 7 --out study --live   # then Foxglove: open connection, ws://127.0.0.1:8765
    """
    if rig is not None and backend != "hardware":
        raise IsotonicError("--rig is for --backend hardware")
    if (live_port != 8765 or live_host != "127.0.0.1") and not live:
        raise IsotonicError("--live-port and --live-host go with --live")
    if live and backend == "sim" and pace == 0:
        pace = 1.0  # a live view of a simulation that writes as fast as it can shows nothing
    config = _config(subject, seed, out, backend, reps, rest_s, practice, emg_rate, model, variant, geometry, device, plan_file, no_benchmark, pace, rig,
                     body=body, support=support, fatigue=fatigue, adapt_gain=adapt_gain_option(adapt, adapt_gain), muscle=muscle, profiles=profile,
                     return_mode=return_mode, planning=planning, adapt_emg_model=adapt_emg_model_option(adapt, adapt_emg_model))
    from protocol.session.run import run_session

    console = Console(stderr=True)
    with contextlib.ExitStack() as stack:
        view = None
        if live:
            from sessions.live import open_live_view

            view = stack.enter_context(open_live_view(live_host, live_port))
            console.print(f"live view: Foxglove -> Open connection -> Foxglove WebSocket -> {view.url}")
        if backend == "hardware":
            summary = run_session(config, resume=resume, overwrite=overwrite, live=view, progress=lambda key: console.print(f"finished {key}"))
        else:
            with console.status(f"simulating sub-{subject:02d}") as status:
                summary = run_session(config, resume=resume, overwrite=overwrite, live=view,
                                      progress=lambda key: status.update(f"simulated {key}"))
    Console().print(f"[bold]{summary['subject']}[/bold] {summary['status']}: {summary['path']}")
    if "set_order" in summary:
        Console().print(f"set order: {', '.join(summary['set_order'])}; session {summary['duration_s'] / 60:.1f} min")


# A worker's progress queue and stop flag, given at the worker's start (multiprocessing objects
# travel to a spawned process only then).
_WORKER: dict[str, Any] = {}


def _init_worker(updates, stop) -> None:
    import signal

    def interrupt(signum, frame):
        # The first Ctrl-C interrupts the session being recorded (its file closes cleanly); this
        # worker then starts no other. A second one (the terminal's and the cohort's both reach a
        # worker) must not interrupt the closing of the file, nor an idle worker its pool.
        first = not _WORKER["interrupted"]
        _WORKER["interrupted"] = True
        if first and _WORKER["busy"]:
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, interrupt)
    _WORKER.update(updates=updates, stop=stop, interrupted=False, busy=False)
    from subjects.allocator import keep_freed_memory

    keep_freed_memory()  # a spawned worker's own (a forked one inherits its parent's): subjects.allocator


def _cohort_worker(config: "SessionConfig", overwrite: bool, resume: bool, after: Optional[Callable] = None) -> dict[str, Any]:
    from protocol.session.run import run_session

    updates, stop = _WORKER.get("updates"), _WORKER.get("stop")
    if _WORKER.get("interrupted") or (stop is not None and stop.is_set()):  # Ctrl-C came before this subject started
        return {"subject": f"sub-{config.subject_id:02d}", "status": "not started"}

    def progress(key: str) -> None:
        if updates is not None:
            updates.put((config.subject_id, key))

    _WORKER["busy"] = True
    try:
        result = run_or_exclude(config, overwrite=overwrite, resume=resume, progress=progress)
    finally:
        _WORKER["busy"] = False
    return _after_session(after, config, result)


def _after_session(after: Optional[Callable], config: "SessionConfig", result: dict[str, Any]) -> dict[str, Any]:
    """``result`` with ``after(config, result)`` under ``"after"`` for a session that is complete
    on disk (recorded, resumed or already complete), run in the process that recorded it."""
    if after is not None and result.get("status") in ("recorded", "resumed", "already complete"):
        result = {**result, "after": after(config, result)}
    return result


def run_or_exclude(config: "SessionConfig", **kw: Any) -> dict[str, Any]:
    """:func:`protocol.session.run.run_session`, except that a subject the device cannot be fitted to
    (already recorded in participants.tsv with its ``excluded_reason``) is returned as ``excluded``
    so that the cohort goes on with the others."""
    from protocol.fitting import DeviceFitError
    from protocol.session.personal import NoFeasibleSetError
    from protocol.session.run import run_session

    try:
        return run_session(config, **kw)
    except (DeviceFitError, NoFeasibleSetError) as exc:  # no session: participants.tsv says why
        return {"subject": f"sub-{config.subject_id:02d}", "status": "excluded", "reason": str(exc)}


#: After Ctrl-C, how long the cohort waits for its workers to close the files they write (s).
INTERRUPT_GRACE_S = 1.5


def run_cohort(configs: list["SessionConfig"], jobs: int, *, overwrite: bool = False, resume: bool = False, show_progress: bool = True,
               after: Optional[Callable] = None) -> list[dict[str, Any]]:
    """Run many sessions in ``jobs`` processes; results in subject order.

    ``after(config, result)``, a picklable callable (a module-level function or a ``partial`` of
    one), runs right after each complete session in the process that recorded it, its value under
    the result's ``"after"`` key: ``isotonic study`` analyses each session there, while its file is
    in the page cache and the worker's imports are warm, instead of in fresh processes afterwards.

    Every subject's streams derive from (seed, subject id) alone, so the files are identical
    whatever ``jobs`` is and whichever subject finishes first.

    Ctrl-C (SIGINT) stops the cohort promptly: no further subject starts, the running sessions are
    interrupted (a session being written closes its file cleanly, without its end: ``--resume``
    continues it), and what was recorded is printed before ``KeyboardInterrupt`` propagates.
    """
    # Imported here, not only in the workers: forked workers then start with the session program,
    # the simulators and scipy already imported.
    import protocol.session.run  # noqa: F401

    if jobs < 1:
        raise IsotonicError("--jobs must be at least 1")
    results: dict[int, dict[str, Any]] = {}
    blocks_per_subject = _blocks_per_subject(configs[0]) if configs else 1
    # Redrawn by this function (auto_refresh off): a refresh thread would linger after the cohort
    # and keep what runs next here (the study's report) from forking its workers.
    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), disable=not show_progress,
                        transient=False, auto_refresh=False)
    # The workers start before anything else: they may then be forked (subjects.workers), which
    # saves each a second of imports.
    pool = _start_pool(configs, jobs, overwrite, resume, after) if jobs > 1 else None
    try:
        with progress:
            total = progress.add_task("cohort", total=len(configs) * blocks_per_subject)
            tasks = {c.subject_id: progress.add_task(f"sub-{c.subject_id:02d}", total=blocks_per_subject) for c in configs}
            if jobs == 1:
                for c in configs:
                    def cb(key: str, sid=c.subject_id) -> None:
                        progress.update(tasks[sid], advance=1, description=f"sub-{sid:02d} {key}")
                        progress.update(total, advance=1, refresh=True)

                    results[c.subject_id] = _after_session(after, c, run_or_exclude(c, overwrite=overwrite, resume=resume, progress=cb))
            else:
                _run_parallel(pool, results, progress, tasks, total)
    except KeyboardInterrupt:
        Console(stderr=True).print(_interrupted_report(configs, results), highlight=False)
        raise
    finally:
        if pool is not None:
            pool[0].shutdown(wait=False, cancel_futures=True)  # done already unless the bar failed to start
    return [results[c.subject_id] for c in configs]


def _start_pool(configs, jobs, overwrite, resume, after=None) -> tuple:
    """The cohort's worker pool with every subject submitted: ``(pool, futures, updates, stop,
    forked)``.

    Started before any thread of this process (:func:`subjects.workers.start_method`), its
    processes forked or spawned at the first submit."""
    from subjects.workers import worker_context

    ctx = worker_context()
    updates = ctx.Queue()
    stop = ctx.Event()
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(updates, stop))
    try:
        futures = {pool.submit(_cohort_worker, c, overwrite, resume, after): c.subject_id for c in configs}
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    return pool, futures, updates, stop, ctx.get_start_method() == "fork"


def _run_parallel(started, results, progress, tasks, total) -> None:
    import os
    import signal
    import time

    pool, futures, updates, stop, forked = started
    try:
        pending = set(futures)
        while pending:
            try:
                sid, key = updates.get(timeout=0.1)
                progress.update(tasks[sid], advance=1, description=f"sub-{sid:02d} {key}")
                progress.update(total, advance=1)
            except queue.Empty:
                pass
            progress.refresh()  # at least every 0.1 s: the elapsed time runs on
            for f in [f for f in pending if f.done()]:
                pending.discard(f)
                results[futures[f]] = f.result()  # re-raises a worker's IsotonicError
        # Every subject is done. Forked workers exit at once: wait for them and the pool's threads,
        # so that what runs next here (the study's report) may fork again. Spawned ones wind their
        # interpreters down for a second or two: not waited for.
        pool.shutdown(wait=forked)
    except KeyboardInterrupt:
        stop.set()  # queued subjects return at once instead of starting
        for f in futures:
            f.cancel()
        # A terminal's Ctrl-C reached the workers too; a SIGINT to this process alone did not.
        for child in multiprocessing.active_children():
            try:
                os.kill(child.pid, signal.SIGINT)
            except (ProcessLookupError, PermissionError):
                pass
        deadline = time.monotonic() + INTERRUPT_GRACE_S
        for f, sid in futures.items():
            try:
                results[sid] = f.result(timeout=max(0.0, deadline - time.monotonic()))
            except BaseException:  # interrupted, cancelled or still closing: the report looks at the files
                pass
        if all(f.done() for f in futures):
            # Every file is closed and every worker idle: end them now rather than wait for their
            # interpreters to wind down at exit (seconds, with numba and scipy loaded).
            for child in multiprocessing.active_children():
                child.terminate()
        raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _interrupted_report(configs: list["SessionConfig"], results: dict[int, dict[str, Any]]) -> str:
    """What an interrupted cohort recorded, subject by subject."""
    from protocol.session.program import recorded_progress
    from sessions.layout import session_dir

    done, partial, none = [], [], []
    for c in configs:
        r = results.get(c.subject_id)
        label = f"sub-{c.subject_id:02d}"
        if r is not None and r.get("status") in ("recorded", "resumed", "already complete"):
            done.append(label)
            continue
        folder = session_dir(c.out_dir, c.subject_id)
        if folder.is_dir() and any(folder.glob("*.mcap")):
            try:
                rec = recorded_progress(Path(c.out_dir), c.subject_id)
                (done if rec.ended else partial).append(label)
            except IsotonicError:
                partial.append(label)
        else:
            none.append(label)
    lines = ["interrupted:"]
    lines.append(f"  complete: {', '.join(done) or 'none'}")
    if partial:
        lines.append(f"  partly recorded (files closed; the same command with --resume continues them): {', '.join(partial)}")
    lines.append(f"  not recorded: {', '.join(none) or 'none'}")
    return "\n".join(lines)


def _blocks_per_subject(config: "SessionConfig") -> int:
    p = config.protocol
    return (1 if p.practice_reps else 0) + (len(config.profiles) or 5) + (2 if p.include_benchmark else 0)


def cohort_command(
    subjects: int = Quantity("", 1, 999, integer=True).option(20, "--subjects", help="Number of simulated subjects (the paper: 20)."),
    seed: int = _SEED.option(..., "--seed", help="Study seed."),
    out: Path = path_option(..., "--out", kind="dir", help="Cohort folder: one session per subject under it."),
    jobs: int = Quantity("", 1, 256, integer=True).option(1, "--jobs", help="Parallel processes; the files do not depend on it."),
    reps: int = _REPS,
    rest_s: Optional[float] = _REST,
    practice: int = _PRACTICE,
    emg_rate: float = _EMG_RATE,
    overwrite: bool = typer.Option(False, "--overwrite", help="Discard existing recordings of these subjects."),
    resume: bool = typer.Option(False, "--resume", help="Continue killed sessions; finished ones are left as they are."),
    plan_file: Optional[Path] = _PLAN,
    model: Optional[Path] = _MODEL,
    variant: str = _VARIANT,
    geometry: Optional[Path] = _GEOMETRY,
    device: Optional[Path] = _DEVICE,
    muscle: str = _MUSCLE,
    profile: Optional[list[str]] = _PROFILE,
    return_mode: str = _RETURN,
    planning: str = _PLANNING,
    adapt: bool = _ADAPT,
    adapt_gain: Optional[float] = _ADAPT_GAIN,
    adapt_emg_model: str = _ADAPT_EMG_MODEL,
    body: str = _BODY,
    support: str = _SUPPORT,
    fatigue: str = _FATIGUE,
) -> None:
    """Simulate and record a cohort: one session per subject, in parallel.

    Examples:

      isotonic cohort --subjects 20 --seed 7 --out study --jobs 2

      isotonic cohort --subjects 4 --seed 1 --out quick --reps 3 --rest-s 0
    """
    if not 1 <= subjects <= 999:
        raise IsotonicError(f"--subjects must be between 1 and 999, got {subjects}")
    configs = [
        _config(i, seed, out, "sim", reps, rest_s, practice, emg_rate, model, variant, geometry, device, plan_file, False, 0.0,
                body=body, support=support, fatigue=fatigue, adapt_gain=adapt_gain_option(adapt, adapt_gain), muscle=muscle, profiles=profile,
                return_mode=return_mode, planning=planning, adapt_emg_model=adapt_emg_model_option(adapt, adapt_emg_model))
        for i in range(1, subjects + 1)
    ]
    summaries = run_cohort(configs, jobs, overwrite=overwrite, resume=resume)
    table = Table(title=f"cohort of {subjects} in {out}")
    for col in ("subject", "status", "set order", "minutes"):
        table.add_column(col)
    for s in summaries:
        table.add_row(s["subject"], s["status"], ", ".join(s.get("set_order", [])), f"{s.get('duration_s', 0) / 60:.1f}")
    Console().print(table)
    for s in summaries:
        if s["status"] == "excluded":
            Console(stderr=True).print(f"[yellow]excluded[/yellow] {s['subject']}: {s['reason']}", highlight=False)


def register(app: typer.Typer) -> None:
    app.command("run")(run_command)
    app.command("cohort")(cohort_command)
