"""The ``metadata_props`` of an ONNX file without the onnx package or a session.

An ONNX file is a protobuf ``ModelProto``; ``metadata_props`` is its field 14, repeated
``StringStringEntryProto {key = 1, value = 2}``. Only the top-level fields are walked and the
(large) graph field is skipped by its length, so this takes microseconds on any model: the service
reads the metadata before it picks the file a backend loads, and before it imports any runtime.
(:func:`export.onnx_export.read_metadata` reads a file's ``stereo_rcnn.*`` keys with the onnx
package, on the exporting side.)
"""

from __future__ import annotations

from pathlib import Path

from geometry.errors import GeometryError
from service.inference.backends.base import ModelError

_METADATA_PROPS = 14


class OnnxFormatError(GeometryError):
    """Bytes that are not a protobuf message."""


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise OnnxFormatError("truncated or malformed protobuf varint")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7


def _spans(buf: bytes):
    """(start, end, field number, wire type, value) of each field of one message level; value is
    bytes for wire type 2."""
    pos, end = 0, len(buf)
    while pos < end:
        start = pos
        tag, pos = _varint(buf, pos)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            length, pos = _varint(buf, pos)
            if pos + length > end:
                raise OnnxFormatError("truncated protobuf field")
            value, pos = buf[pos:pos + length], pos + length
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise OnnxFormatError(f"unsupported protobuf wire type {wire}")
        yield start, pos, number, wire, value


def _fields(buf: bytes):
    """(field number, wire type, value) of one message level; value is bytes for wire type 2."""
    for _, _, number, wire, value in _spans(buf):
        yield number, wire, value


def parse_metadata(data: bytes) -> dict[str, str]:
    """``metadata_props`` of the ONNX ``ModelProto`` in ``data`` as a dict (later keys win)."""
    out: dict[str, str] = {}
    view = memoryview(data)
    for number, wire, value in _fields(view):
        if number != _METADATA_PROPS or wire != 2:
            continue
        entry = {n: bytes(v).decode("utf-8", "replace") for n, w, v in _fields(value) if w == 2}
        out[entry.get(1, "")] = entry.get(2, "")
    return out


def model_metadata(data: bytes, path: Path) -> dict[str, str]:
    """The model file's metadata_props; :class:`ModelError` if it is not an ONNX protobuf."""
    try:
        return parse_metadata(data)
    except OnnxFormatError as exc:
        raise ModelError(f"{path}: not an ONNX model ({exc})") from None


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _length_delimited(number: int, payload: bytes) -> bytes:
    return _encode_varint(number << 3 | 2) + _encode_varint(len(payload)) + payload


def with_metadata(data: bytes, updates: dict[str, str | None]) -> bytes:
    """The ONNX file ``data`` with the ``metadata_props`` entries ``updates`` set (an existing
    entry of the same key is replaced; a value None removes the key; every other field is kept
    byte for byte)."""
    view = memoryview(data)
    out = bytearray()
    for start, end, number, wire, value in _spans(view):
        if number == _METADATA_PROPS and wire == 2:
            key = next((bytes(v).decode("utf-8", "replace") for n, w, v in _fields(value) if n == 1 and w == 2), "")
            if key in updates:
                continue
        out += view[start:end]
    for key, value in updates.items():
        if value is None:
            continue
        entry = _length_delimited(1, key.encode("utf-8")) + _length_delimited(2, value.encode("utf-8"))
        out += _length_delimited(_METADATA_PROPS, entry)
    return bytes(out)
