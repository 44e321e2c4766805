"""Virtual subjects per second: the in-memory path of ``isotonic power`` against run + record + analyse.

    python bench/power.py [--subjects 4] [--seed 9] [--acceptance]

In this process, one core, the full protocol (practice, MVC, 7 sets of 10 repetitions, rests drawn
2-3 min), each path after a warm-up subject of its own (numba compiles, TOMLs load, the writer's
and reader's first use), so that neither is charged a one-off cost:

- ours: ``protocol.virtual.virtual_subject`` (simulate, record into ``sessions.memory``, analyse),
  seconds per virtual subject, with the nine-muscle body and, where sessions take a ``body``, the
  rajagopal2023 body;
- peer: the same subjects through ``protocol.session.run.run_session`` (MCAP file) +
  ``analysis.study.read_for_analysis`` + ``analysis.study.analyze_session``, each subject right
  after ours (the two alternate, so that the machine's load falls on both alike);
- a LocalCluster of 1 and of 2 single-threaded workers running the same virtual subjects (after a
  warm-up task per worker), subjects per second;
- with ``--acceptance``: the wall time of ``isotonic power --subjects 4 --subjects 12 --cohorts 12
  --seed 9`` (a fresh folder).

Targets (issue 16): ≤ 1 s per virtual subject (nine-muscle), ≥ 3x faster than run + record +
analyse, 2 workers ≥ 1.7x one worker, the acceptance sweep ≤ 600 s. The machine's other load
counts against every number alike; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from protocol.virtual import VirtualSpec, body_names, virtual_subject


def _specs(seed: int, n: int, body: str, first: int = 1) -> list[VirtualSpec]:
    return [VirtualSpec(seed=seed, subject_id=i, body=body) for i in range(first, first + n)]


def _ours(specs) -> tuple[float, float]:
    """(wall s, CPU s) per virtual subject."""
    t, c = time.perf_counter(), time.process_time()
    for s in specs:
        virtual_subject(s)
    return (time.perf_counter() - t) / len(specs), (time.process_time() - c) / len(specs)


def _peer(specs, folder: Path) -> tuple[float, float]:
    from analysis.study import analyze_session, read_for_analysis
    from protocol.session.program import SessionConfig
    from protocol.session.run import run_session

    t, c = time.perf_counter(), time.process_time()
    for s in specs:
        summary = run_session(SessionConfig(subject_id=s.subject_id, seed=s.seed, out_dir=folder, body=s.body), overwrite=True)
        try:
            analyze_session(read_for_analysis(summary["path"]))
        except Exception:  # noqa: BLE001 - an excluded subject costs what it cost
            pass
    return (time.perf_counter() - t) / len(specs), (time.process_time() - c) / len(specs)


def _cluster_rate(workers: int, specs) -> float:
    """Virtual subjects per second on the LocalCluster ``isotonic power`` starts (startup and a
    warm-up task per worker excluded)."""
    from dask.distributed import wait

    from protocol.power import _dask_client, _run_one

    with _dask_client(workers, None) as client:
        warm = [VirtualSpec(seed=s.seed + 1, subject_id=s.subject_id, body=s.body, reps=1, practice=0, rest_s=0.0) for s in specs[:workers]]
        names = list(client.scheduler_info()["workers"])
        wait([client.submit(_run_one, w, workers=[a], pure=False) for w, a in zip(warm, names)])
        t = time.perf_counter()
        wait(client.map(_run_one, specs, pure=False))
        return len(specs) / (time.perf_counter() - t)


def main() -> None:
    from subjects.allocator import keep_freed_memory

    keep_freed_memory()  # as every isotonic command and worker does (subjects.allocator); both sides measured with it
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", type=int, default=4, help="virtual subjects per measurement")
    ap.add_argument("--seed", type=int, default=9)
    ap.add_argument("--acceptance", action="store_true", help="also time the acceptance sweep (minutes)")
    args = ap.parse_args()

    result: dict = {"subjects": args.subjects, "cpu_count": os.cpu_count(), "load_avg_1min_start": os.getloadavg()[0]}
    virtual_subject(_specs(args.seed, 1, "nine-muscle", first=90)[0])  # warm-up: numba, TOMLs, plan
    with tempfile.TemporaryDirectory() as tmp:
        _peer(_specs(args.seed, 1, "nine-muscle", first=90), Path(tmp))  # warm-up: the file path's first use
        # Subject by subject, ours then the peer's: a change in the machine's load falls on both alike.
        times = [(_ours([s]), _peer([s], Path(tmp))) for s in _specs(args.seed, args.subjects, "nine-muscle")]
    ours, ours_cpu = (sum(o[k] for o, _ in times) / len(times) for k in (0, 1))
    peer, peer_cpu = (sum(p[k] for _, p in times) / len(times) for k in (0, 1))
    result.update(virtual_s_per_subject_nine_muscle=ours, virtual_cpu_s_per_subject_nine_muscle=ours_cpu)
    if "rajagopal2023" in body_names():
        virtual_subject(_specs(args.seed, 1, "rajagopal2023", first=90)[0])
        wall, cpu = _ours(_specs(args.seed, args.subjects, "rajagopal2023"))
        result.update(virtual_s_per_subject_rajagopal2023=wall, virtual_cpu_s_per_subject_rajagopal2023=cpu)
    else:
        result["virtual_s_per_subject_rajagopal2023"] = None
        result["rajagopal2023_note"] = "sessions take no body choice in this build"
    result.update(peer_run_record_analyse_s_per_subject=peer, peer_run_record_analyse_cpu_s_per_subject=peer_cpu,
                  speedup_vs_run_record_analyse=peer / ours, speedup_cpu_vs_run_record_analyse=peer_cpu / ours_cpu)
    specs = _specs(args.seed, 3 * args.subjects, "nine-muscle", first=20)
    one = _cluster_rate(1, specs)
    two = _cluster_rate(2, specs)
    result.update(cluster_1_worker_subjects_per_s=one, cluster_2_workers_subjects_per_s=two, cluster_scaling_2_vs_1=two / one)
    if args.acceptance:
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "protocol.cli", "power", "--subjects", "4", "--subjects", "12", "--cohorts", "12",
                            "--seed", "9", "--out", tmp, "--no-progress", "--json"], check=True, stdout=subprocess.DEVNULL)
            result["acceptance_sweep_s"] = time.perf_counter() - t
    result["load_avg_1min_end"] = os.getloadavg()[0]
    result["targets"] = {"virtual_s_per_subject_nine_muscle": "<= 1", "speedup_vs_run_record_analyse": ">= 3",
                         "cluster_scaling_2_vs_1": ">= 1.7", "acceptance_sweep_s": "<= 600"}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
