"""MCAP logs of real and imagined trajectories, readable in Foxglove.

Messages are JSON with JSON-Schema schemas:

* ``skimo.*`` schemas for numbers (steps, losses, states), so Foxglove's Plot panel can read
  paths such as ``/pretrain/val.losses.consistency`` or ``/real/step.state[0]``;
* Foxglove's well-known ``foxglove.SceneUpdate`` (line strips and spheres) for 3D content, e.g.
  the real and imagined Maze paths. Foxglove recognises it by the schema *name*; in JSON every
  field of it must be present, so :func:`line_strip_scene` spells out every field.

Every file carries the run manifest as MCAP metadata (``skimo.run``) and the resolved preset as
an attachment (``config.yaml``); always writing both also avoids the empty summary-offset
groups that strict checkers reject. :class:`McapLog` closes itself on exit and on exceptions
(use it as a context manager; the loops stop on a signal and close it).

Crash safety: the header, the manifest and the preset reach the file at once; messages are
gathered in zstd chunks of up to 1 MiB, and the chunk in progress is finished and handed to the
operating system every ``flush_seconds`` (5 s; a background thread) or every
``flush_messages`` messages (1,000), whichever comes first. A process killed with SIGKILL
therefore keeps every message older than the flush interval (not a power cut: there is no
fsync). :func:`read_messages` and :func:`check_mcap` recover the complete chunks of such a
file; :func:`cut_logs` makes a run's logs end at its checkpoint before a resumed run appends
its own file, and a log that received no message is removed when it is closed.
"""

from __future__ import annotations

import re
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from skimo_cli.fsutil import atomic_open

FLUSH_SECONDS = 5.0  # the chunk in progress reaches the file at least this often ...
FLUSH_MESSAGES = 1000  # ... and after at most this many messages

NUMBERS_SCHEMA = {
    "type": "object",
    "title": "skimo.Numbers",
    "description": "A step counter plus named scalars or arrays of numbers.",
    "properties": {"step": {"type": "integer"}},
    "additionalProperties": True,
}

_VEC3 = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_QUAT = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in ("r", "g", "b", "a")}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}

SCENE_UPDATE_SCHEMA = {
    "type": "object",
    "title": "foxglove.SceneUpdate",
    "description": "Foxglove 3D scene update (subset used by skimo: line strips and spheres).",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": {"type": "object"}},
                    "arrows": {"type": "array", "items": {"type": "object"}},
                    "cubes": {"type": "array", "items": {"type": "object"}},
                    "spheres": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
                        },
                    },
                    "cylinders": {"type": "array", "items": {"type": "object"}},
                    "lines": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {
                                "type": {
                                    "type": "integer",
                                    "description": "0 strip, 1 loop, 2 list",
                                },
                                "pose": _POSE,
                                "thickness": {"type": "number"},
                                "scale_invariant": {"type": "boolean"},
                                "points": {"type": "array", "items": _VEC3},
                                "color": _COLOR,
                                "colors": {"type": "array", "items": _COLOR},
                                "indices": {"type": "array", "items": {"type": "integer"}},
                            },
                        },
                    },
                    "triangles": {"type": "array", "items": {"type": "object"}},
                    "texts": {"type": "array", "items": {"type": "object"}},
                    "models": {"type": "array", "items": {"type": "object"}},
                },
            },
        },
    },
}


def _json_default(obj: Any) -> Any:
    """orjson fallback: non-contiguous or exotic NumPy arrays and scalars."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


def _time(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def line_strip_scene(
    strips: list[tuple[str, list[tuple[float, float]], tuple[float, float, float, float]]],
    timestamp_ns: int,
    frame_id: str = "maze",
    z: float = 0.0,
    thickness: float = 0.08,
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` with one entity per ``(id, [(x, y), ...], rgba)`` strip."""
    ident = {"x": 0.0, "y": 0.0, "z": 0.0}
    pose = {"position": ident, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    entities = []
    for ent_id, points, (r, g, b, a) in strips:
        entities.append(
            {
                "timestamp": _time(timestamp_ns),
                "frame_id": frame_id,
                "id": ent_id,
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False,
                "metadata": [],
                "arrows": [],
                "cubes": [],
                "spheres": [],
                "cylinders": [],
                "lines": [
                    {
                        "type": 0,
                        "pose": pose,
                        "thickness": thickness,
                        "scale_invariant": False,
                        "points": [{"x": float(x), "y": float(y), "z": z} for x, y in points],
                        "color": {"r": r, "g": g, "b": b, "a": a},
                        "colors": [],
                        "indices": [],
                    }
                ],
                "triangles": [],
                "texts": [],
                "models": [],
            }
        )
    return {"deletions": [], "entities": entities}


class McapLog:
    """An MCAP file of JSON messages; channels and schemas are registered on first use.

    ``flush_seconds`` / ``flush_messages`` bound what a killed process loses (see the module
    docstring); ``flush_seconds=None`` leaves the time-based flush out (no thread).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        manifest: dict[str, Any],
        config_yaml: str,
        chunk_size: int = 1 << 20,
        flush_seconds: float | None = FLUSH_SECONDS,
        flush_messages: int = FLUSH_MESSAGES,
    ) -> None:
        if flush_seconds is not None and flush_seconds <= 0:
            raise ValueError(f"flush_seconds must be positive or None (got {flush_seconds})")
        if flush_messages <= 0:
            raise ValueError(f"flush_messages must be positive (got {flush_messages})")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_seconds, self.flush_messages = flush_seconds, flush_messages
        self._fh = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(
            self._fh,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            enable_data_crcs=True,
        )
        self._writer.start(profile="", library="skimo")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0
        now = time.time_ns()
        self._writer.add_metadata(
            "skimo.run", {k: orjson.dumps(v).decode() for k, v in manifest.items()}
        )
        self._writer.add_attachment(
            create_time=now,
            log_time=now,
            name="config.yaml",
            media_type="application/yaml",
            data=config_yaml.encode(),
        )
        self._fh.flush()  # header, manifest and preset are on disk before the first message
        self._closed = False
        self._unflushed = 0  # messages added since the last flush
        self._lock = threading.Lock()  # the writer is used by the caller and the flush thread
        self._flush_error: BaseException | None = None
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if flush_seconds is not None:
            self._flusher = threading.Thread(
                target=self._flush_periodically, name=f"mcap-flush {self.path.name}", daemon=True
            )
            self._flusher.start()

    def _flush_periodically(self) -> None:
        assert self.flush_seconds is not None
        while not self._stop.wait(self.flush_seconds):
            try:
                self.flush()
            except BaseException as e:  # noqa: BLE001 - re-raised by the caller's next call
                self._flush_error = e
                return

    def _raise_flush_error(self) -> None:
        if self._flush_error is not None:
            error, self._flush_error = self._flush_error, None
            raise error

    def flush(self) -> None:
        """Finish the chunk in progress and hand everything written so far to the OS."""
        with self._lock:
            if self._closed or not self._unflushed:
                return
            self._writer.flush()
            self._unflushed = 0

    def _channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        sid = self._schemas.get(schema_name)
        if sid is None:
            sid = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=orjson.dumps(schema)
            )
            self._schemas[schema_name] = sid
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = cid
        return cid

    def log(
        self,
        topic: str,
        message: dict[str, Any],
        *,
        log_time_ns: int,
        schema_name: str = "skimo.Numbers",
        schema: dict[str, Any] | None = None,
    ) -> None:
        """Write one JSON message (NumPy arrays are serialised directly by orjson)."""
        if self._closed:
            raise RuntimeError(f"{self.path} is closed")
        self._raise_flush_error()
        data = orjson.dumps(message, option=orjson.OPT_SERIALIZE_NUMPY, default=_json_default)
        with self._lock:
            cid = self._channel(topic, schema_name, schema or NUMBERS_SCHEMA)
            seq = self._seq.get(cid, 0)
            self._seq[cid] = seq + 1
            self._writer.add_message(
                channel_id=cid,
                log_time=log_time_ns,
                data=data,
                publish_time=log_time_ns,
                sequence=seq,
            )
            self.messages += 1
            self._unflushed += 1
            if self._unflushed >= self.flush_messages:
                self._writer.flush()
                self._unflushed = 0

    def scene(self, topic: str, scene: dict[str, Any], *, log_time_ns: int) -> None:
        self.log(
            topic,
            scene,
            log_time_ns=log_time_ns,
            schema_name="foxglove.SceneUpdate",
            schema=SCENE_UPDATE_SCHEMA,
        )

    def close(self) -> None:
        """Write the summary and close the file (idempotent); a file without messages is
        removed instead, so no run keeps an empty log."""
        if self._closed:
            return
        self._stop.set()
        if self._flusher is not None:
            self._flusher.join()
        with self._lock:
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._fh.close()
                if self.messages == 0:
                    self.path.unlink(missing_ok=True)
        self._raise_flush_error()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_messages(path: str | Path) -> Iterator[tuple[str, str, dict[str, Any], int]]:
    """Yield ``(topic, schema_name, message, log_time_ns)``; recovers complete chunks of an
    unfinished file (after a kill) with the non-seeking reader."""
    with open(path, "rb") as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            reader.get_summary()
            it = reader.iter_messages(log_time_order=False)
            items = list(it)
        except Exception:
            f.seek(0)
            items = []
            try:
                for item in NonSeekingReader(f, validate_crcs=True).iter_messages(
                    log_time_order=False
                ):
                    items.append(item)
            except Exception:
                pass  # a truncated tail chunk: keep everything before it
    for schema, channel, message in items:
        yield (
            channel.topic,
            schema.name if schema else "",
            orjson.loads(message.data),
            message.log_time,
        )


_MAGIC = b"\x89MCAP0\r\n"
_OP_DATA_END = 0x0F
_OP_FOOTER = 0x02


def _verify_whole_file_crcs(raw: bytes) -> str | None:
    """Check the data-section CRC (DataEnd) and the summary CRC (Footer) of a finished file.

    The reader validates chunk CRCs only; a flipped byte in an index or in the summary would
    pass unnoticed without this. Returns a problem description or None.
    """
    if len(raw) < 2 * len(_MAGIC) + 29 or not raw.startswith(_MAGIC) or not raw.endswith(_MAGIC):
        return "missing MCAP magic at the start or end"
    footer = len(raw) - len(_MAGIC) - 29  # opcode(1) + length(8) + 8 + 8 + crc(4)
    op, length = raw[footer], struct.unpack_from("<Q", raw, footer + 1)[0]
    if op != _OP_FOOTER or length != 20:
        return "no footer record"
    summary_start, _offsets, summary_crc = struct.unpack_from("<QQI", raw, footer + 9)
    if (
        summary_start
        and summary_crc
        and zlib.crc32(raw[summary_start : footer + 9 + 16]) != summary_crc
    ):
        return "summary CRC mismatch"
    data_end = (summary_start or footer) - 13  # opcode(1) + length(8) + crc(4)
    if data_end < 0 or raw[data_end] != _OP_DATA_END:
        return "no DataEnd record"
    (data_crc,) = struct.unpack_from("<I", raw, data_end + 9)
    if data_crc and zlib.crc32(raw[:data_end]) != data_crc:
        return "data section CRC mismatch"
    return None


@dataclass
class _Scan:
    """Everything a linear read of a file found, up to its end or its first unreadable byte."""

    size: int = 0
    closed: bool = False  # footer and closing magic read
    chunks: int = 0  # complete chunks (CRC checked)
    end: int = 0  # offset just after the last complete record
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    messages: list[Message] = field(default_factory=list)


def _scan(path: Path) -> _Scan:
    """Read a file record by record, as a killed writer left it: stop at the first record that
    is incomplete or fails its CRC, keeping everything before it."""
    scan = _Scan(size=path.stat().st_size)

    def take(record: Any) -> None:
        if isinstance(record, Schema):
            scan.schemas[record.id] = record
        elif isinstance(record, Channel):
            scan.channels[record.id] = record
        elif isinstance(record, Message):
            scan.messages.append(record)

    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    inner = breakup_chunk(record, validate_crc=True)
                    scan.chunks += 1
                    for r in inner:
                        take(r)
                elif isinstance(record, Metadata):
                    scan.metadata.append(record)
                elif isinstance(record, Attachment):
                    scan.attachments.append(record)
                else:
                    take(record)
                if not isinstance(record, Footer):
                    scan.end = f.tell()
            scan.closed = True
        except Exception:  # noqa: BLE001 - a cut or damaged record: keep what came before
            pass
    return scan


def _last_step(messages: list[tuple[int, bytes]]) -> int | None:
    """The ``step`` field of the latest message that has one (by log time, then file order)."""
    for i in sorted(range(len(messages)), key=lambda i: (messages[i][0], i), reverse=True):
        try:
            step = orjson.loads(messages[i][1]).get("step")
        except (orjson.JSONDecodeError, AttributeError):
            continue
        if isinstance(step, int):
            return step
    return None


def check_mcap(path: str | Path) -> dict[str, Any]:
    """Verify one file: summary present, CRCs valid, message count equals the statistics.

    Returns ``{"path", "ok", "closed", "messages", "topics": {topic: count}, "chunks",
    "last_log_time_ns", "last_step", "unreadable_bytes", "problem"}``. A file its writer never
    closed (a killed run) is not ok; its complete chunks are recovered and counted: messages,
    topics, chunks, the last log time and step they reach, the bytes after them.
    """
    path = Path(path)
    out: dict[str, Any] = {
        "path": str(path),
        "ok": False,
        "closed": False,
        "messages": 0,
        "topics": {},
        "chunks": 0,
        "last_log_time_ns": None,
        "last_step": None,
        "unreadable_bytes": 0,
        "problem": None,
    }
    try:
        raw = path.read_bytes()
        if not raw.endswith(_MAGIC):
            return _report_unclosed(path, out)
        out["closed"] = True
        problem = _verify_whole_file_crcs(raw)
        if problem is not None:
            out["problem"] = problem
            return out
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                out["problem"] = "no summary statistics"
                return out
            topics: dict[str, int] = {}
            times: list[tuple[int, bytes]] = []
            for _schema, channel, msg in reader.iter_messages(log_time_order=False):
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
                times.append((msg.log_time, msg.data))
            stats = summary.statistics
            if len(times) != stats.message_count:
                out["problem"] = (
                    f"{len(times)} messages read but statistics say {stats.message_count}"
                )
                return out
            out.update(
                ok=True,
                messages=len(times),
                topics=topics,
                chunks=stats.chunk_count,
                last_log_time_ns=max((t for t, _ in times), default=None),
                last_step=_last_step(times),
            )
    except Exception as e:  # noqa: BLE001 - any reader failure is a corrupt file
        out["problem"] = f"unreadable: {type(e).__name__}: {e}"
    return out


def _report_unclosed(path: Path, out: dict[str, Any]) -> dict[str, Any]:
    """``check_mcap`` for a file without its closing records: what can be recovered from it."""
    if path.stat().st_size == 0:
        out["problem"] = "empty file (0 bytes): the writer stopped before writing its header"
        return out
    scan = _scan(path)
    if scan.end == 0:
        out["problem"] = "no MCAP header: not an MCAP file, or cut inside its first record"
        out["unreadable_bytes"] = scan.size
        return out
    topics: dict[str, int] = {}
    for m in scan.messages:
        topic = scan.channels[m.channel_id].topic if m.channel_id in scan.channels else "?"
        topics[topic] = topics.get(topic, 0) + 1
    times = [(m.log_time, m.data) for m in scan.messages]
    last_time = max((t for t, _ in times), default=None)
    out.update(
        messages=len(times),
        topics=topics,
        chunks=scan.chunks,
        last_log_time_ns=last_time,
        last_step=_last_step(times),
        unreadable_bytes=scan.size - scan.end,
    )
    reached = (
        f" up to log time {last_time / 1e9:.3f} s (step {out['last_step']})"
        if last_time is not None
        else ""
    )
    out["problem"] = (
        f"not closed cleanly (the run was killed?): {len(times)} messages recovered from "
        f"{scan.chunks} complete chunks{reached}; {scan.size - scan.end} bytes after them "
        "unreadable (`--resume` of the run cuts the file at its checkpoint and closes it)"
    )
    return out


# ----------------------------------------------------------------------------- resume
_LOG_NAME = re.compile(r"^(?P<prefix>.+)-(?P<index>\d+)\.mcap$")


def _log_index(name: str, prefix: str) -> int | None:
    """``NNN`` of ``<prefix>-NNN.mcap``, else None."""
    m = _LOG_NAME.match(name)
    return int(m["index"]) if m and m["prefix"] == prefix else None


def log_files(logs: Path, prefix: str) -> list[tuple[int, Path]]:
    """``(index, path)`` of the ``<prefix>-NNN.mcap`` files in ``logs``, in index order."""
    found = []
    for p in Path(logs).glob(f"{prefix}-*.mcap"):
        index = _log_index(p.name, prefix)
        if index is not None:
            found.append((index, p))
    return sorted(found)


def next_log_path(logs: Path, prefix: str) -> Path:
    """The file a (resumed) run writes next: one index past the highest there."""
    files = log_files(logs, prefix)
    index = files[-1][0] + 1 if files else 0
    return Path(logs) / f"{prefix}-{index:03d}.mcap"


def log_position(log: McapLog) -> dict[str, Any]:
    """Where a log stands, for a checkpoint: flushed first, so the file holds all of it."""
    log.flush()
    return {"file": log.path.name, "messages": log.messages}


def cut_logs(logs: Path, prefix: str, position: dict[str, Any] | None) -> None:
    """Make a run's logs end where its checkpoint was written (``position``, from
    :func:`log_position`), before the resumed run appends a file of its own: the checkpoint's
    file keeps its first ``messages`` messages (rewritten, closed, under a temporary name then
    renamed, when it holds more or was never closed), later files are removed, and so is a file
    left without messages. Without a position (an older checkpoint) nothing changes.
    """
    if not position:
        return
    name, keep = str(position["file"]), int(position["messages"])
    at = _log_index(name, prefix)
    if at is None:
        return
    for index, path in log_files(logs, prefix):
        if index > at:
            path.unlink()
    path = Path(logs) / name
    if path.exists():
        truncate_log(path, keep)


def truncate_log(path: Path, keep: int) -> None:
    """Keep the first ``keep`` messages of ``path`` (in file order) in a cleanly closed file;
    remove the file if none remain. A closed file with exactly ``keep`` messages is left as is."""
    scan = _scan(path)
    if scan.closed and len(scan.messages) == keep:
        return
    kept = scan.messages[:keep]
    if not kept:
        path.unlink()
        return
    with atomic_open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile="", library="skimo")
        for meta in scan.metadata:
            writer.add_metadata(meta.name, meta.metadata)
        for att in scan.attachments:
            writer.add_attachment(
                create_time=att.create_time,
                log_time=att.log_time,
                name=att.name,
                media_type=att.media_type,
                data=att.data,
            )
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for m in kept:
            if m.channel_id not in channel_ids:
                channel = scan.channels[m.channel_id]
                sid = 0
                if channel.schema_id:
                    if channel.schema_id not in schema_ids:
                        schema = scan.schemas[channel.schema_id]
                        schema_ids[channel.schema_id] = writer.register_schema(
                            name=schema.name, encoding=schema.encoding, data=schema.data
                        )
                    sid = schema_ids[channel.schema_id]
                channel_ids[m.channel_id] = writer.register_channel(
                    topic=channel.topic,
                    message_encoding=channel.message_encoding,
                    schema_id=sid,
                    metadata=channel.metadata,
                )
            writer.add_message(
                channel_id=channel_ids[m.channel_id],
                log_time=m.log_time,
                data=m.data,
                publish_time=m.publish_time,
                sequence=m.sequence,
            )
        writer.finish()
