"""What the flight service puts on the wire: key expressions, replies, events, samples, JSON.

One module for every shape the Zenoh API carries (docs/zenoh-api.md describes them): the
service builds them, :mod:`bridge.api.server` sends them, :mod:`bridge.api.client` reads them,
:mod:`bridge.api.security` guards their keys. Everything is a plain JSON object on the wire; the
types below are ``TypedDict`` s, so building one costs what building a dict costs (the
loop builds a telemetry sample every few 5 ms ticks).

Key expressions
---------------
Every key is ``<namespace>/<vehicle>/<key>`` with these ``<key>`` s:

========================  =========================================================
``telemetry/state``       put, :class:`StateSample`, at ``telemetry.state_hz``
``telemetry/loop``        put, the loop's timing statistics, at ``telemetry.loop_hz``
``events``                put, :class:`Event`, one per transition or refusal
``cmd/<verb>``            query → :class:`Reply` or :class:`ErrorReply`
``status``, ``schema``    queries
``setpoint``              put, a streamed setpoint (``bridge.flight.commands.Setpoint``)
``mocap``                 put, a motion-capture pose (``bridge.flight.commands.Mocap``)
``alive``                 liveliness token
========================  =========================================================
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import threading
from typing import Any, Literal, TypedDict

__all__ = [
    "NAMESPACE", "STATE", "LOOP", "EVENTS", "STATUS", "SCHEMA", "SETPOINT", "MOCAP", "ALIVE",
    "CMD", "READ_KEYS", "COMMAND_KEYS", "STREAM_KEYS", "Keys",
    "Reply", "ErrorReply", "Event", "StateSample",
    "reply", "error", "event", "state_sample", "is_ok", "to_json_bytes", "Outbox",
]

# -- key expressions (relative to <namespace>/<vehicle>) ---------------------------------
NAMESPACE = "spider"
STATE = "telemetry/state"
LOOP = "telemetry/loop"
EVENTS = "events"
STATUS = "status"
SCHEMA = "schema"
SETPOINT = "setpoint"
MOCAP = "mocap"
ALIVE = "alive"
CMD = "cmd"

#: Keys an observer may read.
READ_KEYS = ("telemetry/**", EVENTS, STATUS, SCHEMA, ALIVE)
#: The streamed inputs (puts an operator sends, the service subscribes to).
STREAM_KEYS = (SETPOINT, MOCAP)
#: Keys only an operator may use.
COMMAND_KEYS = (f"{CMD}/**", *STREAM_KEYS)


@dataclasses.dataclass(frozen=True)
class Keys:
    """Key expressions of one vehicle.

    Parameters
    ----------
    vehicle : str
        Vehicle id (one key chunk).
    namespace : str
        First chunk, ``spider``.
    """

    vehicle: str
    namespace: str = NAMESPACE

    @property
    def root(self) -> str:
        return f"{self.namespace}/{self.vehicle}"

    @property
    def state(self) -> str:
        return f"{self.root}/{STATE}"

    @property
    def loop(self) -> str:
        return f"{self.root}/{LOOP}"

    @property
    def events(self) -> str:
        return f"{self.root}/{EVENTS}"

    @property
    def status(self) -> str:
        return f"{self.root}/{STATUS}"

    @property
    def schema(self) -> str:
        return f"{self.root}/{SCHEMA}"

    @property
    def setpoint(self) -> str:
        return f"{self.root}/{SETPOINT}"

    @property
    def mocap(self) -> str:
        return f"{self.root}/{MOCAP}"

    @property
    def alive(self) -> str:
        return f"{self.root}/{ALIVE}"

    def cmd(self, verb: str) -> str:
        return f"{self.root}/{CMD}/{verb}"


# -- replies ---------------------------------------------------------------------------
class Reply(TypedDict, total=False):
    """A command's success reply (``reply.ok``): ``ok`` and ``mode`` always, then what was
    done (``duration_s``, ``hold``, ``kind``, ``gains``, ``note`` …; docs/zenoh-api.md,
    "Replies")."""

    ok: Literal[True]
    mode: str


class ErrorReply(TypedDict):
    """A refusal (``reply.err``): the reason, and the payload field to blame (dotted path)
    or None."""

    ok: Literal[False]
    error: str
    field: str | None


def reply(mode: str, **done: Any) -> Reply:
    """``{"ok": True, "mode": mode, **done}``."""
    return {"ok": True, "mode": mode, **done}  # type: ignore[typeddict-item]


def error(why: str, field: str | None = None) -> ErrorReply:
    """``{"ok": False, "error": why, "field": field}``."""
    return {"ok": False, "error": why, "field": field}


def is_ok(answer: Any) -> bool:
    """Whether ``answer`` is a success reply (a dict with a true ``ok``)."""
    return isinstance(answer, dict) and bool(answer.get("ok"))


# -- events ----------------------------------------------------------------------------
#: A supervisor event: ``seq`` (numbered by the service), vehicle time ``t`` (s), the
#: modes ``from`` and ``to`` (equal for a refusal or a notice), the ``reason``; and one of
#: the flags ``rejected`` (the refused verb or stream), ``fault`` (a loop or estimator
#: fault), ``link`` (a notice of the link), ``battery`` (a battery warning).
Event = TypedDict("Event", {"seq": int, "t": float, "from": str, "to": str, "reason": str,
                            "rejected": str, "fault": bool, "link": bool, "battery": bool},
                  total=False)


def event(t: float, frm: str, to: str, reason: str, **flag: Any) -> Event:
    """``{"t": t, "from": frm, "to": to, "reason": reason, **flag}`` (the service adds
    ``seq``)."""
    return {"t": t, "from": frm, "to": to, "reason": reason, **flag}  # type: ignore[typeddict-item]


# -- telemetry -------------------------------------------------------------------------
class StateSample(TypedDict):
    """One ``telemetry/state`` sample.

    Attributes
    ----------
    t : float
        Loop (vehicle) time (s, µs resolution).
    x : list of 12 float
        State estimate (docs/model.md §1 order).
    ref : list of 4 float
        Reference ``[x, y, z, ψ]`` (m NED, rad).
    u : list of 4 float
        Rotor command ω² (rad²/s²).
    mode : str
        Supervisor mode.
    seq : int
        Tick count.
    battery_v : float or None
        Battery voltage the vehicle reported last (V); None before the first report.
    """

    t: float
    x: list
    ref: list
    u: list
    mode: str
    seq: int
    battery_v: float | None


def state_sample(t_s: float, x, ref, u, mode: str, seq: int,
                 battery_v: float | None) -> StateSample:
    """Build a :class:`StateSample` from the loop's arrays (copied into lists).

    Parameters
    ----------
    t_s : float
        Loop time (s).
    x : ndarray, shape (12,)
    ref : ndarray, shape (11,)
        The reference vector; its first 4 entries are published.
    u : ndarray, shape (4,)
    mode : str
    seq : int
    battery_v : float or None
    """
    return {"t": round(t_s, 6), "x": x.tolist(), "ref": ref[:4].tolist(), "u": u.tolist(),
            "mode": mode, "seq": seq,
            "battery_v": None if battery_v is None else round(battery_v, 3)}


# -- JSON ------------------------------------------------------------------------------
def _clean(obj: Any) -> Any:
    """Make ``obj`` JSON-safe: arrays to lists, NaN/inf to None, numpy scalars to Python."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _clean(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, bool | int | str) or obj is None:
        return obj
    return str(obj)


def _default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    if hasattr(obj, "name") and hasattr(obj, "value"):  # enums
        return obj.name
    return str(obj)


def to_json_bytes(obj: Any) -> bytes:
    """Serialise to strict JSON (no NaN literals; non-finite floats become ``null``)."""
    try:
        return json.dumps(obj, default=_default, allow_nan=False,
                          separators=(",", ":")).encode()
    except ValueError:
        return json.dumps(_clean(obj), separators=(",", ":")).encode()


# -- the hand-off to the publisher ------------------------------------------------------
class Outbox(collections.deque):
    """A bounded deque of outgoing samples or events: the loop thread appends, a publisher
    (:class:`bridge.api.server.ZenohServer`) pops from the left; each append also sets
    ``ready``, so the publisher wakes at once instead of polling (~0.3 µs in the appending
    thread while it is set, ~1.6 µs when it sets it). Nothing here can block the appending
    thread: a full outbox drops its oldest item.

    Parameters
    ----------
    maxlen : int
        Items kept when nobody pops.
    ready : threading.Event
        Set on every append; several outboxes may share one (a publisher waits on it).

    Attributes
    ----------
    heard : bool
        Whether anyone subscribes to what goes out of it (the publisher keeps it; True
        while no publisher says otherwise). The loop makes no telemetry sample while it is
        False: a fleet's fifty vehicles would make 2500 a second for nobody.
    """

    def __init__(self, maxlen: int, ready: threading.Event) -> None:
        super().__init__((), maxlen)
        self.ready = ready
        self.heard = True

    def append(self, item: Any) -> None:
        super().append(item)
        # Event.set takes a lock (~1.5 µs); an event still set needs none. No wake-up is
        # lost: the publisher clears the event before it drains the outboxes.
        if not self.ready.is_set():
            self.ready.set()
