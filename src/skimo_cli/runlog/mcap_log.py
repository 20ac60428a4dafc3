"""MCAP logs of real and imagined trajectories, readable in Foxglove.

Messages are JSON with JSON-Schema schemas:

* ``skimo.*`` schemas for numbers (steps, losses, states), so Foxglove's Plot panel can read
  paths such as ``/pretrain/val.losses.consistency`` or ``/real/step.state[0]``;
* Foxglove's well-known ``foxglove.SceneUpdate`` (line strips and spheres) for 3D content, e.g.
  the real and imagined Maze paths. Foxglove recognises it by the schema *name*; in JSON every
  field of it must be present, so :func:`line_strip_scene` spells out every field.

Every file carries the run manifest as MCAP metadata (``skimo.run``) and the resolved preset as
an attachment (``config.yaml``); always writing both also avoids the empty summary-offset
groups that strict checkers reject. Files are written in 1 MiB zstd chunks, so after a kill
every complete chunk stays readable (:func:`read_messages` falls back to the non-seeking
reader), and :class:`McapLog` closes itself on exit and on exceptions (use it as a context
manager; the loops also close it from their signal handlers).
"""

from __future__ import annotations

import struct
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import orjson
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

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
    """An MCAP file of JSON messages; channels and schemas are registered on first use."""

    def __init__(
        self,
        path: str | Path,
        *,
        manifest: dict[str, Any],
        config_yaml: str,
        chunk_size: int = 1 << 20,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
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
        self._closed = False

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
        cid = self._channel(topic, schema_name, schema or NUMBERS_SCHEMA)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        data = orjson.dumps(message, option=orjson.OPT_SERIALIZE_NUMPY, default=_json_default)
        self._writer.add_message(
            channel_id=cid, log_time=log_time_ns, data=data, publish_time=log_time_ns, sequence=seq
        )
        self.messages += 1

    def scene(self, topic: str, scene: dict[str, Any], *, log_time_ns: int) -> None:
        self.log(
            topic,
            scene,
            log_time_ns=log_time_ns,
            schema_name="foxglove.SceneUpdate",
            schema=SCENE_UPDATE_SCHEMA,
        )

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._fh.close()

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


def check_mcap(path: str | Path) -> dict[str, Any]:
    """Verify one file: summary present, CRCs valid, message count equals the statistics.

    Returns ``{"path", "ok", "messages", "topics": {topic: count}, "problem"}``.
    """
    path = Path(path)
    out: dict[str, Any] = {
        "path": str(path),
        "ok": False,
        "messages": 0,
        "topics": {},
        "problem": None,
    }
    try:
        problem = _verify_whole_file_crcs(path.read_bytes())
        if problem is not None:
            out["problem"] = problem
            return out
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                out["problem"] = "no summary (file not closed: the run was killed?)"
                return out
            topics: dict[str, int] = {}
            n = 0
            for _schema, channel, _msg in reader.iter_messages(log_time_order=False):
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
                n += 1
            if n != summary.statistics.message_count:
                out["problem"] = (
                    f"{n} messages read but statistics say {summary.statistics.message_count}"
                )
                return out
            out.update(ok=True, messages=n, topics=topics)
    except Exception as e:  # noqa: BLE001 - any reader failure is a corrupt file
        out["problem"] = f"unreadable: {type(e).__name__}: {e}"
    return out
