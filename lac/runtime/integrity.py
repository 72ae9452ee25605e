"""Digests of the files LAC writes and later trusts (sha256, checked on every read).

JAX-free and ``onnx``-free: the base install verifies an ONNX artifact with this module alone.

ONNX: the artifact is the serialised ``ModelProto`` followed by one more ``metadata_props`` entry,
``lac_sha256``, holding the sha256 of every byte before it. Protobuf merges a repeated field that
appears again at the end, so the file stays one ordinary ONNX model that other tools open; the
check walks the top-level fields (wire format only), requires the digest entry to be the last one
and the walk to end exactly at the end of the file, and compares the digest.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator

ONNX_DIGEST_KEY = "lac_sha256"
_METADATA_PROPS = 14  # ModelProto.metadata_props
_LEN = 2


class IntegrityError(ValueError):
    """A file's content does not match the digest recorded for it; the message names the file and the fix."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


# ---- protobuf wire format (just enough to walk ModelProto's top level) ------------------------


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("truncated or overlong varint")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            return value, i
        shift += 7


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_field(number: int, payload: bytes) -> bytes:
    return _encode_varint((number << 3) | _LEN) + _encode_varint(len(payload)) + payload


def _top_level_fields(buf: bytes) -> Iterator[tuple[int, int, int, int, int]]:
    """Yield ``(field_number, wire_type, start, payload_start, end)`` for each top-level field."""
    i = 0
    while i < len(buf):
        start = i
        tag, i = _varint(buf, i)
        number, wire = tag >> 3, tag & 7
        if number == 0:
            raise ValueError(f"field number 0 at byte {start}")
        if wire == 0:
            _, i = _varint(buf, i)
            payload = i
        elif wire == 1:
            payload, i = i, i + 8
        elif wire == 5:
            payload, i = i, i + 4
        elif wire == _LEN:
            n, payload = _varint(buf, i)
            i = payload + n
        else:
            raise ValueError(f"wire type {wire} at byte {start}")
        if i > len(buf):
            raise ValueError(f"field {number} at byte {start} runs past the end of the file")
        yield number, wire, start, payload, i


def _string_entry(payload: bytes) -> dict[int, bytes]:
    """Decode a StringStringEntryProto (key = 1, value = 2)."""
    out = {}
    for number, wire, _, p, end in _top_level_fields(payload):
        if wire != _LEN:
            raise ValueError("metadata entry with a non-string field")
        out[number] = payload[p:end]
    return out


def seal_onnx(model: bytes) -> bytes:
    """The artifact's bytes: ``model`` followed by the ``lac_sha256`` metadata entry over ``model``."""
    entry = _len_field(1, ONNX_DIGEST_KEY.encode()) + _len_field(2, sha256_bytes(model).encode())
    return model + _len_field(_METADATA_PROPS, entry)


def onnx_digest_state(data: bytes) -> str:
    """``"ok"``, ``"absent"`` (no digest entry at the end), or raise IntegrityError/ValueError on a mismatch.

    Raises ValueError when the bytes are not a walkable protobuf (truncated or garbled).
    """
    last = None
    for field in _top_level_fields(data):
        last = field
    if last is None:
        raise ValueError("empty file")
    number, wire, start, payload, end = last
    if number != _METADATA_PROPS or wire != _LEN:
        return "absent"
    entry = _string_entry(data[payload:end])
    if entry.get(1) != ONNX_DIGEST_KEY.encode():
        return "absent"
    recorded = entry.get(2, b"").decode("ascii", "replace")
    actual = sha256_bytes(data[:start])
    if recorded != actual:
        raise IntegrityError(f"sha256 {actual[:12]}... of the model does not match the recorded {recorded[:12]}...")
    return "ok"


# ---- JSON descriptions that carry their own digest ----------------------------------------------


def seal_json(record: dict, key: str = "description_sha256") -> dict:
    """``record`` plus ``key`` = sha256 of its canonical JSON (sorted keys, no ``key``)."""
    body = {k: v for k, v in record.items() if k != key}
    return {**body, key: sha256_bytes(json.dumps(body, sort_keys=True).encode())}


def json_digest_ok(record: dict, key: str = "description_sha256") -> bool | None:
    """True if ``record``'s own digest matches, False if not, None if it carries none."""
    if key not in record:
        return None
    body = {k: v for k, v in record.items() if k != key}
    return record[key] == sha256_bytes(json.dumps(body, sort_keys=True).encode())


# ---- C sources (the native artifact) -------------------------------------------------------------

C_SEAL_PREFIX = b"/* lac_sha256: "


def seal_c(source: str) -> str:
    """``source`` followed by a last line ``/* lac_sha256: <hex> */``: the digest of every byte before it."""
    return f"{source}{C_SEAL_PREFIX.decode()}{sha256_bytes(source.encode())} */\n"


def c_digest_state(data: bytes) -> str:
    """``"ok"``, ``"absent"`` (no seal on the last line), or raise IntegrityError on a mismatch."""
    cut = data.rfind(C_SEAL_PREFIX)
    if cut < 0 or not data.endswith(b" */\n"):
        return "absent"
    recorded = data[cut + len(C_SEAL_PREFIX) : -4].decode("ascii", "replace")
    actual = sha256_bytes(data[:cut])
    if recorded != actual:
        raise IntegrityError(f"sha256 {actual[:12]}... of the source does not match the recorded {recorded[:12]}...")
    return "ok"
