"""`tiltquad record`: the flight recorder. Subscribes to tiltquad/** and writes an MCAP file.
(McapSink writes the same file from a vehicle in this process, without zenoh.)

Each key expression (tiltquad/<system id>/<topic>) becomes an MCAP channel; each topic has a
JSON Schema (jsonschema encoding, JSON messages), so standard MCAP readers and viewers
(Foxglove, `mcap` CLI, the mcap Python reader) open it without tiltquad. log_time and
publish_time are the sample's simulated time; the MCAP sequence is the sample's own.

Nothing is dropped between zenoh and the file: the subscriber's callback only appends the
payload to a queue (cheap, so zenoh's receive thread never waits on the writer), and a
writer thread decodes, converts to JSON and writes. Sequence gaps per channel are counted
as they arrive; the report at the end, also stored in the file as metadata
"tiltquad.recording", gives the samples per channel and every gap.
"""

from __future__ import annotations

import argparse
import json
import signal
import struct
import sys
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from gcs_bridge.zenoh_bus import encoding, schema, session as zs
from gcs_bridge.zenoh_bus.encoding import ChannelStats

HELP = "record tiltquad/** from zenoh into an MCAP file (Ctrl-C stops)"

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
METADATA_NAME = "tiltquad.recording"
_IDLE_SLEEP_S = 0.002
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: The chunks the recorder compresses: about a second of one vehicle's samples, so that a
#: recorder killed outright loses about that much (the mcap writer's default is 1 MiB).
CHUNK_BYTES = 256 * 1024
#: How often the recorder hands what it wrote to the operating system when it waits for samples [s].
FLUSH_S = 0.5


@dataclass
class RecordingReport:
    path: Path
    channels: dict[str, ChannelStats]
    undecodable: int
    wall_s: float

    @property
    def samples(self) -> int:
        return sum(c.samples for c in self.channels.values())

    @property
    def missing(self) -> int:
        return sum(c.missing for c in self.channels.values())

    @property
    def lossless(self) -> bool:
        return self.missing == 0 and all(c.reordered == 0 for c in self.channels.values())

    def text(self) -> str:
        lines = [f"{self.path}: {self.samples} samples on {len(self.channels)} channels in {self.wall_s:.1f} s"]
        for key in sorted(self.channels):
            c = self.channels[key]
            note = "" if not c.missing and not c.reordered else f"  MISSING {c.missing}, out of order {c.reordered}"
            lines.append(f"  {key:28s} {c.samples:8d} samples  seq {c.first_seq}..{c.last_seq}{note}")
            lines += [f"      gap after seq {after}: {n} missing" for after, n in c.gaps]
        if self.undecodable:
            lines.append(f"  {self.undecodable} payloads were not tiltquad samples of schema {schema.SCHEMA_VERSION}")
        lines.append("  no sequence gap" if self.lossless else f"  LOST {self.missing} samples")
        return "\n".join(lines)

    def metadata(self) -> dict[str, str]:
        out = {"schema_version": str(schema.SCHEMA_VERSION), "undecodable": str(self.undecodable),
               "missing": str(self.missing)}
        for key, c in self.channels.items():
            out[key] = json.dumps({"samples": c.samples, "first_seq": c.first_seq, "last_seq": c.last_seq,
                                   "missing": c.missing, "reordered": c.reordered, "gaps": c.gaps})
        return out


class McapFile:
    """One MCAP file of tiltquad samples: each key expression a channel with its topic's JSON Schema,
    each payload decoded and written as JSON at its simulated time, its sequence numbers counted."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES)
        self._writer.start(profile="", library="tiltquad recorder")
        self._file.flush()
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self.channels: dict[str, ChannelStats] = {}
        self.undecodable = 0

    def write(self, key: str, payload: bytes | bytearray) -> None:
        """One payload published on `key`, each of its samples a message; a payload not of this
        schema is counted, not written."""
        try:
            schema.parse_key(key)
            samples = encoding.decode_all(payload)
        except schema.SchemaError:
            self.undecodable += 1
            return
        channel_id = self._channel_ids.get(key)
        if channel_id is None:
            channel_id = self._channel(key, samples[0].topic)
        for sample in samples:
            self.channels[key].add(sample.seq)
            t_ns = sample.time_us * 1000
            data = json.dumps(encoding.to_json_dict(sample), separators=(",", ":")).encode()
            self._writer.add_message(channel_id, log_time=t_ns, data=data, publish_time=t_ns, sequence=sample.seq)

    def flush(self) -> None:
        """What is written so far, to the operating system: a recorder killed now loses only the
        chunk being filled."""
        self._file.flush()

    def add_metadata(self, name: str, metadata: dict[str, str]) -> None:
        self._writer.add_metadata(name, metadata)

    def finish(self, wall_s: float) -> None:
        """Store the report of what was written in wall_s [s] (metadata METADATA_NAME), finish and
        close the file."""
        report = RecordingReport(self.path, dict(self.channels), self.undecodable, wall_s)
        self._writer.add_metadata(METADATA_NAME, report.metadata())
        self._writer.finish()
        self._file.close()

    def _channel(self, key: str, topic: schema.Topic) -> int:
        schema_id = self._schema_ids.get(topic.name)
        if schema_id is None:
            schema_id = self._writer.register_schema(f"tiltquad.{topic.name}", SCHEMA_ENCODING,
                                                     json.dumps(encoding.json_schema(topic)).encode())
            self._schema_ids[topic.name] = schema_id
        system_id, _ = schema.parse_key(key)
        channel_id = self._writer.register_channel(key, MESSAGE_ENCODING, schema_id, {
            "system_id": str(system_id), "topic": topic.name, "schema_version": str(schema.SCHEMA_VERSION)})
        self._channel_ids[key] = channel_id
        self.channels[key] = ChannelStats(key)
        return channel_id


class McapSink:
    """A StatePublisher's sink (gcs_bridge.zenoh_bus.publisher.Sink) that writes the same file as
    `tiltquad record` would have recorded from zenoh, for a lockstep vehicle in this process.

    The payloads are held in memory and the file is written at close (with `metadata`, name ->
    {key: text}, beside the recorder's report): a lockstep run is short, and a run that turns out
    not to need its recording (a campaign's passed scenario) then costs no encoding: `discard()`.
    """

    errors: tuple[type[BaseException], ...] = ()       # nothing to count: appending does not fail

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {}
        self._payloads: list[tuple[str, bytes | bytearray]] = []
        self._keep = True

    def declare(self, key: str, *, event: bool) -> Callable[[bytes | bytearray], None]:
        payloads = self._payloads
        return lambda payload: payloads.append((key, payload))

    def discard(self) -> None:
        """Write no file at close."""
        self._keep = False
        self._payloads.clear()

    def close(self) -> None:
        if not self._keep:
            return
        started = time.monotonic()
        file = McapFile(self.path)
        for key, payload in self._payloads:
            file.write(key, payload)
        for name, metadata in self.metadata.items():
            file.add_metadata(name, metadata)
        file.finish(time.monotonic() - started)
        self._payloads.clear()


class Recorder:
    """Records every tiltquad sample matching `key` seen by `session` into an MCAP file."""

    def __init__(self, session: zs.Session, path: str | Path, *, key: str = schema.selector()) -> None:
        self.session = session
        self.path = Path(path)
        self.key = key
        self._queue: deque[tuple[str, bytes]] = deque()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._subscriber: zs.Subscriber | None = None
        self._file: McapFile | None = None
        self._started = 0.0
        self._wall_s = 0.0
        self._error: BaseException | None = None

    def start(self) -> Recorder:
        self._file = McapFile(self.path)
        self._started = time.monotonic()
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._thread.start()
        self._subscriber = zs.subscribe(self.session, self.key, lambda key, payload: self._queue.append((key, payload)))
        return self

    @property
    def channels(self) -> dict[str, ChannelStats]:
        return self._file.channels if self._file is not None else {}

    @property
    def undecodable(self) -> int:
        return self._file.undecodable if self._file is not None else 0

    @property
    def samples(self) -> int:
        """Samples written so far (the writer may lag the network by a few)."""
        return sum(c.samples for c in list(self.channels.values()))

    def stop(self) -> RecordingReport:
        """Stop subscribing, write what is queued, finish the file, report."""
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
            self._wall_s = time.monotonic() - self._started
            self._file.finish(self._wall_s)
            if self._error is not None:
                raise RuntimeError(f"recorder failed writing {self.path}") from self._error
        return self.report()

    def report(self) -> RecordingReport:
        return RecordingReport(self.path, dict(self.channels), self.undecodable,
                               self._wall_s or time.monotonic() - self._started)

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ----------------------------------------------------------------- writer thread

    def _write_loop(self) -> None:
        queue, write = self._queue, self._file.write
        next_flush = time.monotonic() + FLUSH_S
        try:
            while True:
                try:
                    key, payload = queue.popleft()
                except IndexError:
                    if self._stopping.is_set():
                        return
                    if time.monotonic() >= next_flush:
                        next_flush = time.monotonic() + FLUSH_S
                        self._file.flush()
                    time.sleep(_IDLE_SLEEP_S)
                    continue
                write(key, payload)
        except BaseException as exc:      # reported by stop(); the file is still finished
            self._error = exc


# --------------------------------------------------------------------- reading back


@dataclass
class TopicSeries:
    """One channel of a recording as arrays: time [s] (n,), seq (n,), each field (n, *its shape)."""

    key: str
    time_s: np.ndarray
    seq: np.ndarray
    fields: dict[str, np.ndarray]


@dataclass
class EventRecord:
    time_s: float
    seq: int
    severity: int
    kind: str
    text: str


@dataclass
class VehicleRecording:
    system_id: int
    topics: dict[str, TopicSeries]
    events: list[EventRecord]


class UnfinishedRecording(UserWarning):
    """A recording its recorder did not finish (killed, or the machine stopped): read up to the
    last record written whole."""


def iter_messages(path: str | Path) -> Iterator[tuple[str, dict]]:
    """(channel topic, decoded JSON message) in log-time order, with any MCAP reader.

    A file without its summary (the recorder did not finish it) is read from the start up to the
    first record cut off, with an UnfinishedRecording warning; ValueError for a file that is not
    MCAP at all. The messages are read into memory first (sorted by time)."""
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ValueError(f"{path}: not an MCAP file")
        f.seek(0)
        try:
            messages = list(make_reader(f).iter_messages(log_time_order=True))
        except (McapError, struct.error, EOFError, OSError):       # OSError: shorter than a footer
            f.seek(0)
            messages = _whole_records(f, path)
    for _schema, channel, message in messages:
        yield channel.topic, json.loads(message.data)


def _whole_records(f, path: str | Path) -> list:
    """The messages of an unfinished file, read in order until a record is cut off, sorted by
    log time (the recorder writes them in arrival order)."""
    messages = []
    try:
        for item in NonSeekingReader(f).iter_messages(log_time_order=False):
            messages.append(item)
    except (McapError, struct.error, EOFError):
        pass
    end_s = max((m.log_time for _, _, m in messages), default=0) * 1e-9
    warnings.warn(UnfinishedRecording(f"{path} was not finished by its recorder: {len(messages)} samples "
                                      f"read, up to t = {end_s:.2f} s"), stacklevel=3)
    messages.sort(key=lambda item: item[2].log_time)
    return messages


def read_recording(path: str | Path) -> dict[int, VehicleRecording]:
    """Every vehicle in a recording: system id -> its topics as arrays and its events."""
    rows: dict[str, list[dict]] = {}
    for topic, msg in iter_messages(path):
        rows.setdefault(topic, []).append(msg)
    out: dict[int, VehicleRecording] = {}
    for key, msgs in rows.items():
        system_id, name = schema.parse_key(key)
        rec = out.setdefault(system_id, VehicleRecording(system_id, {}, []))
        if name == "events":
            rec.events = [EventRecord(m["time_us"] * 1e-6, m["seq"], m["severity"], m["kind"], m["text"])
                          for m in msgs]
            continue
        fields = {f.name: np.array([m[f.name] for m in msgs], dtype=float).reshape(len(msgs), *f.shape)  # null: nan
                  for f in schema.TOPICS_BY_NAME[name].fields}
        rec.topics[name] = TopicSeries(key, np.array([m["time_us"] for m in msgs]) * 1e-6,
                                       np.array([m["seq"] for m in msgs], dtype=np.int64), fields)
    return out


def read_report(path: str | Path) -> dict[str, str]:
    """The recorder's own report stored in the file (metadata "tiltquad.recording")."""
    with open(path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == METADATA_NAME:
                return dict(record.metadata)
    raise ValueError(f"{path}: no {METADATA_NAME} metadata (not finished by tiltquad record?)")


# --------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", default=None, help="MCAP file (default tiltquad-<date>-<time>.mcap)")
    parser.add_argument("--system-id", type=int, default=None, help="record only this vehicle (default: all)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds (wall clock)")
    parser.add_argument("--progress", type=float, default=5.0, help="progress line period [s] (0: none)")
    zs.add_client_arguments(parser)


def run(args: argparse.Namespace) -> int:
    path = Path(args.out or datetime.now().strftime("tiltquad-%Y%m%d-%H%M%S.mcap"))
    key = schema.selector(args.system_id)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"tiltquad record: {key} from {', '.join(zs.client_endpoints(args) + args.listen)} -> {path}", flush=True)
    session = zs.open_tool_session("tiltquad record", lambda: zs.client_config(args))
    if session is None:
        return 1
    with session:
        recorder = Recorder(session, path, key=key).start()
        deadline = None if args.duration is None else time.monotonic() + args.duration
        next_progress = time.monotonic() + args.progress
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            stop.wait(0.1)
            if args.progress > 0 and time.monotonic() >= next_progress:
                next_progress += args.progress
                print(f"  {recorder.samples} samples on {len(recorder.channels)} channels", flush=True)
        report = recorder.stop()
    print(report.text(), flush=True)
    if not report.samples:
        print(f"tiltquad record: nothing on {key} arrived (is a vehicle publishing there?)", file=sys.stderr)
        return 1
    return 0
