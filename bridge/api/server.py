"""The Zenoh edge of the flight service: telemetry out, commands and setpoints in.

:class:`ZenohServer` wraps a running :class:`bridge.flight.service.FlightService` (or anything with
the same methods) and exposes it under ``<namespace>/<vehicle>/…`` (see ``docs/zenoh-api.md``;
the keys and the payloads' shapes are :mod:`bridge.wire`):

========================  =========================================================
``telemetry/state``       put, :class:`~bridge.wire.StateSample` at the state rate
``telemetry/loop``        put, JSON loop timing statistics, at the loop rate (1 Hz)
``events``                put, :class:`~bridge.wire.Event` per transition
``cmd/<verb>``            queryable → ``service.submit(verb, payload)``
``status``, ``schema``    queryables
``setpoint``              subscriber → ``service.put_setpoint(payload)``
``mocap``                 subscriber → ``service.backend.feed_mocap(…)``
``alive``                 liveliness token
========================  =========================================================

Threads and timing (docs/platform-notes.md, the Zenoh section): zenoh callbacks run on
zenoh's threads and wait for the GIL, so they do nothing but a size check and a hand-off.
Commands go to one worker thread, ``kill`` to a second (it never waits behind other
commands), ``status`` and ``schema`` to a third (bounded queues; a full queue answers
"busy" at once); a worker calls ``service.submit`` and always finalises the query, and
blocks with no timeout while there is none. One publisher thread (:class:`_Publisher`, one
for all the vehicles of a :class:`FleetServer` that share a wake-up event) drains
``service.telemetry`` and ``service.events`` (``popleft``, never blocking the loop that
appends), at most once every :data:`PUBLISH_MIN_GAP_S`, and puts with congestion control
DROP, so a slow subscriber can never push back into the service.
"""

from __future__ import annotations

import functools
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from bridge.api.security import (
    ClosedAtExit,
    ServerAuth,
    server_auth,
    session_config,
    to_json5,
)
from bridge.flight.commands import MAX_PAYLOAD_BYTES, CommandError, parse_mocap
from bridge.flight.turns import side_turn
from bridge.wire import Keys, Outbox, error, is_ok, to_json_bytes

__all__ = ["ZenohServer", "FleetServer", "ServerError", "DEFAULT_MAX_PAYLOAD_BYTES",
           "alive_tokens"]

log = logging.getLogger(__name__)

#: Largest command or setpoint payload accepted (bytes); larger ones are refused unparsed.
DEFAULT_MAX_PAYLOAD_BYTES = MAX_PAYLOAD_BYTES
#: Queries waiting for the worker; beyond this the server answers "busy" immediately.
QUERY_QUEUE_DEPTH = 64
#: Least time between two drains of a publisher (s): appends within it share one wake-up.
PUBLISH_MIN_GAP_S = 0.002


#: How long the start-up looks for another service's ``alive`` token (s).
ALIVE_PROBE_S = 1.0


def alive_tokens(session: Any, key: str, timeout_s: float,
                 patience_s: float = 0.4) -> list[str]:
    """The key expressions of the liveliness tokens matching ``key`` (may be a wildcard).

    A query sent the moment a session opens can miss tokens routed through a router (its
    interest is not in place yet, and on a loaded machine that takes longer): an empty
    answer from a connected session is asked again every 0.2 s for ``patience_s`` (0.4 s:
    twice; a probe whose usual answer is "nobody" keeps it short, a listing waits its
    whole timeout). A session with nobody connected answers at once.
    """
    found: list[str] = []
    end = time.monotonic() + max(0.0, patience_s)
    while True:
        found = [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout_s)
                 if r.ok is not None]
        info = session.info
        if found or not (list(info.peers_zid()) or list(info.routers_zid())) \
                or time.monotonic() >= end:
            return found
        time.sleep(0.2)


def _describe_other(session: Any, keys: Keys) -> str:
    """`` (service pid … on host …, backend …)`` from the other service's ``status``, or ''
    when it does not answer (e.g. access control)."""
    try:
        for reply in session.get(keys.status, timeout=1.0):
            if reply.ok is None:
                continue
            st = json.loads(reply.ok.payload.to_bytes())
            svc = st.get("service") or {}
            return (f" (service pid {svc.get('pid', '?')} on host {svc.get('host', '?')}, "
                    f"backend {st.get('backend', '?')})")
    except Exception:  # noqa: BLE001 - only a detail of the message
        pass
    return ""


#: Servers with an open session, stopped at interpreter exit (an unclosed session with
#: declared callbacks hangs the process at exit).
_OPEN = ClosedAtExit("stop")


class ServerError(RuntimeError):
    """The Zenoh side could not start (port in use, bad endpoint, bad security settings)."""


def _command_verbs() -> list[str]:
    from bridge.flight.commands import COMMAND_MODELS

    # ``setpoint`` is streamed (a put on ``setpoint``), not a request.
    return [v for v in COMMAND_MODELS if v != "setpoint"]


@functools.cache
def _command_schemas_json() -> bytes:
    """The ``schema`` reply, encoded once a process: the command models never change,
    and building their JSON schemas takes about 10 ms of Python (docs/fleet.md)."""
    from bridge.flight.commands import command_schemas

    with side_turn():  # (never called by a thread holding it)
        return to_json_bytes(command_schemas())


class ZenohServer:
    """Expose a flight service over Zenoh.

    Parameters
    ----------
    service : FlightService
        Needs ``vehicle_id``, ``submit(verb, payload) -> dict``, ``put_setpoint(payload)``,
        ``status()``, ``loop_stats()``, and the deques ``telemetry`` and ``events``
        (:class:`bridge.wire.Outbox` es sharing one ``ready`` event wake the publisher at
        once; plain deques are polled).
    config : bridge.flight.config.ServiceConfig
        Uses ``vehicle``, ``zenoh`` (mode, listen, connect, scouting, namespace, users…),
        ``telemetry.loop_hz``.
    verbs : iterable of str or None
        Command verbs to serve (default: ``bridge.flight.commands.COMMAND_MODELS``).
    schemas : callable or None
        Returns the ``schema`` reply (default: ``bridge.flight.commands.command_schemas``).
    max_payload_bytes : int
        Larger command/setpoint payloads are refused before parsing.
    auth : ServerAuth or None
        Override the authentication derived from ``config.zenoh``.
    acl_namespace : str or None
        Key prefix the session's access control guards (default this vehicle's,
        ``<namespace>/<vehicle>``; a fleet's shared session guards ``<namespace>/*``).

    Notes
    -----
    The constructor opens nothing; :meth:`start` opens the session (raises
    :class:`ServerError` with a one-line reason), or declares on a session it is given
    (a fleet's: :class:`bridge.api.fleet.FleetServer`), and :meth:`stop` undeclares
    everything and closes the session it opened. Usable as a context manager.
    """

    def __init__(
        self,
        service: Any,
        config: Any,
        *,
        verbs: Iterable[str] | None = None,
        schemas: Callable[[], dict] | None = None,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
        auth: ServerAuth | None = None,
        acl_namespace: str | None = None,
    ) -> None:
        self.service = service
        self.config = config
        zc = config.zenoh
        self.keys = Keys(str(getattr(service, "vehicle_id", config.vehicle)),
                         getattr(zc, "namespace", "spider"))
        self._verbs = list(verbs) if verbs is not None else None
        self._schemas = schemas
        self.max_payload_bytes = int(max_payload_bytes)
        self._auth = auth
        self._acl_namespace = acl_namespace or self.keys.root
        self._session: zenoh.Session | None = None
        self._owns_session = True
        self._decls: list[Any] = []
        self._pubs: dict[str, Any] = {}
        #: whether a subscriber matches the state / loop publisher (matching listeners)
        self._heard: dict[str, bool] = {"state": False, "loop": False}
        self._hear_lock = threading.Lock()
        # Commands are applied in arrival order by one worker; reads (status, schema) have
        # their own worker so a command waiting for the loop never delays them, and so has
        # kill: it never waits behind the commands queued before it (nor does the loop
        # apply it after them).
        self._queries: queue.Queue = queue.Queue(maxsize=QUERY_QUEUE_DEPTH)
        self._reads: queue.Queue = queue.Queue(maxsize=QUERY_QUEUE_DEPTH)
        self._kills: queue.Queue = queue.Queue(maxsize=QUERY_QUEUE_DEPTH)
        self._stop = threading.Event()
        # The publisher sleeps on the service's outboxes' event (set by every append, made
        # with the service: whichever starts first); a service without outboxes is polled.
        tele = service.telemetry
        self._wake = tele.ready if isinstance(tele, Outbox) else threading.Event()
        self._threads: list[threading.Thread] = []
        self._publisher: _Publisher | None = None  # its own (None: a fleet's publishes it)
        self._loop_period_s = 1.0 / float(getattr(config.telemetry, "loop_hz", 1.0))
        self._next_loop = 0.0  # when the next telemetry/loop sample is due (monotonic s)
        self._lock = threading.Lock()
        #: Counters (published in :meth:`stats`).
        self.counters = {"state_published": 0, "state_unheard": 0, "events_published": 0,
                         "loop_published": 0,
                         "queries": 0, "rejected_oversize": 0, "rejected_wildcard": 0, "busy": 0,
                         "setpoints": 0, "mocap": 0, "mocap_rejected": 0, "mocap_ignored": 0,
                         "errors": 0}

    # ------------------------------------------------------------------ lifecycle
    def session_config(self) -> dict:
        """The zenoh configuration this server opens (JSON-able dict)."""
        zc = self.config.zenoh
        if self._auth is None:
            self._auth = server_auth(zc)
        return session_config(
            zc.mode,
            listen=zc.listen,
            connect=zc.connect,
            multicast_scouting=zc.multicast_scouting,
            gossip_scouting=zc.gossip_scouting,
            connect_timeout_s=(getattr(zc, "timeout_ms", 5000) / 1000.0) if zc.connect else None,
            user=getattr(zc, "service_user", None) if self._auth is None else None,
            password=getattr(zc, "service_password", None) if self._auth is None else None,
            auth=self._auth,
            acl_namespace=self._acl_namespace,
            tls=getattr(zc, "tls", None),
            extra=getattr(zc, "extra", None),
        )

    def open_session(self) -> zenoh.Session:
        """Open a session with :meth:`session_config` (the caller closes it).

        Raises
        ------
        ServerError
            The session could not open (e.g. the listen port is in use); the message names
            the endpoint.
        """
        cfg = self.session_config()
        try:
            return zenoh.open(zenoh.Config.from_json5(to_json5(cfg)))
        except Exception as exc:  # zenoh raises ZError for every failure
            if self._auth is not None:
                self._auth.cleanup()
            raise ServerError(self._explain_open_error(exc)) from None

    def start(self, session: zenoh.Session | None = None, publish: bool = True) -> ZenohServer:
        """Open the session (or use ``session``, left open by :meth:`stop`) and declare
        everything.

        Parameters
        ----------
        session : zenoh.Session or None
            A session to declare on (a fleet's); None opens one.
        publish : bool
            Start a publisher thread of its own; False: its owner publishes it
            (:class:`FleetServer`, one thread for the vehicles that share a wake-up event).

        Raises
        ------
        ServerError
            The session could not open (e.g. the listen port is in use), or this vehicle
            id is served elsewhere; the message says which.
        """
        if self._session is not None:
            return self
        self._owns_session = session is None
        self._session = self.open_session() if session is None else session
        try:
            clash = self._served_elsewhere()
            if clash:
                raise ServerError(clash)
            if self._schemas is None:
                _command_schemas_json()  # encoded now, not under a burst of first queries
            self._declare()
        except Exception:
            self._close_session()
            raise
        _OPEN.add(self)
        self._stop.clear()
        for pending, name in ((self._queries, "zenoh-commands"), (self._kills, "zenoh-kill"),
                              (self._reads, "zenoh-reads")):
            t = threading.Thread(target=self._query_worker, args=(pending,),
                                 name=f"{name}-{self.keys.vehicle}", daemon=True)
            t.start()
            self._threads.append(t)
        if publish:
            self._publisher = _Publisher([self], self._wake,
                                         f"zenoh-publisher-{self.keys.vehicle}").start()
        log.info("zenoh: serving %s on %s", self.keys.root, ", ".join(self.config.zenoh.listen))
        return self

    def _served_elsewhere(self) -> str:
        """Is this vehicle id served already? Look for its ``alive`` token before declaring
        ours: through this session (peers it connects to directly), and through a short
        client-mode session to the ``connect`` endpoints (a router forwards liveliness to
        clients, not between peers). Returns the one-line refusal, or ''."""
        zc = self.config.zenoh
        probes: list[tuple[str, Any, bool]] = [
            (", ".join(zc.listen + zc.connect) or "this session", self._session, False)]
        if zc.connect:
            try:
                cfg = session_config(
                    "client", connect=zc.connect,
                    connect_timeout_s=getattr(zc, "timeout_ms", 5000) / 1000.0,
                    user=getattr(zc, "service_user", None),
                    password=getattr(zc, "service_password", None),
                    tls=getattr(zc, "tls", None))
                probes.append((", ".join(zc.connect),
                               zenoh.open(zenoh.Config.from_json5(to_json5(cfg))), True))
            except Exception:  # noqa: BLE001 - the main session connected; a probe is extra
                pass
        try:
            for where, session, _own in probes:
                if alive_tokens(session, self.keys.alive, ALIVE_PROBE_S):
                    return (f"vehicle id {self.keys.vehicle!r} is already served: its "
                            f"liveliness token {self.keys.alive} was seen via {where}"
                            f"{_describe_other(session, self.keys)}; stop that service or "
                            "start this one with another --vehicle")
        finally:
            for _where, session, own in probes:
                if own:
                    session.close()
        return ""

    def _explain_open_error(self, exc: Exception) -> str:
        zc = self.config.zenoh
        msg = str(exc).split(" at /", 1)[0]
        if "Address already in use" in msg or "os error 98" in msg:
            return (f"cannot listen on {', '.join(zc.listen)}: address already in use "
                    f"(another service on that port? pick another with --listen)")
        if "Unable to connect" in msg:
            return (f"cannot connect to {', '.join(zc.connect)} within "
                    f"{getattr(zc, 'timeout_ms', 5000)} ms: {msg}")
        return f"zenoh session failed to open ({', '.join(zc.listen) or 'no listen'}): {msg}"

    def _declare(self) -> None:
        s = self._session
        assert s is not None
        k = self.keys
        common = {"encoding": zenoh.Encoding.APPLICATION_JSON,
                  "congestion_control": zenoh.CongestionControl.DROP}
        self._pubs["state"] = s.declare_publisher(
            k.state, priority=zenoh.Priority.REAL_TIME, express=True, **common)
        self._pubs["loop"] = s.declare_publisher(k.loop, **common)
        # whether anyone subscribes, kept by Zenoh's matching listeners (a change is rare;
        # asking the publisher at every drain cost a fifty-vehicle fleet's publisher more
        # than the skipped puts saved): listener first, then the status it may have missed
        for name in ("state", "loop"):
            self._decls.append(self._pubs[name].declare_matching_listener(
                lambda _status, n=name: self._hear(n)))
            self._hear(name)
        # Events are rare and matter: keep them reliable but never block the publisher.
        self._pubs["events"] = s.declare_publisher(
            k.events, priority=zenoh.Priority.INTERACTIVE_HIGH, **common)
        verbs = self._verbs if self._verbs is not None else _command_verbs()
        for verb in verbs:
            self._decls.append(s.declare_queryable(k.cmd(verb), self._make_query_cb(verb)))
        # Catch-all: an unknown verb gets an error reply naming the known ones (without it
        # the caller only sees silence, indistinguishable from an access-control denial).
        self._decls.append(s.declare_queryable(k.cmd("*"), self._make_query_cb(":unknown")))
        self._decls.append(s.declare_queryable(k.status, self._make_query_cb(":status")))
        self._decls.append(s.declare_queryable(k.schema, self._make_query_cb(":schema")))
        self._decls.append(s.declare_subscriber(k.setpoint, self._on_setpoint))
        self._decls.append(s.declare_subscriber(k.mocap, self._on_mocap))
        self._decls.append(s.liveliness().declare_token(k.alive))

    def stop(self) -> None:
        """Flush the last events, stop the threads, undeclare everything, close the session."""
        if self._session is None:
            return
        self._stop.set()
        for pending in (self._queries, self._kills, self._reads):
            try:
                pending.put_nowait(None)  # wakes its worker (a full queue: it is awake)
            except queue.Full:
                pass
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        if self._publisher is not None:  # last, so the last commands' events go out too
            self._publisher.stop()  # (a fleet's publisher is stopped by the fleet)
            self._publisher = None
        # Queries still waiting: finalise them so no caller waits its whole timeout.
        for pending in (self._queries, self._kills, self._reads):
            while True:
                try:
                    item = pending.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    self._finish(item[1], err=error("service stopping"))
        self._close_session()

    def _hear(self, name: str) -> None:
        """Whether a subscriber of ``name`` (state, loop) matches, asked anew (Zenoh's
        matching listener calls this on a change, from its own thread): the loop makes
        state samples only while one does. The status is read here, under the lock, not
        taken from the callback: a stale answer written after a fresh one would silence a
        vehicle's telemetry until its subscriber came again. A publisher gone (the server
        stopping) counts as heard: the default of an outbox no server watches."""
        with self._hear_lock:
            pub = self._pubs.get(name)
            try:
                matching = True if pub is None else bool(pub.matching_status.matching)
            except Exception:  # noqa: BLE001 - undeclared meanwhile
                matching = True
            self._heard[name] = matching
            if name == "state" and isinstance(self.service.telemetry, Outbox):
                self.service.telemetry.heard = matching

    def _close_session(self) -> None:
        _OPEN.discard(self)
        with self._hear_lock:  # a matching callback from now on finds no publisher
            pubs, self._pubs = self._pubs, {}
            if isinstance(self.service.telemetry, Outbox):
                self.service.telemetry.heard = True  # no publisher says otherwise any more
        for d in reversed(self._decls):  # (the matching listeners before their publishers)
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        self._decls.clear()
        for p in pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        pubs.clear()
        if not self._owns_session:
            self._session = None  # the fleet's: its owner closes it
            return
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
        if self._auth is not None:
            self._auth.cleanup()

    def __enter__(self) -> ZenohServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def session(self) -> zenoh.Session | None:
        """The open session (None before :meth:`start` / after :meth:`stop`)."""
        return self._session

    def stats(self) -> dict:
        """Counters of the Zenoh edge (published, queries, rejected, busy, ...)."""
        return dict(self.counters)

    # ------------------------------------------------------------------ callbacks (short!)
    def _make_query_cb(self, verb: str) -> Callable[[zenoh.Query], None]:
        target = self._reads if verb.startswith(":") else \
            self._kills if verb == "kill" else self._queries

        def on_query(query: zenoh.Query) -> None:
            try:
                target.put_nowait((verb, query))
            except queue.Full:
                self.counters["busy"] += 1
                self._finish(query, err=error("service busy, retry"))

        return on_query

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        if len(raw) > self.max_payload_bytes:
            self.counters["rejected_oversize"] += 1
            self._note_rejected("setpoint", f"payload too large: {len(raw)} bytes")
            return
        self.counters["setpoints"] += 1
        try:
            self.service.put_setpoint(raw)
        except Exception:  # the service must never raise on bad input; count if it does
            self.counters["errors"] += 1
            log.exception("put_setpoint raised")

    def _on_mocap(self, sample: zenoh.Sample) -> None:
        """``mocap``: ``{"t_s", "pos_ned_m": [3], "q_wxyz": [4]}`` → the backend's estimator.

        Only backends that fuse motion capture (``spider+udp``) take it; malformed poses are
        counted and dropped (a callback never raises, never blocks).
        """
        backend = self.service.backend
        try:
            with side_turn():  # (a stream: each parse in the real-time loop's slack)
                pose = parse_mocap(sample.payload.to_bytes(), self.max_payload_bytes)
        except CommandError as exc:
            self._mocap_rejected(exc.as_reply()["error"])
            return
        if not backend.mocap_input:
            # a backend with no mocap input (sim+udp: its truth already is the pose)
            self.counters["mocap_ignored"] += 1
            return
        try:
            backend.feed_mocap(pose.t_s, tuple(pose.pos_ned_m), tuple(pose.q_wxyz))
            self.counters["mocap"] += 1
        except ValueError as exc:  # the backend's own edge checks (spider_link.validate)
            self._mocap_rejected(str(exc))
        except Exception:  # noqa: BLE001 - never let a callback raise into zenoh
            self.counters["errors"] += 1
            log.exception("feed_mocap raised")

    def _mocap_rejected(self, why: str) -> None:
        self.counters["mocap_rejected"] += 1
        self._note_rejected("mocap", why)

    def _note_rejected(self, stream: str, why: str) -> None:
        """Tell the service (the first of a run becomes an event), if it listens."""
        note = getattr(self.service, "note_rejected_stream", None)
        if note is not None:
            note(stream, why)

    # ------------------------------------------------------------------ worker threads
    def _finish(self, query: zenoh.Query, ok: Any = None, err: Any = None,
                key: str | None = None, body: bytes | None = None) -> None:
        """Reply ``err`` (an error reply), or ``ok`` (or ``body``, ``ok`` encoded already)
        on ``key``, and finalise the query."""
        try:
            if err is not None:
                query.reply_err(to_json_bytes(err), encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                query.reply(key or str(query.key_expr),
                            body if body is not None else to_json_bytes(ok),
                            encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:
            self.counters["errors"] += 1
            log.exception("zenoh reply failed")
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def _handle(self, verb: str, query: zenoh.Query) -> None:
        self.counters["queries"] += 1
        payload = query.payload
        raw = payload.to_bytes() if payload is not None else b""
        if verb == ":status":
            with side_turn():  # a few hundred µs of Python: in the real-time loop's slack
                body = to_json_bytes(self._status())
            self._finish(query, body=body, key=self.keys.status)
            return
        if verb == ":schema":
            if self._schemas is not None:
                with side_turn():
                    body = to_json_bytes(self._schemas())
            else:
                body = _command_schemas_json()  # (its first call takes the turn)
            self._finish(query, body=body, key=self.keys.schema)
            return
        if verb == ":unknown":
            expr = str(query.key_expr)
            verbs = self._verbs if self._verbs is not None else _command_verbs()
            asked = expr.rsplit("/", 1)[-1]
            if "*" in expr or asked in verbs:
                query.drop()  # a known verb's own queryable (or the wildcard rule) answers
                return
            self._finish(query, err=error(f"unknown command {asked!r}; known: "
                                          f"{', '.join(sorted(verbs))}"))
            return
        key = self.keys.cmd(verb)
        if str(query.key_expr) != key:
            # A wildcard query (``cmd/*``, ``spider/**``) reaches every command queryable at
            # once: never let one get() arm, kill and land together.
            self.counters["rejected_wildcard"] += 1
            self._finish(query, err=error(f"commands must be addressed exactly ({key}), "
                                          f"not by the wildcard {query.key_expr}"))
            return
        if len(raw) > self.max_payload_bytes:
            self.counters["rejected_oversize"] += 1
            self._finish(query, err=error(f"payload too large: {len(raw)} bytes "
                                          f"(max {self.max_payload_bytes})"))
            return
        try:
            result = self.service.submit(verb, raw)
        except Exception as exc:  # submit never raises for bad input; a bug must still reply
            self.counters["errors"] += 1
            log.exception("submit(%s) raised", verb)
            result = error(f"internal error: {type(exc).__name__}: {exc}")
        if is_ok(result):
            self._finish(query, ok=result, key=key)
        else:
            if not isinstance(result, dict):
                result = error(f"bad service reply {result!r}")
            result.setdefault("field", None)
            self._finish(query, err=result)

    def _status(self) -> dict:
        st = dict(self.service.status())
        st.setdefault("vehicle", self.keys.vehicle)
        st["zenoh"] = self.stats()
        return st

    def _query_worker(self, pending: queue.Queue) -> None:
        # Blocks until a query or stop's None comes: an idle worker never wakes (a fleet
        # has three per vehicle, and each wake-up takes the interpreter lock from the loop).
        while not self._stop.is_set():
            item = pending.get()
            if item is None:
                return
            verb, q = item
            try:
                self._handle(verb, q)
            except Exception:  # never let the worker die
                self.counters["errors"] += 1
                log.exception("query handler failed")
                self._finish(q, err=error("internal error"))

    def _drain(self, now: float) -> None:
        """Publish what this vehicle's outboxes hold, and its loop statistics when due
        (``now``: ``time.monotonic()``, s). Called by the publisher thread only."""
        svc = self.service
        pubs = self._pubs
        pub_events, pub_state, pub_loop = pubs.get("events"), pubs.get("state"), pubs.get("loop")
        if self._session is None or pub_events is None or pub_state is None or pub_loop is None:
            return  # this vehicle's server has stopped (a fleet's publisher may drain on)
        try:
            events, tele = svc.events, svc.telemetry
            while events:
                pub_events.put(to_json_bytes(events.popleft()))
                self.counters["events_published"] += 1
            # a sample nobody subscribes to is neither encoded nor put (a fleet's fifty
            # vehicles make 2500 a second; a client subscribes only once it asks for them)
            heard = self._heard
            if tele and heard["state"]:
                while tele:
                    pub_state.put(to_json_bytes(tele.popleft()))
                    self.counters["state_published"] += 1
            else:
                while tele:
                    tele.popleft()
                    self.counters["state_unheard"] += 1
            if now >= self._next_loop:
                self._next_loop = max(self._next_loop + self._loop_period_s, now)
                if heard["loop"]:
                    pub_loop.put(to_json_bytes(svc.loop_stats()))
                    self.counters["loop_published"] += 1
        except IndexError:  # another consumer emptied the deque between test and pop
            pass
        except Exception:
            if self._session is None:
                return  # stopped while draining: its publishers are gone
            self.counters["errors"] += 1
            log.exception("telemetry publish failed")

    def _poll_s(self) -> float:
        """How long the publisher may sleep with no wake-up: long when the outboxes wake
        it, at the state rate's quarter when it must poll them; never past a loop sample."""
        tele = self.config.telemetry
        state_hz = float(getattr(tele, "state_hz", 50.0))
        poll_s = 0.05 if isinstance(self.service.telemetry, Outbox) \
            else min(0.005, 0.25 / state_hz)
        return min(poll_s, self._loop_period_s)


class _Publisher:
    """The thread that publishes the outboxes of one or more :class:`ZenohServer` s.

    It sleeps on their shared ``ready`` event (or polls), drains every server's outboxes
    in turn, and then rests at least ``min_gap_s`` before it drains again: a vehicle in
    lockstep makes samples faster than real time, and a fleet makes one per vehicle, so
    waking at every append would hand the interpreter lock back and forth thousands of
    times a second, taking it from the loop (docs/fleet.md). Puts use congestion control
    DROP and never block, so one vehicle's telemetry never holds up another's.

    Parameters
    ----------
    servers : list of ZenohServer
    wake : threading.Event
        Set by the outboxes on append.
    name : str
        The thread's name.
    min_gap_s : float
        Least time between two drains (s): the most a sample waits beyond its append.
    """

    def __init__(self, servers: list[ZenohServer], wake: threading.Event, name: str,
                 min_gap_s: float = PUBLISH_MIN_GAP_S) -> None:
        self.servers = servers
        self.wake = wake
        self.min_gap_s = float(min_gap_s)
        self._stopping = False
        now = time.monotonic()
        for srv in servers:
            srv._next_loop = now + srv._loop_period_s
        self._poll_s = min(srv._poll_s() for srv in servers)
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> _Publisher:
        self.thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Drain once more (the last events go out), then end the thread."""
        self._stopping = True
        self.wake.set()
        if self.thread.is_alive():
            self.thread.join(timeout=timeout_s)

    def _run(self) -> None:
        wake, servers, gap = self.wake, self.servers, self.min_gap_s
        while True:
            stopping = self._stopping
            t = time.monotonic()
            for srv in servers:
                with side_turn():  # each vehicle's encoding and puts in the loop's slack
                    srv._drain(t)
            if stopping:
                return
            if wake.wait(self._poll_s) and not self._stopping:
                rest = gap - (time.monotonic() - t)
                if rest > 0:
                    time.sleep(rest)  # let a burst of appends gather: one wake-up for all
            wake.clear()


class FleetServer:
    """Several flight services behind one Zenoh session (one ``spider-hil serve`` process).

    Each vehicle keeps its own :class:`ZenohServer` (its keys ``<namespace>/<vehicle>/…``,
    its command, kill and read workers), so one vehicle's queries never queue behind
    another's; they share the session, its endpoints and its access control (which then
    guards ``<namespace>/*``). The vehicles whose outboxes share one ``ready`` event (as
    ``spider-hil serve`` builds them) share one publisher thread: its puts never block,
    so one vehicle's telemetry never holds up another's, and fifty vehicles wake one
    thread instead of fifty. A fleet of one is exactly one :class:`ZenohServer` on a
    session of its own.

    Parameters
    ----------
    services : sequence of FlightService
        One per vehicle, in the order of ``config.vehicles``.
    config : bridge.flight.config.FleetConfig
        The vehicles' configurations (one shared ``zenoh`` section).
    """

    def __init__(self, services: Any, config: Any) -> None:
        vehicles = list(config.vehicles)
        if len(services) != len(vehicles):
            raise ValueError(f"{len(services)} services for {len(vehicles)} vehicles")
        ns = config.zenoh.namespace
        acl = None if len(vehicles) == 1 else f"{ns}/*"
        self.servers = [ZenohServer(svc, cfg, acl_namespace=acl)
                        for svc, cfg in zip(services, vehicles, strict=True)]
        self._session: zenoh.Session | None = None
        self._publishers: list[_Publisher] = []

    def start(self) -> FleetServer:
        """Open the session and start every vehicle's server on it.

        Raises
        ------
        ServerError
            The session could not open, or a vehicle id is served elsewhere (nothing of
            the fleet stays declared then).
        """
        if self._session is not None:
            return self
        if len(self.servers) == 1:
            self.servers[0].start()
            self._session = self.servers[0].session
            return self
        self._session = self.servers[0].open_session()
        _OPEN.add(self)
        started: list[ZenohServer] = []
        try:
            for srv in self.servers:
                srv.start(session=self._session, publish=False)
                started.append(srv)
        except BaseException:
            for srv in reversed(started):
                srv.stop()
            self._close()
            raise
        groups: dict[int, list[ZenohServer]] = {}
        for srv in self.servers:  # one publisher per wake-up event
            groups.setdefault(id(srv._wake), []).append(srv)
        self._publishers = [
            _Publisher(g, g[0]._wake, f"zenoh-publisher-{g[0].keys.vehicle}"
                       + (f"+{len(g) - 1}" if len(g) > 1 else "")).start()
            for g in groups.values()]
        return self

    def stop(self) -> None:
        """Publish the last samples and events, stop every vehicle's server, then close the
        session."""
        for pub in self._publishers:
            pub.stop()
        self._publishers = []
        for srv in reversed(self.servers):
            srv.stop()
        if len(self.servers) > 1:
            self._close()
        self._session = None

    def _close(self) -> None:
        _OPEN.discard(self)
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
        auth = self.servers[0]._auth
        if auth is not None:
            auth.cleanup()

    def __enter__(self) -> FleetServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def session(self) -> zenoh.Session | None:
        """The shared session (None before :meth:`start` / after :meth:`stop`)."""
        return self._session
