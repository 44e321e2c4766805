"""Write a synthetic session with every channel, read it back: values, counts, rates, order,
determinism, and what independent readers (the ``mcap`` package with ``mcap-protobuf-support``'s
decoder, the protobuf runtime) see."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from sessions.codec import DEFAULT_FLOAT_KEEP_BITS, round_float32
from sessions.reader import read_session
from mcap_protobuf.decoder import DecoderFactory

from sessions.schemas import BY_KEY, BY_TOPIC, CHANNELS, EVENT_KINDS, GROUND_TRUTH, FORMAT_VERSION, RECORDED_CHANNELS
from sessions.writer import SessionWriter, WriterOptions
from subjects.errors import IsotonicError
from tests.sessions.synth import DEVICE_HZ, EMG_HZ, write_session

DURATION = 12.0
BLOCK_S = WriterOptions().emg_block_s  # duration of one /emg/raw message


def stored(key: str, name: str, values: np.ndarray) -> np.ndarray:
    """``values`` as the recording holds them: ``float`` fields are float32 on the wire, rounded
    to the writer's default mantissa bits."""
    f = next(f for f in BY_KEY[key].fields if f.name == name)
    return round_float32(values, DEFAULT_FLOAT_KEEP_BITS).astype(np.float64) if f.wire == "float" else np.asarray(values)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rt") / "s.mcap"
    with SessionWriter(path) as w:
        data = write_session(w, DURATION, seed=7, batch_s=0.3, adapt=True)
    return path, data, w


def test_values_round_trip_exactly(recorded):
    path, data, _ = recorded
    s = read_session(path)
    for key in ("device", "envelope", "ground_truth"):
        df = getattr(s, key)
        for name, values in data[key].items():
            np.testing.assert_array_equal(df[name].to_numpy(), stored(key, name, values), err_msg=f"{key}.{name}")
    assert s.device["set_index"].dtype.kind == "i" and s.device["t_s"].to_numpy().dtype == np.float64
    np.testing.assert_array_equal(s.device["t_s"].to_numpy(), data["device"]["t_s"])  # time stays float64
    np.testing.assert_array_equal(s.emg_V, round_float32(data["emg"], DEFAULT_FLOAT_KEEP_BITS))
    np.testing.assert_allclose(s.emg_t_s, np.arange(data["emg"].size) / EMG_HZ, rtol=0, atol=1e-12)
    assert s.emg_fs_hz == EMG_HZ
    ev = s.events
    assert list(ev["kind"]) == [k for _, k, _ in data["events"]]
    np.testing.assert_array_equal(ev["t_s"].to_numpy(), [t for t, _, _ in data["events"]])
    reps = ev[ev["kind"] == "rep_start"]
    assert list(reps["rep_index"]) == list(range(len(reps)))
    assert set(reps["set_label"]) == {"set1"} and set(reps["method"]) == {"proposed"} and set(reps["f5d_N"]) == {200.0}
    first = ev.iloc[0]
    assert (first["set_index"], first["set_label"], first["method"], first["f5d_N"], first["rep_index"]) == (-1, "", "", 0.0, -1)
    prof = s.adapt_profile
    assert len(data["adapt"]) >= 1 and len(prof) == 3 * len(data["adapt"])
    for name in ("t_s", "knee_flexion_deg", "actuator_force_N", "step_N", "emg_error"):
        want = np.concatenate([np.broadcast_to(np.asarray(p[name], float), (3,)) for p in data["adapt"]])
        np.testing.assert_array_equal(prof[name].to_numpy(), stored("adapt", name, want), err_msg=f"adapt.{name}")
    assert list(prof["rep_index"]) == [p["rep_index"] for p in data["adapt"] for _ in range(3)]
    lg = s.log
    assert list(lg["message"]) == [m for _, _, m in data["logs"]]
    np.testing.assert_allclose(lg["t_s"].to_numpy(), [t for t, _, _ in data["logs"]], atol=1e-9)
    assert set(lg["level"]) == {2} and list(lg["line"]) == list(range(len(lg)))


def test_sessions_read_from_several_threads_at_once_read_the_same(recorded):
    # A lab's own thread pool (or a Dask worker with threads) reading sessions: the readers must
    # not share decompressor state (one shared zstd decompressor crashed the interpreter).
    from concurrent.futures import ThreadPoolExecutor

    path, _, _ = recorded
    want = read_session(path).emg_V

    def emg(_: int) -> np.ndarray:
        return read_session(path).emg_V

    with ThreadPoolExecutor(4) as pool:
        for got in pool.map(emg, range(16)):
            np.testing.assert_array_equal(got, want)


def test_decode_reads_only_the_columns_asked_for(recorded):
    path, data, _ = recorded
    s = read_session(path)
    dev = s.decode("device", ["force_sensor_N", "t_s"])
    assert list(dev.columns) == ["t_s", "force_sensor_N", "log_time_ns"]  # the channel's order
    np.testing.assert_array_equal(dev["force_sensor_N"].to_numpy(), stored("device", "force_sensor_N", data["device"]["force_sensor_N"]))
    np.testing.assert_array_equal(dev["log_time_ns"].to_numpy(), s.device["log_time_ns"].to_numpy())
    assert s.decode("/ground_truth/muscles", ["rf_force_N"]).shape == (len(s.ground_truth), 2)  # a topic works too
    lg = s.decode("log", ["message"])
    assert list(lg.columns) == ["t_s", "message", "log_time_ns"]
    with pytest.raises(KeyError, match="no field"):
        s.decode("device", ["force_N"])
    with pytest.raises(KeyError, match="EMG is in emg_t_s"):
        s.decode("emg")


def test_counts_rates_metadata_and_completeness(recorded):
    path, _, w = recorded
    s = read_session(path)
    n_dev = int(DURATION * DEVICE_HZ)
    assert s.message_counts == {
        "/device/state": n_dev,
        "/emg/raw": int(round(DURATION / BLOCK_S)),
        "/ground_truth/muscles": n_dev,
        "/events": 2 + int(np.ceil(DURATION / 5.0)),
        "/log": 4,
        "/adapt/profile": 3 * int(np.ceil(DURATION / 5.0)),  # 3 grid angles at each rep_start
    }
    assert s.message_counts == w.message_counts
    np.testing.assert_allclose(np.diff(s.device["t_s"]), 1 / DEVICE_HZ, atol=1e-12)
    assert set(s.emg_block_lengths.tolist()) == {int(round(BLOCK_S * 2000))}  # the writer's blocks, even though batches were 0.3 s
    assert s.complete and s.problems == []
    assert s.subject == "sub-03"
    assert s.duration_s == pytest.approx(DURATION)
    assert s.metadata["session"]["seed"] == 7 and s.metadata["session"]["backend"] == "sim"
    assert s.metadata["protocol"]["set_order"] == ["set1", "set2"] and s.metadata["protocol"]["rest_s"] == [120, 120]
    assert s.metadata["recording"]["epoch_ns"] == 0 and s.metadata["recording"]["format_version"] == FORMAT_VERSION
    assert s.attachments == {"plan.json": b'{"sets": []}'}


def test_independent_mcap_reader_decodes_every_channel_as_protobuf(recorded):
    path, data, _ = recorded
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert counts == read_session(path).message_counts
        assert len(summary.chunk_indexes) == int(DURATION / 0.5) + 1  # one per 0.5 s cell, + session_end at 12.0
        for sid, schema in summary.schemas.items():
            assert schema.encoding == "protobuf" and schema.name == BY_TOPIC[summary.channels[sid].topic].schema_name
        times, topics, knee = [], set(), []
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            times.append(message.log_time)
            topics.add(channel.topic)
            assert channel.message_encoding == "protobuf"
            if channel.topic == "/device/state":
                knee.append(decoded.knee_flexion_deg)
                assert decoded.HasField("set_index")  # optional fields are present even when 0
        assert np.all(np.diff(times) >= 0)
        assert topics == {c.topic for c in RECORDED_CHANNELS}
        np.testing.assert_array_equal(knee, stored("device", "knee_flexion_deg", data["device"]["knee_flexion_deg"]))
        assert {m.name for m in reader.iter_metadata()} == {"recording", "session", "protocol"}
        assert [a.name for a in reader.iter_attachments()] == ["plan.json"]
    with open(path, "rb") as f:  # data-section and chunk CRCs
        n = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False))
    assert n == sum(counts.values())


def test_every_message_of_a_sampled_channel_has_the_same_bytes_layout(recorded):
    path, _, _ = recorded
    sizes: dict[str, set] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            sizes.setdefault(channel.topic, set()).add(len(message.data))
    for topic in ("/device/state", "/ground_truth/muscles", "/emg/raw"):
        assert len(sizes[topic]) == 1, (topic, sizes[topic])
    # t_s double (1+8), 13 floats (1+4), 2 sfixed32 with keys of 1 and 2 bytes, emg_envelope_V
    # (field 17: a 2-byte key, 4).
    assert sizes["/device/state"] == {9 + 13 * 5 + 5 + 6 + 6}


def test_chunks_are_finished_every_half_second_of_log_time(recorded):
    path, _, _ = recorded
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    spans = [(c.message_end_time - c.message_start_time) / 1e9 for c in chunks]
    assert max(spans) < 0.5
    starts = [c.message_start_time for c in chunks]
    assert starts == sorted(starts)


def test_same_input_same_bytes_whatever_the_batching(tmp_path):
    digests = []
    for i, batch in enumerate((0.3, 0.3, 1.7, 6.0)):
        p = tmp_path / f"{i}.mcap"
        with SessionWriter(p) as w:
            write_session(w, 6.0, seed=3, batch_s=batch)
        digests.append(hashlib.sha256(p.read_bytes()).hexdigest())
    assert len(set(digests)) == 1
    p = tmp_path / "other.mcap"
    with SessionWriter(p) as w:
        write_session(w, 6.0, seed=4, batch_s=0.3)
    assert hashlib.sha256(p.read_bytes()).hexdigest() != digests[0]


def test_cross_channel_merge_when_channels_come_in_big_blocks(tmp_path):
    # The runner may hand seconds of one channel before the others: the file is still in order.
    p = tmp_path / "blocks.mcap"
    t = np.arange(2000) / 200.0
    from tests.sessions.synth import device_columns

    rng = np.random.default_rng(0)
    dev = device_columns(t, rng)
    with SessionWriter(p) as w:
        w.write_event(0.0, "session_start")
        w.write_device_states({k: v[:1000] for k, v in dev.items()})
        w.write_emg(0.0, 2000.0, np.zeros(9000))
        w.write_event(2.5, "set_start", set_index=0, set_label="set1", method="proposed", f5d_N=200.0)
        w.write_device_states({k: v[1000:] for k, v in dev.items()})
        w.write_emg(4.5, 2000.0, np.zeros(11000))
        w.write_event(9.995, "session_end")
    assert w.late_messages == 0
    with open(p, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=True)]
    assert np.all(np.diff(times) >= 0)
    with open(p, "rb") as f:  # chunks follow each other in time
        chunks = make_reader(f).get_summary().chunk_indexes
    assert all(a.message_end_time <= b.message_start_time for a, b in zip(chunks, chunks[1:]))
    s = read_session(p)
    assert s.message_counts["/emg/raw"] == int(round(10.0 / BLOCK_S)) and s.emg_V.size == 20000 and s.complete


def test_late_event_is_kept_and_counted(tmp_path):
    p = tmp_path / "late.mcap"
    t = np.arange(600) / 200.0
    # Only the ground truth is recorded: let the other continuous channels count as stalled quickly.
    with SessionWriter(p, options=WriterOptions(max_silent_calls=1, max_holdback_s=0.5)) as w:
        for a in range(0, 600, 100):
            w.write_ground_truth({"t_s": t[a : a + 100], "rf_force_N": np.ones(100)})
        w.write_event(0.1, "fault", message="reported late")
    assert w.late_messages == 1
    ev = read_session(p).events
    assert list(ev["kind"]) == ["fault"] and ev["message"][0] == "reported late"


def test_non_finite_values_and_missing_ground_truth_fields_come_back(tmp_path):
    p = tmp_path / "nan.mcap"
    with SessionWriter(p) as w:
        w.write_ground_truth({"t_s": np.array([0.0, 0.005]), "rf_force_N": np.array([0.0, 12.5])})
        w.write_ground_truth({"t_s": np.array([0.01, 0.015, 0.02]), "rf_activation": np.array([1.0, np.nan, np.inf])})
    s = read_session(p)
    env = s.ground_truth["rf_activation"].to_numpy()[2:]
    assert env[0] == 1.0 and np.isnan(env[1]) and np.isposinf(env[2])
    gt = s.ground_truth.iloc[:2]
    assert list(gt.columns[:-1]) == list(GROUND_TRUTH.field_names)
    assert gt["rf_force_N"].tolist() == [0.0, 12.5]
    for name in ("rf_excitation", "hamstrings_force_N", "seat_hip_moment_Nm", "vasti_force_N"):
        assert gt[name].isna().all(), name


def test_hardware_epoch_puts_wall_clock_in_log_time_only(tmp_path):
    p = tmp_path / "hw.mcap"
    epoch = 1_700_000_000_123_456_789
    with SessionWriter(p, epoch_ns=epoch) as w:
        w.write_ground_truth({"t_s": np.array([0.0, 0.5]), "rf_force_N": np.zeros(2)})
        w.write_log(0.25, "warning", "late tick", file="runner.py", line=12)
    s = read_session(p)
    assert s.log["t_s"].tolist() == [0.25] and s.log["level"].tolist() == [3]
    assert s.ground_truth["log_time_ns"].tolist() == [epoch, epoch + 500_000_000]
    with open(p, "rb") as f:
        (log_msg,) = [d for _, c, _, d in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages() if c.topic == "/log"]
    assert (log_msg.timestamp.seconds, log_msg.timestamp.nanos) == ((epoch + 250_000_000) // 10**9, (epoch + 250_000_000) % 10**9)
    assert log_msg.file == "runner.py" and log_msg.line == 12 and log_msg.level == 3


def test_writer_rejects_bad_input(tmp_path):
    with SessionWriter(tmp_path / "bad.mcap") as w:
        with pytest.raises(ValueError, match="missing"):
            w.write_device_states({"t_s": np.zeros(1)})
        with pytest.raises(ValueError, match="unknown"):
            w.write_ground_truth({"t_s": np.zeros(1), "rf_force_N": np.zeros(1), "typo_V": np.zeros(1)})
        with pytest.raises(ValueError, match="strictly increasing"):
            w.write_ground_truth({"t_s": np.array([0.0, 0.0]), "rf_force_N": np.zeros(2)})
        w.write_ground_truth({"t_s": np.array([1.0]), "rf_force_N": np.zeros(1)})
        with pytest.raises(ValueError, match="does not follow"):
            w.write_ground_truth({"t_s": np.array([0.5]), "rf_force_N": np.zeros(1)})
        with pytest.raises(ValueError, match="unknown event kind"):
            w.write_event(1.0, "lunch")
        with pytest.raises(ValueError, match="log level"):
            w.write_log(1.0, 9, "x")
        with pytest.raises(ValueError, match="overlap"):
            w.write_emg(0.0, 2000.0, np.zeros(10))
            w.write_emg(0.001, 2000.0, np.zeros(10))
    assert set(EVENT_KINDS) >= {"session_start", "session_end", "resume"}


def test_refuses_to_overwrite_and_reports_unwritable_folders(tmp_path):
    p = tmp_path / "s.mcap"
    SessionWriter(p).close()
    before = p.read_bytes()
    with pytest.raises(IsotonicError, match="already exists"):
        SessionWriter(p)
    assert p.read_bytes() == before
    with SessionWriter(p, overwrite=True) as w:
        w.write_event(0.0, "session_start")
    assert read_session(p).message_counts == {"/events": 1}
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(IsotonicError, match="cannot create folder"):
        SessionWriter(blocker / "sub-01" / "s.mcap")
    with pytest.raises(IsotonicError, match="is a folder"):
        SessionWriter(tmp_path)


def test_options_are_validated():
    with pytest.raises(ValueError, match="chunk_interval_s"):
        WriterOptions(chunk_interval_s=2.0)
    with pytest.raises(ValueError, match="compression"):
        WriterOptions(compression="gzip")
    for bad in (0, 24, 2.5, True):
        with pytest.raises(ValueError, match="float_keep_bits"):
            WriterOptions(float_keep_bits=bad)


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_round_trip(tmp_path, compression):
    p = tmp_path / f"{compression}.mcap"
    with SessionWriter(p, options=WriterOptions(compression=compression)) as w:
        data = write_session(w, 2.0, seed=1, batch_s=0.5)
    s = read_session(p)
    np.testing.assert_array_equal(s.device["force_sensor_N"].to_numpy(), stored("device", "force_sensor_N", data["device"]["force_sensor_N"]))
    assert s.complete


def test_the_summary_path_and_the_record_scan_read_the_same(recorded, monkeypatch):
    """A complete file is read through its summary's indexes; the record-by-record scan (used for
    cut-off and foreign files) must give the same session."""
    import sessions.reader as reader

    path, _, _ = recorded
    with open(path, "rb") as f:
        assert reader._read_indexed(f, path) is not None  # our files take the summary path
    indexed = read_session(path)
    monkeypatch.setattr(reader, "_read_indexed", lambda f, p: None)
    scanned = read_session(path)
    assert scanned.files[0].complete and indexed.files[0].complete
    assert indexed.message_counts == scanned.message_counts and indexed.metadata == scanned.metadata
    assert indexed.attachments == scanned.attachments
    for key in ("device", "envelope", "ground_truth", "events", "log"):
        assert getattr(indexed, key).equals(getattr(scanned, key)), key
    np.testing.assert_array_equal(indexed.emg_V, scanned.emg_V)


@pytest.mark.parametrize("keep", [None, 10])
def test_float_keep_bits_is_applied_and_recorded(tmp_path, keep):
    p = tmp_path / f"k{keep}.mcap"
    with SessionWriter(p, options=WriterOptions(float_keep_bits=keep, fsync=False)) as w:
        data = write_session(w, 2.0, seed=2, batch_s=0.5, adapt=True)
    s = read_session(p)
    assert s.metadata["recording"]["float_keep_bits"] == ("none" if keep is None else keep)
    want = data["device"]["force_sensor_N"].astype(np.float32) if keep is None else round_float32(data["device"]["force_sensor_N"], keep)
    np.testing.assert_array_equal(s.device["force_sensor_N"].to_numpy(), want.astype(np.float64))
    np.testing.assert_array_equal(s.device["t_s"].to_numpy(), data["device"]["t_s"])  # double: never rounded
    np.testing.assert_array_equal(s.emg_V, round_float32(data["emg"], keep))
    force = np.concatenate([np.asarray(a["actuator_force_N"], float) for a in data["adapt"]])
    np.testing.assert_array_equal(s.adapt_profile["actuator_force_N"].to_numpy(), round_float32(force, keep).astype(np.float64))
