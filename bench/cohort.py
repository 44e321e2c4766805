"""The default study's cohort: 20 subjects, the full protocol (practice, MVC, 7 sets of 10
repetitions, 2-3 min rests), simulated and recorded on this machine, then read back; and the
three MCAP writers side by side on one session's messages.

    python bench/cohort.py [--jobs 2] [--out DIR] [--subjects 20] [--body rajagopal2023|nine-muscle]

``--body``: the simulated subjects' body (default ``rajagopal2023``, the default study's; the
issue's targets were stated for the ``nine-muscle`` subjects, so measure both).

Peers:
* the issue's targets: the cohort recorded in <= 10 s wall on 2 cores, <= 250 MB of recordings;
* writing one recorded session's messages again (the same payloads, log times and channels)
  through ``mcap``'s ``Writer`` (one ``add_message`` call per message), through
  ``foxglove-sdk``'s MCAP writer (``foxglove.open_mcap`` + ``Channel.log`` per message), and
  through ``sessions.writer.SessionWriter`` (whole arrays per call, the chunk writer of
  ``sessions.mcapfile``), all zstd-compressed, in this process.

The last line is one JSON object with ``cohort_wall_s``, ``read_back_s``, ``total_mb``,
``writer_s`` (per writer, seconds for one session), ``writer_mb`` and ``body``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path


import numpy as np

from protocol.run_cli import run_cohort
from protocol.session.program import SessionConfig
from sessions.layout import discover_sessions
from sessions.reader import read_session
from subjects.body import BODY_NAMES


def _session_messages(folder: Path):
    """One session's messages as (channel, schema bytes, log times, messages) and the session
    (whose tables the SessionWriter takes). The per-message writers are timed from cutting each
    payload out (what a per-message API needs) to the finished file."""
    from sessions.schemas import CHANNELS, schema_bytes

    s = read_session(folder)
    out = []
    for spec in CHANNELS:
        msgs, _ = s.messages(spec)
        if len(msgs):
            out.append((spec, schema_bytes(spec), msgs.log_time_ns, msgs))
    return s, out


def _bench_mcap_writer(path: Path, messages) -> float:
    from mcap.writer import CompressionType, Writer

    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        w.start()
        merged = []
        for spec, schema, lt, msgs in messages:
            payloads = msgs.payloads()
            sid = w.register_schema(spec.schema_name, "protobuf", schema)
            cid = w.register_channel(spec.topic, "protobuf", sid)
            merged.append((np.asarray(lt), np.full(len(lt), cid), payloads))
        lt = np.concatenate([m[0] for m in merged])
        cids = np.concatenate([m[1] for m in merged])
        payloads = [p for m in merged for p in m[2]]
        for k in np.argsort(lt, kind="stable").tolist():
            w.add_message(int(cids[k]), log_time=int(lt[k]), publish_time=int(lt[k]), data=payloads[k])
        w.finish()
    return time.perf_counter() - t0


def _bench_foxglove_writer(path: Path, messages) -> float:
    import foxglove

    t0 = time.perf_counter()
    ctx = foxglove.Context()
    with foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx):
        merged = []
        for spec, schema, lt, msgs in messages:
            payloads = msgs.payloads()
            ch = foxglove.Channel(spec.topic, schema=foxglove.Schema(name=spec.schema_name, encoding="protobuf", data=schema),
                                  message_encoding="protobuf", context=ctx)
            merged.append((np.asarray(lt), [ch] * len(lt), payloads))
        lt = np.concatenate([m[0] for m in merged])
        chans = [c for m in merged for c in m[1]]
        payloads = [p for m in merged for p in m[2]]
        for k in np.argsort(lt, kind="stable").tolist():
            chans[k].log(payloads[k], log_time=int(lt[k]))
    return time.perf_counter() - t0


def _bench_session_writer(path: Path, s) -> float:
    from sessions.writer import SessionWriter, WriterOptions

    dev, gt, ev, lg = s.device, s.ground_truth, s.events, s.log
    t0 = time.perf_counter()
    with SessionWriter(path, overwrite=True, options=WriterOptions(fsync=False)) as w:
        for row in ev.itertuples(index=False):
            w.write_event(row.t_s, row.kind, set_index=row.set_index, set_label=row.set_label, method=row.method,
                          f5d_N=row.f5d_N, rep_index=row.rep_index, message=row.message)
        for row in lg.itertuples(index=False):
            w.write_log(row.t_s, int(row.level), row.message)
        # One call per channel and contiguous stretch (rests leave gaps), as the runner hands blocks.
        w.write_device_states({k: dev[k].to_numpy() for k in dev.columns if k != "log_time_ns"})
        w.write_ground_truth({k: gt[k].to_numpy() for k in gt.columns if k != "log_time_ns"})
        t, x = s.emg_t_s, s.emg_V
        gaps = np.flatnonzero(np.diff(t) > 1.5 / s.emg_fs_hz) + 1
        for a, b in zip(np.concatenate(([0], gaps)).tolist(), np.concatenate((gaps, [t.size])).tolist()):
            w.write_emg(t[a], s.emg_fs_hz, x[a:b])
    return time.perf_counter() - t0


def main() -> None:
    from subjects.allocator import keep_freed_memory

    keep_freed_memory()  # as every isotonic command and worker does (subjects.allocator); both sides measured with it
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--subjects", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2014)
    ap.add_argument("--out", type=Path, default=None, help="keep the cohort here (default: a temporary folder)")
    ap.add_argument("--body", choices=BODY_NAMES, default=SessionConfig.body, help="the simulated subjects' body (default %(default)s)")
    args = ap.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="isotonic-bench-"))
    if root.exists() and any(root.iterdir()):
        shutil.rmtree(root)
    configs = [SessionConfig(subject_id=i, seed=args.seed, out_dir=root, body=args.body) for i in range(1, args.subjects + 1)]
    t0 = time.perf_counter()
    run_cohort(configs, args.jobs, show_progress=False)
    wall = time.perf_counter() - t0
    files = sorted(root.rglob("*.mcap"))
    total_mb = sum(f.stat().st_size for f in files) / 1e6
    t0 = time.perf_counter()
    n_messages = 0
    refs = discover_sessions(root)
    for ref in refs:
        s = read_session(ref.folder)
        n_messages += sum(s.message_counts.values())
    read_s = time.perf_counter() - t0

    s, messages = _session_messages(refs[0].folder)
    tmp = Path(tempfile.mkdtemp(prefix="isotonic-writers-"))
    writer_s = {
        "sessions.SessionWriter": _bench_session_writer(tmp / "ours.mcap", s),
        "mcap.Writer": _bench_mcap_writer(tmp / "mcap.mcap", messages),
        "foxglove.open_mcap": _bench_foxglove_writer(tmp / "foxglove.mcap", messages),
    }
    writer_mb = {k: (tmp / f).stat().st_size / 1e6 for k, f in
                 zip(writer_s, ("ours.mcap", "mcap.mcap", "foxglove.mcap"))}
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"{args.subjects} {args.body} subjects, {args.jobs} jobs: {wall:.1f} s wall ({wall / args.subjects:.2f} s per subject), "
          f"{total_mb:.0f} MB in {len(files)} files, read back {n_messages:,} messages in {read_s:.1f} s", file=sys.stderr)
    print("one session's messages written by: " + ", ".join(f"{k} {v:.2f} s ({writer_mb[k]:.1f} MB)" for k, v in writer_s.items()),
          file=sys.stderr)
    print(json.dumps({"cohort_wall_s": wall, "read_back_s": read_s, "total_mb": total_mb, "subjects": args.subjects,
                      "jobs": args.jobs, "wall_per_subject_s": wall / args.subjects, "messages": n_messages,
                      "target_wall_s": 10.0, "target_mb": 250.0, "writer_s": writer_s, "writer_mb": writer_mb, "body": args.body}))
    if args.out is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
