"""Hostile payloads for the Zenoh edge: seeded, each invalid *by construction*.

Used by ``tests/test_command_fuzz.py`` (a few thousand, in the suite) and
``python -m bench fuzz`` (10,000+). Every payload breaks the API contract of
``docs/zenoh-api.md`` in one known way, so the oracle is the contract, not the parser
under test: a payload that is accepted is a bug.

Kinds (``KINDS``): ``random_bytes`` (never starting with JSON whitespace or ``{``),
``not_utf8``, ``foreign_whitespace`` (a valid object wrapped in or replaced by
non-JSON whitespace: U+000B, U+000C, U+001C…U+001F, U+0085, U+00A0, U+2003, U+FEFF),
``extra_field`` (a valid object plus an unknown key: the schemas forbid extras),
``wrong_type`` (a field's value replaced by a string, list, object, null, bool, NaN,
Infinity or 1e400), ``not_object`` (JSON that is not an object), ``nested`` (an object
nested 10,000 deep), ``oversized`` (> 4096 bytes), ``truncated`` (a valid object cut short).
"""

from __future__ import annotations

import json

import numpy as np

__all__ = ["KINDS", "VALID", "hostile_payloads", "send_payload", "new_tally"]

#: One valid payload per stream/verb (what the hostile ones are made from).
VALID: dict[str, dict] = {
    "arm": {}, "disarm": {}, "land": {}, "hold": {}, "stop": {}, "kill": {},
    "takeoff": {"altitude_m": 1.0},
    "goto": {"x_m": 0.1, "y_m": 0.0, "z_m": -1.0, "yaw_rad": 0.0},
    "trajectory": {"kind": "figure8", "ax_m": 0.5, "ay_m": 0.5, "z_m": -1.0},
    "gains": {"path": "gains/sched-1deg-vel.npz"},
    "setpoint": {"x_m": 0.0, "y_m": 0.0, "z_m": -1.0},
    "mocap": {"t_s": 1.0, "pos_ned_m": [0.0, 0.0, -1.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]},
}

KINDS = ("random_bytes", "not_utf8", "foreign_whitespace", "extra_field", "wrong_type",
         "not_object", "nested", "oversized", "truncated")

_FOREIGN_WS = ["\x0b", "\x0c", "\x1c", "\x1d", "\x1e", "\x1f", "\x85", "\xa0", "\u2003",
               "\ufeff", "\u3000"]
# wrong for a number field (no null: optional fields take it) / for a string field
_WRONG = ['"x"', "[]", "{}", "true", "NaN", "Infinity", "-Infinity", "1e400", '"1.0"',
          "[1.0]"]
_WRONG_FOR_STR = ["[]", "{}", "1", "true", "2.5", '["a"]']
_BAD_START = bytes(b for b in range(256) if b not in b" \t\n\r{")


def _one(rng: np.random.Generator, target: str, kind: str) -> bytes:
    base = VALID[target]
    text = json.dumps(base)
    if kind == "random_bytes":
        n = int(rng.integers(1, 300))
        body = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        return bytes([_BAD_START[int(rng.integers(len(_BAD_START)))]]) + body
    if kind == "not_utf8":
        return b"{\"x_m\": \"" + bytes([0xFF, 0xFE, int(rng.integers(0x80, 0xC0))]) + b"\"}"
    if kind == "foreign_whitespace":
        ws = "".join(_FOREIGN_WS[int(i)] for i in rng.integers(0, len(_FOREIGN_WS),
                                                               int(rng.integers(1, 4))))
        where = int(rng.integers(3))
        s = ws if where == 0 else (ws + text if where == 1 else text + ws)
        return s.encode()
    if kind == "extra_field":
        d = dict(base)
        d["zz_" + str(int(rng.integers(1000)))] = 1
        return json.dumps(d).encode()
    if kind == "wrong_type":
        d = dict(base)
        keys = [k for k in d if k != "kind"] or ["altitude_m"]
        k = keys[int(rng.integers(len(keys)))]
        wrong = _WRONG_FOR_STR if isinstance(d.get(k), str) else _WRONG
        d[k] = "__WRONG__"  # fieldless verbs: an unknown field, itself wrong
        return json.dumps(d).replace('"__WRONG__"', wrong[int(rng.integers(len(wrong)))]
                                     ).encode()
    if kind == "not_object":
        return ["[]", "1", '"s"', "null", "true", "[{}]", "2.5"][int(rng.integers(7))].encode()
    if kind == "nested":
        depth = 10000
        return ('{"a":' + "[" * depth + "]" * depth + "}").encode()
    if kind == "oversized":
        pad = "x" * (4096 + int(rng.integers(1, 2000)))
        d = dict(base)
        d["pad"] = pad
        return json.dumps(d).encode()
    if kind == "truncated":
        cut = int(rng.integers(1, max(2, len(text) - 1))) if len(text) > 2 else 1
        return text[:cut].encode() if text[:cut] != "{}" else b"{"
    raise ValueError(f"unknown kind {kind!r}")


def hostile_payloads(seed: int, n: int, targets: list[str] | None = None
                     ) -> list[tuple[str, str, bytes]]:
    """``n`` hostile payloads as ``(target, kind, bytes)``, round-robin over targets and
    kinds, seeded (the same list for the same arguments)."""
    rng = np.random.default_rng(seed)
    targets = list(targets or VALID)
    out = []
    for i in range(n):
        target = targets[i % len(targets)]
        kind = KINDS[(i // len(targets)) % len(KINDS)]
        out.append((target, kind, _one(rng, target, kind)))
    return out


def new_tally() -> dict[str, int]:
    """Counts :func:`send_payload` keeps: accepted, refused, unanswered, streamed."""
    return {"accepted": 0, "refused": 0, "unanswered": 0, "streamed": 0}


def send_payload(vehicle, target: str, raw: bytes, tally: dict[str, int],
                 timeout_s: float = 5.0) -> None:
    """Send one payload: a put for ``setpoint``/``mocap`` (no reply), else a command
    query, its outcome counted in ``tally`` (see :func:`new_tally`).

    Parameters
    ----------
    vehicle : bridge.api.client.Vehicle
        An open client.
    """
    from bridge.api.client import CommandRejected, VehicleUnavailable

    if target in ("setpoint", "mocap"):
        vehicle.session.put(f"{vehicle.keys.root}/{target}", raw)
        tally["streamed"] += 1
        return
    try:
        vehicle.command_raw(target, raw, timeout_s=timeout_s)
        tally["accepted"] += 1
    except CommandRejected:
        tally["refused"] += 1
    except VehicleUnavailable:
        tally["unanswered"] += 1
