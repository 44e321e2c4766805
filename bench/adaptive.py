"""Adaptive sets (--adapt, issue 17): the learning curve on the true rectus femoris force, against the
open-loop plan and the constant-torque benchmark of the same subjects, and the time it costs.

For each seat rule (``--support contact``: the seat only pushes; ``planner``: the planner's own rule)
a simulated cohort with the independent 40-muscle body (``rajagopal2023``) runs twice with the same
seed, open loop (the paper's protocol) and with ``--adapt``; each session (10 repetitions a set, the
paper's rests) is simulated in memory and analysed with the analysis chain
(:func:`analysis.study.analyze_session`); per set and repetition, the true RF force's RMS deviation
over the range (:func:`analysis.adaptive.rmsd_by_rep`). Reported per f5d level and seat rule: the
mean over subjects of the last five repetitions, for the adaptive sets, the open-loop proposed sets
(peer 1) and the constant-torque sets (peer 2, 200 and 550 N), and their ratios; and the simulation
time of the adaptive cohort against the open-loop one (peer 3).

    OMP_NUM_THREADS=1 python bench/adaptive.py [--subjects 4] [--seed 2014] [--gain 0.5] [--emg-models proportional,hill]

``--emg-models``: the adaptive cohort runs once per EMG-to-force assumption of the update
(``--adapt-emg-model``); ``proportional`` gives the keys ``adaptive_*``, any other model ``M`` the
same keys as ``adaptive_M_*`` (e.g. ``adaptive_hill_to_constant_torque``).

Targets (issue 17): with ``contact``, adaptive / constant torque <= 0.5 at 200 N and 550 N; with
``planner``, adaptive / open loop <= 1 (no worse); adaptive time within a normal study's budget. The
last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from pathlib import Path

import numpy as np

from analysis.adaptive import LAST_REPS, rmsd_by_rep
from analysis.study import analyze_session
from protocol.session.program import SessionConfig, build_program
from protocol.session.schedule import ProtocolSettings
from protocol.session.simulated import SimulatedPlant


def run_session_in_memory(config: SessionConfig):
    """One session simulated and recorded in memory (``protocol.virtual.record_in_memory``, the
    in-memory path of ``isotonic power``), analysed; and the seconds the simulation and recording took."""
    from protocol.virtual import record_in_memory

    program = build_program(config)
    t0 = time.perf_counter()
    session = record_in_memory(program, SimulatedPlant(config))
    sim_s = time.perf_counter() - t0
    return analyze_session(session), sim_s


def main() -> None:
    from subjects.allocator import keep_freed_memory

    keep_freed_memory()  # as every isotonic command and worker does (subjects.allocator); both sides measured with it
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--seed", type=int, default=2014)
    ap.add_argument("--gain", type=float, default=0.5)
    ap.add_argument("--supports", default="contact,planner")
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--emg-models", default="proportional", help="comma-separated --adapt-emg-model values to run")
    args = ap.parse_args()
    models = args.emg_models.split(",")
    out: dict = {"subjects": args.subjects, "seed": args.seed, "gain": args.gain, "body": "rajagopal2023", "last_reps": LAST_REPS,
                 "emg_models": models, "supports": {}}
    times = {"open_loop_s": 0.0, "adaptive_s": 0.0}
    kinds = {m: "adaptive" if m == "proportional" else f"adaptive_{m}" for m in models}
    for support in args.supports.split(","):
        rows: dict = {}
        for adapt, model in [(None, "proportional")] + [(args.gain, m) for m in models]:
            for sid in range(1, args.subjects + 1):
                config = SessionConfig(subject_id=sid, seed=args.seed, out_dir=Path("/nonexistent"), body="rajagopal2023", support=support,
                                       protocol=ProtocolSettings(reps_per_set=args.reps, adapt_gain=adapt, adapt_emg_model=model))
                try:
                    result, sim_s = run_session_in_memory(config)
                except Exception as exc:  # a subject the device cannot be fitted to gets no session
                    print(f"sub-{sid:02d} {support} adapt={adapt} {model}: no session ({exc})", flush=True)
                    continue
                if adapt is None:
                    times["open_loop_s"] += sim_s
                elif model == models[0]:
                    times["adaptive_s"] += sim_s
                for s in result.sets:
                    kind = "constant_torque" if s.segments.method == "constant_torque" else (kinds[model] if adapt else "open_loop")
                    curve = rmsd_by_rep(s, "rf_force_N")
                    tail = [v for v in curve[-LAST_REPS:] if v is not None]
                    if tail and not (kind == "constant_torque" and adapt):  # the benchmark once (it is open loop in both runs)
                        rows.setdefault(round(s.segments.f5d_N, 1), {}).setdefault(kind, []).append(float(np.mean(tail)))
                print(f"sub-{sid:02d} {support} adapt={adapt} {model}: {sim_s:.1f} s", flush=True)
        levels = {}
        for f5d, by_kind in sorted(rows.items()):
            m = {k: float(np.mean(v)) for k, v in by_kind.items()}
            entry = {f"{k}_last5_true_rf_rmsd_N": v for k, v in m.items()}
            entry["n"] = {k: len(v) for k, v in by_kind.items()}
            for kind in kinds.values():
                if kind in m and "open_loop" in m:
                    entry[f"{kind}_to_open_loop"] = m[kind] / m["open_loop"]
                if kind in m and "constant_torque" in m:
                    entry[f"{kind}_to_constant_torque"] = m[kind] / m["constant_torque"]
                    entry["open_loop_to_constant_torque"] = m.get("open_loop", float("nan")) / m["constant_torque"]
            levels[str(f5d)] = entry
        out["supports"][support] = levels
    out.update(times)
    out["adaptive_time_ratio"] = times["adaptive_s"] / times["open_loop_s"] if times["open_loop_s"] else None
    print(json.dumps(out))


if __name__ == "__main__":
    main()
