"""The play page's socket protocol: validation of what the browser sends, packing of what it gets.

Transport: one WebSocket at `/ws` (tornado). Client → server messages are JSON text objects of at
most `MAX_MESSAGE_BYTES` bytes with a `type` and that type's fields only (`MESSAGES`); anything else
— binary, malformed JSON, an unknown type or key, a wrong type or range — raises `ProtocolError`,
whose one-line text the server sends back as `{"type": "error", "error": ...}` while it keeps serving.
Nothing a client sends names a file: recordings go to the folder the server was started with, under
names the server makes.

Server → client: JSON text messages (`hello`, `state`, `status`, `error`, `busy`, `recorded`) and one
binary message per generated step, `pack_frame`:

    uint32 big-endian n | n bytes of UTF-8 JSON header | model frame H·W·3 RGB | [real frame H·W·3 RGB]

The header carries step, start id, K, context length, action, the model frame's hash and whether a
real frame follows (docs/play.md lists every field).
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dreamer4.envs.crafter import DOMAINS
from dreamer4.play.keymap import KEYMAP

MAX_MESSAGE_BYTES = 1024  # larger messages get an error reply and are ignored
HARD_MAX_MESSAGE_BYTES = 64 * 1024  # beyond this tornado closes the socket with 1009 (message too big)
KS = (1, 2, 4, 8)  # the page's K selector (intersected with the model's valid step counts)
MAX_FPS = 120
MAX_SEED = 2**31 - 1

# type → {field: (python type, required)}; a field's value is further checked in `_check_value`.
MESSAGES: dict[str, dict[str, tuple[type, bool]]] = {
    "key": {"key": (str, True), "down": (bool, True)},  # a game key (keymap.KEYMAP) down or up
    "release": {},  # every key up (the page lost focus)
    "reset": {"seed": (int, False)},  # a new start context: the given world seed, else the next one
    "restart": {},  # the current start context again, same generation noise
    "pause": {"on": (bool, True)},
    "step": {},  # one step while paused
    "set": {"k": (int, False), "fps": (int, False), "domain": (str, False), "real": (bool, False)},
    "record": {"on": (bool, True)},
}


class ProtocolError(ValueError):
    """A client message the server does not act on; the text is the one-line reply."""


@dataclass(frozen=True)
class Message:
    type: str
    fields: dict[str, Any] = field(default_factory=dict)


def _type_name(t: type) -> str:
    return {str: "a string", bool: "true or false", int: "an integer"}[t]


def _check_value(kind: str, name: str, value: Any, valid_ks: tuple[int, ...]) -> None:
    if kind == "key" and name == "key" and value not in KEYMAP:
        raise ProtocolError(f"key {value[:16]!r} is not a game key; game keys: {' '.join(KEYMAP)}")
    if name == "seed" and not 0 <= value <= MAX_SEED:
        raise ProtocolError(f"reset.seed must lie in [0, {MAX_SEED}]")
    if name == "k" and value not in valid_ks:
        raise ProtocolError(f"set.k={value} is not offered; valid: {', '.join(map(str, valid_ks))}")
    if name == "fps" and not 1 <= value <= MAX_FPS:
        raise ProtocolError(f"set.fps={value} must lie in [1, {MAX_FPS}]")
    if name == "domain" and value not in DOMAINS:
        raise ProtocolError(f"set.domain={value[:16]!r} is not a domain; valid: {', '.join(DOMAINS)}")


def parse_message(data: str | bytes, valid_ks: tuple[int, ...] = KS) -> Message:
    """One client message → `Message`, or `ProtocolError` with a one-line reason."""
    if isinstance(data, bytes):
        raise ProtocolError(f"binary messages are not accepted ({len(data)} bytes); send JSON text")
    size = len(data.encode("utf-8", "surrogatepass"))
    if size > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {size} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit; ignored")
    try:
        obj = json.loads(data, parse_constant=_reject_constant)
    except (json.JSONDecodeError, ValueError, RecursionError) as e:
        raise ProtocolError(f"malformed JSON: {str(e).splitlines()[0][:120]}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"a message must be a JSON object with a 'type', got {type(obj).__name__}")
    kind = obj.get("type")
    if not isinstance(kind, str) or kind not in MESSAGES:
        shown = repr(kind[:24]) if isinstance(kind, str) else repr(kind) if kind is None else "a non-string"
        raise ProtocolError(f"unknown message type {shown}; valid types: {', '.join(MESSAGES)}")
    schema = MESSAGES[kind]
    unknown = [k for k in obj if k != "type" and k not in schema]
    if unknown:
        names = ", ".join(repr(k[:24]) for k in unknown[:4])
        valid = ", ".join(schema) or "none"
        raise ProtocolError(f"{kind}: unknown key(s) {names}; valid keys: {valid}")
    fields = {}
    for name, (t, required) in schema.items():
        if name not in obj:
            if required:
                raise ProtocolError(f"{kind}: missing {name!r} ({_type_name(t)})")
            continue
        value = obj[name]
        # bool is an int in Python; JSON true must not pass as an integer, nor 1 as true.
        if type(value) is not t:
            raise ProtocolError(f"{kind}.{name} must be {_type_name(t)}, got {json.dumps(value)[:24]}")
        _check_value(kind, name, value, valid_ks)
        fields[name] = value
    if kind == "set" and not fields:
        raise ProtocolError(f"set: give at least one of {', '.join(schema)}")
    return Message(kind, fields)


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


# --------------------------------------------------------------------------- server → client


def pack_frame(header: dict, model: np.ndarray, real: np.ndarray | None = None) -> bytes:
    """One binary frame message (module docstring); frames are (H, W, 3) uint8."""
    for name, img in (("model", model), ("real", real)):
        if img is not None:
            assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3, \
                f"{name} frame must be (H, W, 3) uint8, got {img.dtype} {img.shape}"
    head = json.dumps({**header, "h": model.shape[0], "w": model.shape[1], "real": real is not None},
                      separators=(",", ":")).encode()
    parts = [struct.pack(">I", len(head)), head, np.ascontiguousarray(model).tobytes()]
    if real is not None:
        parts.append(np.ascontiguousarray(real).tobytes())
    return b"".join(parts)


def unpack_frame(data: bytes) -> tuple[dict, np.ndarray, np.ndarray | None]:
    """Inverse of `pack_frame` (tests and tools)."""
    (n,) = struct.unpack(">I", data[:4])
    header = json.loads(data[4:4 + n])
    h, w = header["h"], header["w"]
    size = h * w * 3
    body = data[4 + n:]
    model = np.frombuffer(body[:size], np.uint8).reshape(h, w, 3)
    real = np.frombuffer(body[size:2 * size], np.uint8).reshape(h, w, 3) if header["real"] else None
    return header, model, real


def finite(x: float) -> float | None:
    """A float for a JSON header (NaN/inf → null: browsers' JSON.parse rejects them)."""
    return x if math.isfinite(x) else None
