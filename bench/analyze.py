"""Analysis throughput: the default 20-subject cohort (full protocol) from MCAP files to the JSON document.

    python bench/analyze.py [COHORT_DIR] [--jobs J] [--repeat N]

Without a folder, the default cohort is generated first into a temporary folder
(``isotonic cohort --subjects 20 --seed 2014 --jobs 2``, about 27 MB and 6 s of CPU per subject),
which is not timed. The timed part is ``analysis.study.analyze_folder_detailed``: reading every
session through ``sessions.reader`` (file scan, numpy views of the fixed-layout protobuf device,
ground-truth and EMG channels, the protobuf runtime for events) and processing it (envelope, MVC normalisation, segmentation, binning, metrics,
cohort statistics). ``read_s`` and ``process_s`` are summed over sessions, so with several workers
they add up to more than the wall time.

Peer: reading one session's analysed channels (device, ground truth, raw EMG) the plain way, with
the ``mcap`` package's reader and ``mcap-protobuf-support``'s decoder (one protobuf object per message),
against ``sessions.reader`` reading and decoding the same columns (``read_session`` +
``Session.decode``); both in this process, on the cohort's first session.

The last line is one JSON object: ``analysis_wall_s`` (best of ``--repeat`` runs, default 2),
``read_s``, ``process_s`` (of that run), ``first_run_wall_s`` (the first run: on a machine where the
package's numba kernels were never compiled, it includes compiling and caching them, ~5 s once),
``jobs``, ``n_subjects``, ``mb``, and for the peer ``session_read_s``, ``peer_mcap_protobuf_read_s`` and
``speedup_vs_mcap_protobuf``. Target: under 3 s on 2 cores.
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


from analysis.study import ANALYSIS_COLUMNS, analyze_folder_detailed, find_session_files


def _generate(folder: Path, jobs: int) -> None:
    exe = Path(sys.executable).with_name("isotonic")
    cmd = [str(exe) if exe.exists() else "isotonic", "cohort", "--subjects", "20", "--seed", "2014", "--out", str(folder), "--jobs", str(jobs)]
    print("generating the default cohort:", " ".join(cmd), file=sys.stderr)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def _peer_read_s(path: Path) -> float:
    """The analysed channels of one session through ``mcap``'s reader and the protobuf decoder."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    wanted = {"/device/state": ANALYSIS_COLUMNS["device"], "/ground_truth/muscles": ANALYSIS_COLUMNS["ground_truth"]}
    t0 = time.perf_counter()
    columns: dict[str, dict[str, list]] = {topic: {k: [] for k in keys} for topic, keys in wanted.items()}
    emg: list[float] = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, row in reader.iter_decoded_messages(topics=[*wanted, "/emg/raw"]):
            if channel.topic == "/emg/raw":
                emg.extend(row.samples_V)
            else:
                for k, col in columns[channel.topic].items():
                    col.append(getattr(row, k))
    return time.perf_counter() - t0


def _ours_read_s(path: Path) -> float:
    from sessions.reader import read_session

    t0 = time.perf_counter()
    s = read_session(path)
    s.decode("device", ANALYSIS_COLUMNS["device"]), s.decode("ground_truth", ANALYSIS_COLUMNS["ground_truth"]), s.emg_V
    return time.perf_counter() - t0


def main() -> None:
    from subjects.allocator import keep_freed_memory

    keep_freed_memory()  # as every isotonic command and worker does (subjects.allocator); both sides measured with it
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", type=Path, help="cohort folder (default: generate the default cohort)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="processes analysing sessions, this one included (default: CPU count)")
    ap.add_argument("--repeat", type=int, default=2, help="timed runs; the best is reported (default 2)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="isotonic-bench-") as tmp:
        folder = args.folder
        if folder is None:
            folder = Path(tmp) / "cohort"
            _generate(folder, min(2, os.cpu_count() or 1))
        mb = sum(p.stat().st_size for p in folder.rglob("*.mcap")) / 2**20
        best = None
        first = None
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            fa = analyze_folder_detailed(folder, jobs=args.jobs)
            wall = time.perf_counter() - t0
            first = wall if first is None else first
            if best is None or wall < best[0]:
                best = (wall, fa)
        wall, fa = best
        t = fa.timing
        session_file = find_session_files(folder)[0][0]
        ours_s = min(_ours_read_s(session_file) for _ in range(2))
        peer_s = _peer_read_s(session_file)
        print(
            f"{fa.document['n_subjects']} subjects, {mb:.0f} MB: {wall:.2f} s wall on {t['jobs']} process(es); "
            f"reading {t['read_s']:.2f} s, processing {t['process_s']:.2f} s (summed over sessions)",
            file=sys.stderr,
        )
        print(f"one session's analysed channels: {ours_s:.2f} s with sessions.reader, {peer_s:.2f} s with mcap's reader and "
              f"the protobuf decoder ({peer_s / ours_s:.0f}x)", file=sys.stderr)
        print(json.dumps({
            "analysis_wall_s": round(wall, 3),
            "read_s": round(t["read_s"], 3),
            "process_s": round(t["process_s"], 3),
            "first_run_wall_s": round(first, 3),
            "jobs": t["jobs"],
            "n_subjects": fa.document["n_subjects"],
            "mb": round(mb, 1),
            "session_read_s": round(ours_s, 3),
            "peer_mcap_protobuf_read_s": round(peer_s, 3),
            "speedup_vs_mcap_protobuf": round(peer_s / ours_s, 1),
        }))


if __name__ == "__main__":
    main()
