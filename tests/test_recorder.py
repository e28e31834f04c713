"""The flight recorder and the plots: gap accounting, an MCAP file standard readers open,
the report, `tiltquad record` and `tiltquad plot` on the command line."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from firmware_sim.api import EventKind, Severity
from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_bus import encoding, schema
from gcs_bridge.zenoh_bus.publisher import StatePublisher, ZenohPublisher
from gcs_bridge.zenoh_bus.session import open_session, session_config, wait_connected
from tools.cli import main as cli_main
from tools.plot import FIGURES, plot_recording
from tools.ports import free_port
from tools.record import McapFile, Recorder, UnfinishedRecording, read_recording, read_report

from test_zenoh_encoding import check_against_schema

WAIT_S = 10.0


def fly_and_record(tmp_path, ticks: int = 6000):
    """A vehicle arms, takes off and holds, publishing in-process; a recorder in another
    session records it. Returns (report, path)."""
    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    path = tmp_path / "flight.mcap"
    vehicle = Vehicle(system_id=2)
    with open_session(session_config(connect=[endpoint])) as rec_session, \
            ZenohPublisher.open(session_config(listen=[endpoint], vehicle=True), vehicle) as publisher:
        recorder = Recorder(rec_session, path).start()
        assert wait_connected(rec_session, WAIT_S)
        deadline = time.monotonic() + WAIT_S
        while not all(publisher.matching(t.name) for t in schema.TOPICS):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        publisher.attach()
        vehicle.takeoff(1e6)                    # refused: out of range (an event with a reason)
        vehicle.arm()
        vehicle.takeoff(1.0)
        vehicle.step(ticks)
        expected = publisher.samples
        deadline = time.monotonic() + WAIT_S
        while recorder.samples < expected and time.monotonic() < deadline:
            time.sleep(0.02)
        report = recorder.stop()
    return report, path, expected


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return fly_and_record(tmp_path_factory.mktemp("rec"))


def test_the_recording_has_every_topic_and_no_gap(flight):
    report, path, expected = flight
    assert set(report.channels) == {f"tiltquad/2/{t.name}" for t in schema.TOPICS}
    assert report.lossless and report.missing == 0 and report.undecodable == 0
    assert report.samples == expected
    assert report.channels["tiltquad/2/truth"].samples == 600
    assert report.channels["tiltquad/2/truth"].first_seq == 0
    assert report.channels["tiltquad/2/status"].samples == 60
    assert "no sequence gap" in report.text()


def test_standard_mcap_readers_open_it_with_schemas(flight):
    report, path, _ = flight
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.id: s for s in summary.schemas.values()}
        channels = {c.id: c for c in summary.channels.values()}
        assert {s.encoding for s in schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in channels.values()} == {"json"}
        counts = {channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert counts == {key: c.samples for key, c in report.channels.items()}
        seen = set()
        for mcap_schema, channel, message in reader.iter_messages():
            if channel.topic in seen:
                continue
            seen.add(channel.topic)
            body = json.loads(message.data)
            check_against_schema(body, json.loads(mcap_schema.data))
            assert message.log_time == body["time_us"] * 1000 and message.sequence == body["seq"]
            assert channel.metadata["system_id"] == "2"
        assert len(seen) == len(schema.TOPICS)


def test_the_report_is_stored_in_the_file_and_reads_back_as_arrays(flight):
    report, path, _ = flight
    stored = read_report(path)
    assert stored["missing"] == "0" and stored["schema_version"] == str(schema.SCHEMA_VERSION)
    assert json.loads(stored["tiltquad/2/controller"])["samples"] == 600
    rec = read_recording(path)[2]
    truth = rec.topics["truth"]
    assert truth.fields["p_W_m"].shape == (600, 3) and truth.fields["on_ground"].shape == (600,)
    assert rec.topics["reference"].fields["R_WD"].shape == (600, 3, 3)       # the state's own shape
    np.testing.assert_array_equal(rec.topics["status"].fields["armed"][-5:], 1.0)
    np.testing.assert_allclose(truth.time_s[:2], [0.01, 0.02])
    assert truth.fields["p_W_m"][-1, 2] == pytest.approx(1.0, abs=0.15)       # it took off to 1 m (on its barometer)
    assert np.all(np.isnan(rec.topics["setpoint"].fields["pos_p_m"]))          # NaN survives as null
    assert [e.kind for e in rec.events][:3] == ["refused", "armed", "mode_changed"]
    assert "out of range" in rec.events[0].text


def test_figures_are_drawn_from_the_recording(flight, tmp_path):
    _, path, _ = flight
    paths = plot_recording(path, tmp_path / "plots")
    assert sorted(p.stem for p in paths) == sorted(FIGURES)
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def test_plot_command_line(flight, tmp_path, capsys):
    _, path, _ = flight
    assert cli_main(["plot", str(path), "--out", str(tmp_path / "p"), "--system-id", "2"]) == 0
    printed = capsys.readouterr().out.split()
    assert len(printed) == len(FIGURES) and all((tmp_path / "p").joinpath(f"{n}.png").exists() for n in FIGURES)
    assert cli_main(["plot", str(path), "--system-id", "9"]) == 1


class ListSink:
    """A StatePublisher's sink that keeps the payloads, in order."""

    errors = ()

    def __init__(self) -> None:
        self.payloads = []

    def declare(self, key, *, event):
        return lambda payload: self.payloads.append((key, bytes(payload)))

    def close(self) -> None:
        pass


def test_a_recording_its_recorder_did_not_finish_reads_up_to_its_last_whole_record(tmp_path):
    vehicle, sink = Vehicle(), ListSink()
    publisher = StatePublisher(sink, vehicle)
    publisher.attach()
    vehicle.arm()
    vehicle.takeoff(1.0)
    vehicle.step(10_000)
    path = tmp_path / "killed.mcap"
    file = McapFile(path)                   # written as the recorder writes, then never finished
    for key, payload in sink.payloads:
        file.write(key, payload)
    file.flush()
    file._file.close()                      # as the process's end closes it
    os.truncate(path, path.stat().st_size - 10)          # and cut in the middle of its last record
    with pytest.warns(UnfinishedRecording, match="was not finished by its recorder"):
        truth = read_recording(path)[1].topics["truth"]
    published = sum(len(encoding.split(payload)) for key, payload in sink.payloads if key.endswith("/truth"))
    assert 0 < len(truth.time_s) < published and np.all(np.diff(truth.time_s) > 0)
    assert np.array_equal(truth.seq, np.arange(len(truth.seq)))          # whole from the start
    (tmp_path / "not.mcap").write_bytes(b"PK\x03\x04 a zip file")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_recording(tmp_path / "not.mcap")
    assert cli_main(["plot", str(tmp_path / "not.mcap")]) == 1


def test_foreign_payloads_are_counted_not_recorded(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    with open_session(session_config(listen=[endpoint])) as a, open_session(session_config(connect=[endpoint])) as b:
        recorder = Recorder(b, tmp_path / "x.mcap").start()
        assert wait_connected(b, WAIT_S)
        time.sleep(0.3)
        a.put("tiltquad/1/truth", b"not a sample")
        a.put("tiltquad/1/events", encoding.encode_event(0, 5, Severity.INFO, EventKind.INFO, "hello"))
        a.put("tiltquad/oops/truth", encoding.encode_event(0, 5, Severity.INFO, EventKind.INFO, "x"))
        deadline = time.monotonic() + WAIT_S
        while recorder.samples + recorder.undecodable < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        report = recorder.stop()
    assert report.undecodable == 2 and report.samples == 1
    assert read_recording(tmp_path / "x.mcap")[1].events[0].text == "hello"


def test_record_command_records_until_its_duration(tmp_path):
    """`tiltquad record` as a subprocess, connecting to a vehicle that listens."""
    port = free_port("tcp")
    out = tmp_path / "cli.mcap"
    # The recording must outlast the 2 simulated seconds stepped below, however long this machine
    # takes for them (seconds as plain Python, NUMBA_DISABLE_JIT=1): timed on another vehicle first.
    started = time.monotonic()
    Vehicle().step(2000)
    duration_s = 4.0 + 2.0 * (time.monotonic() - started)
    vehicle = Vehicle()
    with ZenohPublisher.open(session_config(listen=[f"tcp/127.0.0.1:{port}"], vehicle=True), vehicle) as publisher:
        publisher.attach()
        proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--connect", f"tcp/127.0.0.1:{port}",
                                 "--duration", f"{duration_s:.1f}", "--progress", "0", "-o", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + WAIT_S
        while not publisher.matching("truth"):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.01)
        time.sleep(0.2)                      # the other topics' subscriptions travel with it
        vehicle.arm()
        for _ in range(20):                  # 2 simulated seconds, paced so the recorder sees it live
            vehicle.step(100)
            time.sleep(0.02)
        output, _ = proc.communicate(timeout=duration_s + 30.0)
    assert proc.returncode == 0, output
    assert "no sequence gap" in output and "tiltquad/1/truth" in output
    channels = read_recording(out)[1].topics
    assert len(channels["truth"].time_s) == 200 and channels["truth"].seq[0] == 0
    assert json.loads(read_report(out)["tiltquad/1/events"])["samples"] == 1


def test_record_says_when_nothing_arrived_or_zenoh_cannot_open_its_session(tmp_path):
    def record(*args):
        return subprocess.run([sys.executable, "-m", "tools.cli", "record", "--progress", "0", *args],
                              capture_output=True, text=True, timeout=60)
    nothing = record("--connect", f"tcp/127.0.0.1:{free_port('tcp')}", "--duration", "0.5",
                     "-o", str(tmp_path / "empty.mcap"))
    assert nothing.returncode == 1 and "nothing on tiltquad/** arrived" in nothing.stderr
    garbage = record("--connect", "garbage", "--duration", "0.5", "-o", str(tmp_path / "g.mcap"))
    assert garbage.returncode == 1 and "tiltquad record: zenoh cannot take the endpoints ['garbage']" in garbage.stderr
    assert "Traceback" not in garbage.stderr


def test_one_vehicle_out_of_two(tmp_path):
    """Two vehicles on one recorder session; the key expression picks one of them."""
    endpoints = [f"tcp/127.0.0.1:{free_port('tcp')}" for _ in range(2)]
    vehicles = [Vehicle(system_id=1), Vehicle(system_id=2)]
    publishers = [ZenohPublisher.open(session_config(listen=[e], vehicle=True), v) for e, v in zip(endpoints, vehicles)]
    try:
        with open_session(session_config(connect=endpoints)) as session:
            every = Recorder(session, tmp_path / "all.mcap").start()
            second = Recorder(session, tmp_path / "two.mcap", key="tiltquad/2/**").start()
            deadline = time.monotonic() + WAIT_S
            while not all(p.matching("truth") for p in publishers):
                assert time.monotonic() < deadline
                time.sleep(0.01)
            time.sleep(0.2)
            for p, v in zip(publishers, vehicles):
                p.attach()
                v.step(500)
            deadline = time.monotonic() + WAIT_S
            while every.samples < sum(p.samples for p in publishers) and time.monotonic() < deadline:
                time.sleep(0.02)
            all_report, two_report = every.stop(), second.stop()
    finally:
        for p in publishers:
            p.close()
    assert {key.split("/")[1] for key in all_report.channels} == {"1", "2"}
    assert {key.split("/")[1] for key in two_report.channels} == {"2"}
    assert set(read_recording(tmp_path / "two.mcap")) == {2}
    assert two_report.channels["tiltquad/2/truth"].samples == all_report.channels["tiltquad/2/truth"].samples == 50
