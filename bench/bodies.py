"""Simulated-cohort throughput with the subjects' own bodies: true forces and raw EMG of the default cohort.

For each of the 20 default subjects and the chosen body (default ``rajagopal2023``, 40 muscles): the MVC
trial, then 7 sets (the five TABLE IV sets and the two constant-torque benchmark sets) of 10
repetitions with 150 s rests. Each set's movement comes from :func:`subjects.movement.set_movement`; the
device torque is a stand-in for what the runner computes (a knee-flexing torque that resists the
extension, 15-45 N m times the subject's strength scale, growing with the set, and a small hip term);
the body (:func:`subjects.bodies.make_body`, planner support: the seat carries the leg's weight) gives
true forces with per-joint fatigue, and :func:`subjects.emg.synthesize_emg` the RF EMG at 2 kHz from its
excitation. Run on one core:

    OMP_NUM_THREADS=1 python bench/bodies.py [--body rajagopal2023] [--fs 2000]

The peer, in the same run: OSQP (:func:`subjects.recruitment.reference_recruitment`) solving the very
same per-posture problems of a subset of samples (``--peer-postures``, spread over the cohort); its time
per posture, scaled to the cohort's postures, against the batched solver's.

The last line is one JSON object: ``cohort_s`` (body + EMG for the whole cohort), ``body_s``,
``emg_s``, ``solver_s`` (the batched static optimisation alone), ``postures``,
``osqp_s_per_posture``, ``solver_speedup_vs_osqp`` and ``max_rel_diff_vs_osqp``. Target (issue 12):
``cohort_s`` <= 10 s on one core.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from subjects import recruitment
from subjects.bodies import make_body
from subjects.cohort import generate_cohort, subject_streams
from subjects.emg import synthesize_emg
from subjects.leg import SeatSupport
from subjects.movement import set_movement
from subjects.response import cocontraction_factors

N_SETS = 7
N_REPS = 10
REST_S = 150.0


def main() -> None:
    from subjects.allocator import keep_freed_memory

    keep_freed_memory()  # as every isotonic command and worker does (subjects.allocator); both sides measured with it
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--body", default="rajagopal2023")
    parser.add_argument("--fs", type=float, default=2000.0, help="EMG rate (Hz)")
    parser.add_argument("--subjects", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--peer-postures", type=int, default=300)
    args = parser.parse_args()

    # Time the batched solver inside the bodies.
    solver_time = [0.0]
    solve = recruitment.solve_recruitment

    def timed_solve(*a, **k):
        t0 = time.perf_counter()
        out = solve(*a, **k)
        solver_time[0] += time.perf_counter() - t0
        return out

    import subjects.body as body_module

    body_module.solve_recruitment = timed_solve

    cohort = generate_cohort(args.subjects, args.seed)
    # Warm-up (numba caches, table load) outside the timing.
    warm = make_body(cohort[0], args.body)
    warm.respond([90.0, 89.0], [90.0, 89.0], [0.0, 0.0], np.zeros((2, 3)), warm.fresh_state())
    solver_time[0] = 0.0

    rng_pick = np.random.default_rng(12345)
    problems = []  # (M, b, lower, inequality, our activation) of a few samples per set, for the peer
    per_set = max(1, args.peer_postures // (len(cohort) * N_SETS))
    t_body = t_emg = 0.0
    n_post = n_emg = infeasible = 0
    for s in cohort:
        st = subject_streams(args.seed, s.id)
        t0 = time.perf_counter()
        body = make_body(s, args.body, support="planner", planner_support=SeatSupport(carries_leg_weight=True, device_hip_support=0.0))
        state = body.fresh_state()
        trial = body.mvc_trial(st["mvc"], args.fs, state=state)
        t_body += time.perf_counter() - t0
        n_emg += trial.emg.n_samples
        t_session = trial.movement.duration_s + 120.0
        for k in range(N_SETS):
            m = set_movement(s, st["movement"], N_REPS)
            factors = cocontraction_factors(s, st["cocontraction"], m.cycle_index)
            dev = np.zeros((m.n_samples, 3))
            dev[:, 1] = s.strength.strength_scale * (15.0 + 5.0 * k + 0.1 * (m.knee_flexion_deg - 45.0))
            dev[:, 0] = -2.0 - 0.5 * k
            t0 = time.perf_counter()
            resp, state = body.respond(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, dev, state,
                                       cocontraction_factor=factors)
            t_body += time.perf_counter() - t0
            n_post += m.n_samples
            infeasible += int((~resp.feasible).sum())
            t0 = time.perf_counter()
            emg = synthesize_emg(s, st["emg"], resp.target_excitation, resp.crosstalk_excitation, fs_hz=args.fs, t0_s=t_session)
            t_emg += time.perf_counter() - t0
            n_emg += emg.n_samples
            t_session += m.duration_s + REST_S
            state = body.rest(state, REST_S)
            # The peer's subset: the same problems the body solved (fresh capacity: the problem's form is what matters).
            idx = rng_pick.choice(m.n_samples, per_set, replace=False)
            geo = body.geometry(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, fs_hz=200.0)
            demand, _ = body.demand(m.hip_flexion_deg, m.knee_flexion_deg, m.ankle_dorsiflexion_deg, dev)
            M, b, lower, ineq = body.recruitment_problem(geo, demand, np.ones_like(geo.max_active_force_N), factors)
            problems.append((M[idx], b[idx], None if lower is None else lower[idx], ineq))

    # Peer vs the batched solver on the identical subset.
    M = np.concatenate([p[0] for p in problems])
    b = np.concatenate([p[1] for p in problems])
    lower = None if problems[0][2] is None else np.concatenate([p[2] for p in problems])
    ineq = problems[0][3]
    t0 = time.perf_counter()
    ours = solve(M, b, lower, inequality=ineq)
    t_ours_subset = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = recruitment.reference_recruitment(M, b, lower, inequality=ineq)
    t_osqp = time.perf_counter() - t0
    ok = ours.feasible & np.all(np.isfinite(ref), axis=1)
    rel = np.abs(ours.activation[ok] - ref[ok]).max(axis=1) / np.maximum(np.abs(ref[ok]).max(axis=1), 1e-12)
    osqp_per = t_osqp / M.shape[0]
    result = {
        "body": args.body,
        "subjects": len(cohort),
        "sets_per_subject": N_SETS,
        "reps_per_set": N_REPS,
        "emg_fs_hz": args.fs,
        "postures": n_post,
        "emg_samples": n_emg,
        "cohort_s": round(t_body + t_emg, 3),
        "body_s": round(t_body, 3),
        "solver_s": round(solver_time[0], 3),
        "emg_s": round(t_emg, 3),
        "infeasible_postures": infeasible,
        "peer": "OSQP per posture (subjects.recruitment.reference_recruitment)",
        "peer_postures": int(M.shape[0]),
        "osqp_s_per_posture": osqp_per,
        "osqp_cohort_estimate_s": round(osqp_per * n_post, 1),
        "solver_speedup_vs_osqp": round(osqp_per * n_post / max(solver_time[0], 1e-9), 1),
        "subset_speedup_vs_osqp": round(t_osqp / max(t_ours_subset, 1e-9), 1),
        "max_rel_diff_vs_osqp": float(rel.max()) if rel.size else None,
        "target_cohort_s": 10.0,
    }
    print(f"{args.body}: {n_post:,} postures, body {t_body:.2f} s (solver {solver_time[0]:.2f} s), EMG {t_emg:.2f} s; "
          f"OSQP {osqp_per * 1e3:.2f} ms per posture")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
