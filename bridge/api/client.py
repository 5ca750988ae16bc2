"""Typed Python client of the flight service's Zenoh API.

Example
-------
>>> with Vehicle("spider1", connect="tcp/127.0.0.1:7447") as v:   # doctest: +SKIP
...     v.arm(); v.takeoff(1.0); v.wait_for_mode("HOLD", 20)
...     v.trajectory("figure8", ax_m=2, ay_m=2, period_s=10, duration_s=62.8)
...     v.wait_for_mode("HOLD", 120); v.land(); v.wait_for_mode("DISARMED", 30)

Errors
------
:class:`CommandRejected`
    The service answered with an error reply (``error``, ``field``); nothing was changed.
:class:`VehicleUnavailable`
    Nothing answered: no session could be opened to the endpoint, or no service replied on
    the key expression within the timeout (the message names both).
:class:`AccessDenied`
    The vehicle is alive (its ``alive`` token is visible) but a command got no reply: the
    access-control policy dropped it (this identity is an observer).
:class:`AuthenticationFailed`
    The endpoint accepts TCP connections but the Zenoh handshake failed: wrong user or
    password (a peer would otherwise open silently with zero peers).

Every blocking call has an ``async`` twin on :class:`AsyncVehicle` (run in a worker thread
with :func:`asyncio.to_thread`).
"""

from __future__ import annotations

import asyncio
import collections
import json
import math
import os
import queue
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import zenoh

from bridge.api.security import ClosedAtExit, session_config, to_json5
from bridge.api.server import alive_tokens
from bridge.wire import NAMESPACE, Keys, error

__all__ = [
    "Vehicle",
    "AsyncVehicle",
    "ClientError",
    "CommandRejected",
    "VehicleUnavailable",
    "AccessDenied",
    "AuthenticationFailed",
    "ServiceGone",
    "DuplicateVehicle",
    "list_vehicles",
]


#: Clients with an open session, closed at interpreter exit: a process that exits with a
#: declared callback subscriber and an unclosed session hangs forever
#: (docs/platform-notes.md, the Zenoh section).
_OPEN = ClosedAtExit("close")


#: The error reply Zenoh itself gives a query that reached a queryable which did not
#: answer before the query's timeout (not JSON: no service wrote it).
ZENOH_TIMEOUT = b"Timeout"


class ClientError(RuntimeError):
    """Base class of the client's errors."""


class CommandRejected(ClientError):
    """The service refused a command.

    Attributes
    ----------
    error : str
        The service's reason.
    field : str or None
        The offending payload field, when there is one.
    reply : dict
        The whole error reply.
    """

    def __init__(self, verb: str, error: str, field: str | None = None,
                 reply: dict | None = None) -> None:
        self.verb = verb
        self.error = error
        self.field = field
        self.reply = reply or {}
        where = f" (field {field})" if field else ""
        super().__init__(f"{verb} rejected: {error}{where}")


class VehicleUnavailable(ClientError):
    """No service answered (or no session could be opened)."""


class ServiceGone(VehicleUnavailable):
    """The service was there (its ``alive`` liveliness token was seen) and is gone: the
    token vanished — at once when the service process ends, within the Zenoh lease when
    its host or network vanishes."""


class DuplicateVehicle(ClientError):
    """More than one service answered for one vehicle id: the operator cannot tell which
    vehicle a command reached."""


class AccessDenied(VehicleUnavailable):
    """The vehicle is alive but the command got no reply: the access policy dropped it."""


class AuthenticationFailed(VehicleUnavailable):
    """The Zenoh handshake with the endpoint failed (wrong user or password)."""


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _tcp_reachable(endpoint: str, timeout_s: float = 0.5) -> bool | None:
    """True/False whether a ``tcp/`` or ``tls/`` endpoint accepts TCP; None for others."""
    proto, _, addr = endpoint.partition("/")
    if proto not in ("tcp", "tls"):
        return None
    host, _, port = addr.rpartition(":")
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port.split("#")[0])), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


class Vehicle:
    """Blocking client of one vehicle.

    Parameters
    ----------
    vehicle : str
        Vehicle id (``spider1``): keys are ``<namespace>/<vehicle>/…``.
    connect : str or list of str
        Endpoint(s) of the service or of a router (``tcp/127.0.0.1:7447``).
    timeout_s : float
        Default timeout of every call (s), and of opening the session.
    user, password : str or None
        usrpwd credentials; default from ``SPIDER_HIL_ZENOH_USER`` /
        ``SPIDER_HIL_ZENOH_PASSWORD``.
    mode : {"client", "peer"}
        Zenoh mode of this session. Both fail loudly on a wrong password.
    namespace : str
        First key chunk.
    session : zenoh.Session or None
        Share an already open session (several vehicles, one connection); it is not closed
        by :meth:`close`.
    tls_root_ca : str or None
        CA certificate (PEM) that signed the service's/router's certificate, for
        ``tls/host:port`` endpoints; default ``$SPIDER_HIL_ZENOH_TLS_ROOT_CA``.
    tls_cert, tls_key : str or None
        This client's certificate and key (PEM) when the listener requires mTLS.
    """

    def __init__(
        self,
        vehicle: str = "spider1",
        connect: str | list[str] = "tcp/127.0.0.1:7447",
        timeout_s: float = 2.0,
        user: str | None = None,
        password: str | None = None,
        *,
        mode: str = "client",
        namespace: str = NAMESPACE,
        session: zenoh.Session | None = None,
        tls_root_ca: str | os.PathLike | None = None,
        tls_cert: str | os.PathLike | None = None,
        tls_key: str | os.PathLike | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.endpoints = [connect] if isinstance(connect, str) else list(connect)
        self.timeout_s = float(timeout_s)
        self.user = user if user is not None else os.environ.get("SPIDER_HIL_ZENOH_USER")
        self.password = (password if password is not None
                         else os.environ.get("SPIDER_HIL_ZENOH_PASSWORD"))
        self.mode = mode
        ca = tls_root_ca if tls_root_ca is not None else \
            os.environ.get("SPIDER_HIL_ZENOH_TLS_ROOT_CA")
        tls = {"root_ca_certificate": ca, "connect_certificate": tls_cert,
               "connect_private_key": tls_key, "enable_mtls": bool(tls_cert)}
        self.tls = {k: str(v) if isinstance(v, os.PathLike) else v
                    for k, v in tls.items() if v}
        self.keys = Keys(vehicle, namespace)
        self._session = session
        self._own_session = session is None
        self._decls: list[Any] = []
        self._state_lock = threading.Condition()
        self._latest: dict | None = None
        self._state_count = 0
        self._state_callbacks: list[Callable[[dict], None]] = []
        self._events: queue.Queue = queue.Queue(maxsize=10000)
        self._state_sub = None
        self._sub_lock = threading.Lock()  # not _state_lock: zenoh's callbacks take that one
        self._setpoint_pub = None
        #: the ``alive`` token: seen (monotonic time of the newest PUT), gone since (DELETE)
        self._alive_seen_at: float | None = None
        self._gone_at: float | None = None

    # ------------------------------------------------------------------ session
    def open(self) -> Vehicle:
        """Open the session (idempotent).

        Raises
        ------
        AuthenticationFailed
            The endpoint is reachable but refused our credentials.
        VehicleUnavailable
            Nothing reachable at the endpoint(s) within ``timeout_s``.
        """
        if self._session is not None:
            if not self._decls:
                self._declare()
                _OPEN.add(self)
            return self
        cfg = session_config(self.mode, connect=self.endpoints,
                             connect_timeout_s=self.timeout_s,
                             user=self.user, password=self.password, tls=self.tls or None)
        try:
            self._session = zenoh.open(zenoh.Config.from_json5(to_json5(cfg)))
        except Exception as exc:
            raise self._open_error(exc) from None
        info = self._session.info
        if not list(info.peers_zid()) and not list(info.routers_zid()):
            # A peer that failed its handshake opens with zero peers: never fly like that.
            self._session.close()
            self._session = None
            raise self._open_error(None)
        self._declare()
        _OPEN.add(self)
        return self

    def _open_error(self, exc: Exception | None) -> VehicleUnavailable:
        eps = ", ".join(self.endpoints)
        reachable = [_tcp_reachable(ep) for ep in self.endpoints]
        detail = f": {str(exc).split(' at /', 1)[0]}" if exc is not None else ""
        if any(r is True for r in reachable):
            who = f"user {self.user!r}" if self.user else "no credentials"
            tls = any(ep.startswith("tls/") for ep in self.endpoints)
            hint = (" or TLS not trusted (check --tls-ca / $SPIDER_HIL_ZENOH_TLS_ROOT_CA)"
                    if tls else "")
            return AuthenticationFailed(
                f"zenoh handshake with {eps} failed with {who}: wrong user or password"
                f"{hint} (or the endpoint is not a zenoh node){detail}")
        return VehicleUnavailable(
            f"cannot reach {eps} within {self.timeout_s:g} s: nothing is listening there "
            f"(is `spider-hil serve` or `spider-hil router` running?){detail}")

    def _declare(self) -> None:
        s = self._session
        assert s is not None
        # telemetry/state is subscribed to on first use (_want_state), not here
        self._decls.append(s.declare_subscriber(self.keys.events, self._on_event))
        self._decls.append(s.liveliness().declare_subscriber(self.keys.alive, self._on_alive,
                                                             history=True))
        self._setpoint_pub = s.declare_publisher(
            self.keys.setpoint, encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME, express=True)
        self._decls.append(self._setpoint_pub)

    def close(self) -> None:
        """Undeclare everything and close the session (if this client opened it)."""
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls.clear()
        self._state_sub = None
        _OPEN.discard(self)
        if self._session is not None and self._own_session:
            try:
                self._session.close()
            finally:
                self._session = None

    def __enter__(self) -> Vehicle:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            self.open()
        assert self._session is not None
        return self._session

    # ------------------------------------------------------------------ subscriptions
    def _want_state(self) -> None:
        """Subscribe to ``telemetry/state`` (opening the session first), once.

        A client subscribes when it first asks for telemetry (:meth:`latest_state`,
        :meth:`wait_for_state`, :meth:`subscribe_state`, :meth:`wait_for_mode`), not when
        it opens: a client that only commands and reads ``status`` then costs the service
        no network put per sample, and itself no decode (50 vehicles at 50 Hz are 2500
        samples a second; docs/BENCHMARKS.md, 2026-12-21)."""
        session = self.session  # opens
        with self._sub_lock:
            if self._state_sub is None:
                self._state_sub = session.declare_subscriber(self.keys.state, self._on_state)
                self._decls.append(self._state_sub)

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            st = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._state_lock:
            self._latest = st
            self._state_count += 1
            self._state_lock.notify_all()
        for cb in list(self._state_callbacks):
            try:
                cb(st)
            except Exception:  # a user callback must not kill zenoh's thread
                pass

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._state_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive_seen_at, self._gone_at = time.monotonic(), None
            elif self._alive_seen_at is not None:
                self._gone_at = time.monotonic()
            self._state_lock.notify_all()

    @property
    def gone(self) -> str | None:
        """Why the service is gone (its ``alive`` token was seen and vanished), or None."""
        t = self._gone_at
        if t is None:
            return None
        return (f"the service of {self.vehicle} is gone: its liveliness token "
                f"{self.keys.alive} vanished {time.monotonic() - t:.1f} s ago (the service "
                "stopped, or its host or network went away)")

    def check_alive(self) -> None:
        """Raise :class:`ServiceGone` when the service's ``alive`` token vanished."""
        why = self.gone
        if why is not None:
            raise ServiceGone(why)

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        try:
            self._events.put_nowait(ev)
        except queue.Full:  # nobody reads events: keep the newest
            try:
                self._events.get_nowait()
                self._events.put_nowait(ev)
            except (queue.Empty, queue.Full):
                pass

    def subscribe_state(self, callback: Callable[[dict], None]) -> Callable[[], None]:
        """Call ``callback(state_dict)`` for every ``telemetry/state`` sample.

        The callback runs on a zenoh thread: keep it short. Returns a function that
        unsubscribes it.
        """
        self._state_callbacks.append(callback)
        self._want_state()
        return lambda: self._state_callbacks.remove(callback)

    def latest_state(self) -> dict | None:
        """The newest ``telemetry/state`` sample received, or None (the first call
        subscribes: samples are received from then on)."""
        self._want_state()
        with self._state_lock:
            return self._latest

    def wait_for_state(self, timeout_s: float | None = None) -> dict:
        """Block until a new state sample arrives; raise :class:`VehicleUnavailable`."""
        self._want_state()
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        with self._state_lock:
            n = self._state_count
            while self._state_count == n:
                self.check_alive()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise VehicleUnavailable(
                        f"no telemetry on {self.keys.state} via {', '.join(self.endpoints)} "
                        f"within {timeout:g} s")
                self._state_lock.wait(left)
            assert self._latest is not None
            return self._latest

    def events(self, timeout_s: float | None = None) -> Iterator[dict]:
        """Iterate supervisor events as they arrive; stops after ``timeout_s`` of silence
        (None: the client's timeout; ``math.inf``: forever)."""
        self.session  # noqa: B018
        timeout = self.timeout_s if timeout_s is None else timeout_s
        while True:
            try:
                yield self._events.get(timeout=None if math.isinf(timeout) else timeout)
            except queue.Empty:
                return

    def wait_for_mode(self, mode: str | tuple[str, ...], timeout_s: float) -> dict:
        """Block until telemetry (or ``status``) shows the supervisor in ``mode``.

        Parameters
        ----------
        mode : str or tuple of str
            Supervisor state name(s), e.g. ``"HOLD"`` or ``("DISARMED", "KILLED")``.
        timeout_s : float
            Give up after this long (s).

        Returns
        -------
        dict
            A ``telemetry/state`` sample in that mode (stamped after the call began), or the
            ``status`` reply when telemetry does not reach this client.

        Raises
        ------
        TimeoutError
            The mode was not reached; the message gives the last mode seen.
        """
        self._want_state()
        modes = (mode,) if isinstance(mode, str) else tuple(mode)
        modes = tuple(m.upper() for m in modes)
        deadline = time.monotonic() + timeout_s
        last = None
        # Telemetry lags the service a little: a sample from before a command that was just
        # accepted may still be in flight. ``status`` is answered by the service itself, so
        # ask it first and then trust only samples stamped at or after its vehicle time.
        # The answer is a telemetry sample whenever telemetry flows (callers read ``x``);
        # the status reply only when no fresh sample in that mode follows within 1 s.
        t_ref = -math.inf
        next_status = time.monotonic()
        confirmed: dict | None = None
        confirmed_at = 0.0
        while True:
            self.check_alive()
            now = time.monotonic()
            if confirmed is None and now >= next_status:  # also covers filtered telemetry
                next_status = now + 0.5
                try:
                    status = self.status(timeout_s=min(self.timeout_s, 1.0))
                    last = status.get("mode", last)
                    t = status.get("t_s")
                    if isinstance(t, int | float):
                        t_ref = max(t_ref, float(t))
                    if str(last).upper() in modes:
                        confirmed, confirmed_at = status, now
                except VehicleUnavailable:
                    pass
            with self._state_lock:
                st = self._latest
                if st is not None:
                    t = st.get("t")
                    fresh = not isinstance(t, int | float) or t >= t_ref
                    if fresh and str(st.get("mode", "")).upper() in modes:
                        return st
                    if fresh and confirmed is None:
                        last = st.get("mode")
                if confirmed is not None and (st is None or now - confirmed_at > 1.0):
                    return confirmed
            left = deadline - time.monotonic()
            if left <= 0:
                if confirmed is not None:
                    return confirmed
                raise TimeoutError(
                    f"{self.vehicle}: mode {'/'.join(modes)} not reached within "
                    f"{timeout_s:g} s (last mode {last})")
            with self._state_lock:
                self._state_lock.wait(min(left, 0.1, max(next_status - time.monotonic(), 0.01)))

    # ------------------------------------------------------------------ queries
    def _get(self, key: str, payload: bytes | None, timeout_s: float | None) -> dict:
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        replies = self.session.get(
            key, payload=payload, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=timeout)
        result: dict | None = None
        error: dict | None = None
        n = 0
        late = False
        for reply in replies:
            if reply.err is not None and reply.err.payload.to_bytes() == ZENOH_TIMEOUT:
                late = True  # Zenoh's own reply: a queryable matched, and did not answer
                continue
            n += 1
            if reply.ok is not None and result is None:
                result = self._decode(reply.ok.payload.to_bytes())
            elif reply.err is not None and error is None:
                error = self._decode(reply.err.payload.to_bytes())
        if n > 1:
            raise DuplicateVehicle(
                f"{n} services answered {key}: vehicle id {self.vehicle!r} is served more "
                "than once (`spider-hil cmd list` names them); stop all but one")
        if result is not None:
            return result
        if error is not None:
            verb = key.rsplit("/", 1)[-1]
            raise CommandRejected(verb, str(error.get("error", error)), error.get("field"),
                                  error)
        if late:
            raise VehicleUnavailable(
                f"{key}: a service is there but did not answer within {timeout:g} s via "
                f"{', '.join(self.endpoints)} (still starting, or busy)")
        raise self._no_reply(key, timeout)

    @staticmethod
    def _decode(raw: bytes) -> dict:
        try:
            d = json.loads(raw)
        except ValueError:
            return error(f"undecodable reply {raw[:80]!r}")
        return d if isinstance(d, dict) else {"ok": True, "value": d}

    def _no_reply(self, key: str, timeout: float) -> VehicleUnavailable:
        eps = ", ".join(self.endpoints)
        if self.alive(timeout_s=min(timeout, 1.0)):
            who = f"user {self.user!r}" if self.user else "this client (no credentials)"
            return AccessDenied(
                f"{self.vehicle} is alive but {key} got no reply within {timeout:g} s via "
                f"{eps}: access denied for {who} (observers may not command)")
        return VehicleUnavailable(
            f"no reply on {key} via {eps} within {timeout:g} s: no service for vehicle "
            f"{self.vehicle!r} (is `spider-hil serve --vehicle {self.vehicle}` running?)")

    def alive(self, timeout_s: float | None = None) -> bool:
        """Whether the vehicle's liveliness token ``alive`` is visible.

        The token subscriber (with history) answers first; a query right after the session
        opened can miss a token routed through a router, so the query is the fallback.
        """
        timeout = self.timeout_s if timeout_s is None else timeout_s
        self.session  # noqa: B018  (opens, declares the token subscriber)
        end = time.monotonic() + min(timeout, 1.0)
        with self._state_lock:
            while self._alive_seen_at is None and self._gone_at is None:
                left = end - time.monotonic()
                if left <= 0:
                    break
                self._state_lock.wait(left)
            if self._alive_seen_at is not None and self._gone_at is None:
                return True
        if alive_tokens(self.session, self.keys.alive, timeout):
            return True
        return False

    def command(self, verb: str, payload: dict | None = None,
                timeout_s: float | None = None) -> dict:
        """Send ``cmd/<verb>`` with a JSON payload; return the ``{"ok": true, ...}`` reply.

        Raises
        ------
        CommandRejected, VehicleUnavailable, AccessDenied
        """
        body = json.dumps(payload or {}, allow_nan=False).encode()
        return self._get(self.keys.cmd(verb), body, timeout_s)

    def command_raw(self, verb: str, raw: bytes | str, timeout_s: float | None = None) -> dict:
        """Send ``cmd/<verb>`` with raw bytes (testing malformed payloads)."""
        body = raw.encode() if isinstance(raw, str) else bytes(raw)
        return self._get(self.keys.cmd(verb), body, timeout_s)

    def status(self, timeout_s: float | None = None) -> dict:
        """The ``status`` reply (mode, armed, link health, gains, loop statistics)."""
        return self._get(self.keys.status, None, timeout_s)

    def schema(self, timeout_s: float | None = None) -> dict:
        """The JSON schema of every command, by verb."""
        return self._get(self.keys.schema, None, timeout_s)

    # ------------------------------------------------------------------ verbs
    def arm(self, **kw: Any) -> dict:
        """DISARMED → ARMED (motors at idle)."""
        return self.command("arm", kw)

    def disarm(self) -> dict:
        return self.command("disarm")

    def takeoff(self, altitude_m: float = 1.0, **kw: Any) -> dict:
        """Climb to ``altitude_m`` metres above the ground, then HOLD."""
        return self.command("takeoff", {"altitude_m": _finite("altitude_m", altitude_m), **kw})

    def land(self) -> dict:
        return self.command("land")

    def hold(self) -> dict:
        return self.command("hold")

    def goto(self, x_m: float, y_m: float, z_m: float, yaw_rad: float = 0.0,
             duration_s: float | None = None) -> dict:
        """Fly to an NED position (m; z down, so 1 m up is ``z_m=-1``) and yaw (rad)."""
        p = {"x_m": _finite("x_m", x_m), "y_m": _finite("y_m", y_m),
             "z_m": _finite("z_m", z_m), "yaw_rad": _finite("yaw_rad", yaw_rad)}
        if duration_s is not None:
            p["duration_s"] = _finite("duration_s", duration_s)
        return self.command("goto", p)

    def trajectory(self, kind: str, **params: Any) -> dict:
        """Fly a trajectory: ``kind`` step|figure8|helix|lemniscate with SI parameters named
        with their unit (``ax_m``, ``period_s``, ``duration_s``, ...)."""
        return self.command("trajectory", {"kind": kind, **params})

    def stop(self) -> dict:
        return self.command("stop")

    def kill(self) -> dict:
        """Stop the motors at once, from any state."""
        return self.command("kill")

    def gains(self, path: str | os.PathLike) -> dict:
        """Swap the gain table (only while DISARMED)."""
        return self.command("gains", {"path": str(path)})

    def send_setpoint(self, setpoint: dict | None = None, **fields: Any) -> None:
        """Stream one external setpoint (fire and forget; JSON object)."""
        self.session  # noqa: B018
        body = {**(setpoint or {}), **fields}
        assert self._setpoint_pub is not None
        self._setpoint_pub.put(json.dumps(body, allow_nan=False).encode())


class AsyncVehicle:
    """``async`` twin of :class:`Vehicle`: every blocking method runs in a worker thread.

    >>> async with AsyncVehicle("spider1") as v:   # doctest: +SKIP
    ...     await v.arm(); await v.takeoff(1.0)
    """

    _METHODS = ("open", "close", "command", "command_raw", "status", "schema", "arm",
                "disarm", "takeoff", "land", "hold", "goto", "trajectory", "stop", "kill",
                "gains", "send_setpoint", "wait_for_mode", "wait_for_state", "alive")

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.sync = Vehicle(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        if name in self._METHODS:
            fn = getattr(self.sync, name)

            async def call(*a: Any, **kw: Any) -> Any:
                return await asyncio.to_thread(fn, *a, **kw)

            call.__name__ = name
            return call
        return getattr(self.sync, name)

    async def __aenter__(self) -> AsyncVehicle:
        await asyncio.to_thread(self.sync.open)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await asyncio.to_thread(self.sync.close)


def recent_states(maxlen: int = 100000) -> collections.deque:
    """A bounded deque suited to collecting states from :meth:`Vehicle.subscribe_state`."""
    return collections.deque(maxlen=maxlen)


def list_vehicles(session: zenoh.Session, namespace: str = NAMESPACE,
                  timeout_s: float = 2.0) -> list[dict]:
    """The vehicles served on the network: one ``alive`` token each.

    Parameters
    ----------
    session : zenoh.Session
        An open session (a client's).
    namespace : str
        First key chunk.
    timeout_s : float
        How long to collect tokens and ``status`` replies (s).

    Returns
    -------
    list of dict
        ``{"vehicle", "services", "status": [...]}`` sorted by vehicle id: ``services`` is
        the number of services that answered ``status`` for that id (more than one: a
        duplicated vehicle id), ``status`` their short identities (host, pid, backend,
        mode, MAVLink identity).
    """
    ids = set()
    # an empty network is asked again for the whole timeout: a session just opened may
    # not see the router's tokens yet (a loaded machine took longer than 0.4 s)
    for key in alive_tokens(session, Keys("*", namespace).alive, timeout_s,
                            patience_s=timeout_s):
        parts = key.split("/")
        if len(parts) == 3:
            ids.add(parts[1])
    out = []
    for vid in sorted(ids):
        who = []
        for reply in session.get(Keys(vid, namespace).status, timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                st = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            svc = st.get("service") or {}
            ctl = (st.get("link") or {}).get("control") or {}
            who.append({"host": svc.get("host"), "pid": svc.get("pid"),
                        "backend": st.get("backend"), "mode": st.get("mode"),
                        "mavlink": ctl.get("identity"), "control": ctl.get("state")})
        out.append({"vehicle": vid, "services": len(who), "status": who})
    return out
