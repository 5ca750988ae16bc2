"""Verbs of the flight bridge: ``serve``, ``cmd``, ``fly``, ``watch``, ``foxglove``, ``router``
and ``log`` (from :mod:`bridge.tools.log`); ``spider-hil`` finds :func:`register` through the
``spider_hil.commands`` entry points (pyproject.toml).

Errors a user can fix are one line (``spider_hil.cli.UserError``): bad config field, wrong
path, port in use, no plant answering, no service answering, command rejected (with the
reason and field), wrong password.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

__all__ = ["register", "cmd_serve", "cmd_cmd", "cmd_fly", "cmd_watch", "cmd_router",
           "cmd_foxglove",
           "tracking_summary"]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def _user_error(msg: str) -> Exception:
    from spider_hil.cli import UserError

    return UserError(msg)


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum, _frame):
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


#: Signals this close to the first are the same stop request (a terminal or a process
#: manager sends SIGINT and SIGTERM together); a later one cuts the motors.
SAME_REQUEST_S = 1.0
_AIRBORNE = ("TAKEOFF", "HOLD", "TRACKING", "LANDING", "FAILSAFE")


class _StopSignals:
    """SIGINT/SIGTERM as they arrive: ``(monotonic time, name)`` each; the main thread
    reads them (a handler does nothing else)."""

    def __init__(self, install: bool = True) -> None:
        self.arrived = threading.Event()
        self.seen: list[tuple[float, str]] = []
        self._views: list[_StopSignals] = []
        if install:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handler)

    def view(self) -> _StopSignals:
        """The same signals for one more reader (one vehicle's shutdown in a fleet): its own
        ``arrived``, the shared ``seen``."""
        v = _StopSignals(install=False)
        v.seen = self.seen
        self._views.append(v)
        return v

    def _handler(self, signum, _frame) -> None:
        self.request(signal.Signals(signum).name)

    def request(self, name: str) -> None:
        """A stop request as a signal's (``name`` says what asked), from any thread."""
        self.seen.append((time.monotonic(), name))
        self.arrived.set()
        for v in self._views:
            v.arrived.set()


def _land_when_the_parent_is_gone(signals: _StopSignals) -> None:
    """A share's child (``--share``): its standard input is a pipe from the parent
    ``serve``, which never writes to it; end-of-file means the parent is gone (SIGKILL, a
    crash), and that is a stop request: land, as on SIGTERM."""
    def watch() -> None:
        # the raw descriptor: a daemon thread blocked in the buffered reader holds its lock,
        # and the interpreter's shutdown then aborts on it
        try:
            while os.read(0, 4096):
                pass
        except OSError:
            pass
        signals.request("the parent serve gone")

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _say_serve(text: str, vehicle: str | None = None) -> None:
    who = f" {vehicle}:" if vehicle else ""
    # one write per line: a fleet's vehicles shut down side by side, and print() writes the
    # text and its newline apart (lines of two vehicles would run into each other)
    sys.stderr.write(f"spider-hil serve:{who} {text}\n")
    sys.stderr.flush()


def _serve_until_stopped(service, cfg, signals: _StopSignals, name_it: bool = False) -> int:
    """The service's main thread: run until a signal, then land before exit.

    - the first SIGINT/SIGTERM while airborne lands the vehicle (the loop keeps running),
      disarms on touchdown and exits 0; from ARMED it disarms; on the ground it exits at
      once; FAILSAFE and LANDING go on as they are;
    - another signal within ``SAME_REQUEST_S`` of the first is the same request; a later
      one cuts the motors at once and exits 1;
    - the exit comes at the latest at the first signal + the FAILSAFE backstop
      (``safety.failsafe_backstop_s``): then the motors are cut (exit 1).

    In a fleet each vehicle runs this on a thread of its own, on its own view of the same
    signals (``name_it``: its lines say which vehicle).
    """
    backstop_s = cfg.safety.failsafe_backstop_s
    who = cfg.vehicle if name_it else None
    first: tuple[float, str] | None = None
    handled = 0
    reported = False
    deadline = math.inf
    while True:
        signals.arrived.wait(0.05 if first is not None else 0.5)
        signals.arrived.clear()
        now = time.monotonic()
        for t_sig, name in signals.seen[handled:]:
            handled += 1
            if first is None:
                first = (t_sig, name)
                mode = service.mode
                if not service.running:
                    _say_serve(f"{name}: control loop not running (motors off); exiting", who)
                    return 1 if reported else 0
                if mode not in _AIRBORNE and mode != "ARMED":
                    _say_serve(f"{name} in {mode}: on the ground; exiting", who)
                    return 0
                res = service.shutdown(name)
                mode = res.get("mode", service.mode)
                if mode in ("DISARMED", "KILLED"):
                    _say_serve(f"{name}: {'disarmed' if mode == 'DISARMED' else mode} on the "
                               "ground; exiting", who)
                    return 0
                deadline = t_sig + backstop_s
                _say_serve(f"{name} while {mode}: landing before exit; signal again to cut "
                           f"the motors now (exit within {backstop_s:.1f} s at the latest)", who)
            elif t_sig - first[0] <= SAME_REQUEST_S:
                continue  # the same request (SIGINT and SIGTERM together)
            else:
                res = service.submit("kill")
                _say_serve(f"{name} again: motors cut ({res.get('mode', '?')}) in "
                           f"{service.mode}; exiting", who)
                return 1
        if first is None:
            if not service.running and not reported:
                # The loop sent motors off as its last act; the service stays up so that
                # status says what happened and kill is still obeyed (Ctrl-C/SIGTERM ends).
                err = service.status().get("loop_error")
                _say_serve(f"control loop stopped ({err or 'no error'}); motors off sent; "
                           "still answering status and kill", who)
                reported = True
            continue
        mode = service.mode
        if mode in ("DISARMED", "KILLED"):
            _say_serve(f"{'landed and disarmed' if mode == 'DISARMED' else mode}; exiting", who)
            return 0
        if not service.running:
            _say_serve("control loop stopped while landing (motors off sent); exiting", who)
            return 1
        if now >= deadline:
            res = service.submit("kill")
            _say_serve(f"still {mode} {backstop_s:.1f} s after {first[1]} (the FAILSAFE "
                       f"backstop): motors cut; exiting", who)
            return 1


# ---------------------------------------------------------------------------- registration
def _client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicle", default=os.environ.get("SPIDER_HIL_VEHICLE", "spider1"),
                   help="vehicle id (default: $SPIDER_HIL_VEHICLE or spider1)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"service or router endpoint (repeatable; default {DEFAULT_CONNECT})")
    p.add_argument("--timeout", type=float, default=3.0, metavar="S",
                   help="per-call timeout (s)")
    p.add_argument("--user", default=None, help="zenoh user (default $SPIDER_HIL_ZENOH_USER)")
    p.add_argument("--password-file", default=None, metavar="FILE",
                   help="file holding the zenoh password (default $SPIDER_HIL_ZENOH_PASSWORD;"
                        " never on the command line, where every user's ps can read it)")
    p.add_argument("--password", default=None, help=argparse.SUPPRESS)
    p.add_argument("--tls-ca", default=None, metavar="PEM",
                   help="CA certificate for tls/ endpoints (default $SPIDER_HIL_ZENOH_TLS_ROOT_CA)")
    p.add_argument("--mode", choices=("client", "peer"), default="client",
                   help="zenoh mode of this client (peer: several --connect endpoints at once)")
    p.add_argument("--namespace", default="spider", help=argparse.SUPPRESS)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``serve``, ``cmd``, ``fly``, ``watch``, ``router`` (and ``log``) to the parser."""
    s = sub.add_parser("serve", help="run the flight service (loop + supervisor + Zenoh API)",
                       description="Run the flight service of one vehicle, or of every vehicle a "
                                   "config's [[vehicles]] names (one process, one Zenoh "
                                   "session), until SIGINT/SIGTERM.")
    s.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="service TOML (see config/example.toml); default: built-in defaults")
    s.add_argument("--vehicle", default=None, help="override vehicle id")
    s.add_argument("--backend", default=None, metavar="URI",
                   help="override backend (sim+udp://HOST:PORT[?lockstep=1])")
    s.add_argument("--gains", default=None, metavar="FILE", help="override gain table")
    s.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="override zenoh listen endpoints (repeatable)")
    s.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="override zenoh connect endpoints (e.g. a router; repeatable)")
    s.add_argument("--recorder-dir", default=None, metavar="DIR",
                   help="override recorder.directory")
    s.add_argument("--start-timeout", type=float, default=5.0, metavar="S",
                   help="how long to wait for the backend to answer (s)")
    # a child of a fleet split by loop.processes (bridge/tools/shares.py): its share, and
    # the parent's private router endpoint
    s.add_argument("--share", default=None, metavar="I/K", help=argparse.SUPPRESS)
    s.add_argument("--share-router", default=None, metavar="ENDPOINT", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_serve)

    c = sub.add_parser("cmd", help="send one command to a vehicle (prints the JSON reply)",
                       description="Send one command over Zenoh; exit 2 with the reason if "
                                   "it is rejected.")
    _client_args(c)
    cs = c.add_subparsers(dest="command", metavar="COMMAND", required=True)
    cs.add_parser("list", help="list the vehicles on the network and their services")
    for verb, helptext in (("arm", "DISARMED → ARMED (motors idle)"), ("disarm", "disarm"),
                           ("land", "land, then disarm"), ("hold", "hold position"),
                           ("stop", "stop the trajectory (hold)"),
                           ("kill", "motors off at once, from any state"),
                           ("status", "print status"), ("schema", "print command schemas")):
        cs.add_parser(verb, help=helptext)
    t = cs.add_parser("takeoff", help="take off to an altitude")
    t.add_argument("altitude_m", nargs="?", type=float, default=1.0, help="m above ground")
    g = cs.add_parser("goto", help="fly to an NED position (z down: 1 m up is -1)")
    g.add_argument("x_m", type=float)
    g.add_argument("y_m", type=float)
    g.add_argument("z_m", type=float)
    g.add_argument("--yaw", type=float, default=0.0, dest="yaw_rad", help="rad")
    g.add_argument("--duration", type=float, default=None, dest="duration_s", help="s")
    tr = cs.add_parser("trajectory", help="fly a trajectory: KIND key=value ...")
    tr.add_argument("kind", help="step|figure8|helix|lemniscate")
    tr.add_argument("params", nargs="*", metavar="KEY=VALUE",
                    help="SI parameters named with their unit, e.g. ax_m=2 period_s=10")
    ga = cs.add_parser("gains", help="swap the gain table (only while DISARMED)")
    ga.add_argument("path")
    sp = cs.add_parser("setpoint", help="stream one setpoint: x_m y_m z_m [yaw_rad]")
    sp.add_argument("x_m", type=float)
    sp.add_argument("y_m", type=float)
    sp.add_argument("z_m", type=float)
    sp.add_argument("yaw_rad", type=float, nargs="?", default=0.0)
    raw = cs.add_parser("raw", help="send VERB with a raw JSON payload")
    raw.add_argument("raw_verb", metavar="VERB")
    raw.add_argument("payload", nargs="?", default="{}")
    c.set_defaults(func=cmd_cmd)

    f = sub.add_parser("fly", help="arm, take off, fly a trajectory, land; print tracking",
                       description="Arm, take off, fly KIND, land and print the tracking "
                                   "summary computed from telemetry/state.")
    _client_args(f)
    f.add_argument("kind", choices=("figure8", "helix", "lemniscate", "ident"),
                   help="ident: the identification manoeuvre (≈ 5.9 s; --ax/--ay/--az/"
                        "--period/--loops/--duration do not apply; docs/identification.md)")
    f.add_argument("--ax", type=float, default=2.0, help="x amplitude (m)")
    f.add_argument("--ay", type=float, default=2.0, help="y amplitude (m)")
    f.add_argument("--az", type=float, default=0.5, help="climb rate (m/s; helix/lemniscate)")
    f.add_argument("--period", type=float, default=10.0, help="Tp (s); one loop is 2π·Tp")
    f.add_argument("--loops", type=float, default=1.0, help="number of loops")
    f.add_argument("--duration", type=float, default=None,
                   help="flight time (s; overrides --loops)")
    f.add_argument("--altitude", type=float, default=1.0, help="takeoff altitude (m)")
    f.add_argument("--no-land", action="store_true", help="stay in HOLD at the end")
    f.add_argument("--json", action="store_true", help="print the summary as JSON")
    f.set_defaults(func=cmd_fly)

    w = sub.add_parser("watch", help="live terminal view of vehicles",
                       description="Live view of telemetry/state and events.")
    _client_args(w)
    w.add_argument("--also", action="append", default=[], metavar="VEHICLE",
                   help="watch more vehicles on the same connection")
    w.add_argument("--refresh", type=float, default=0.2, metavar="S")
    w.add_argument("--duration", type=float, default=None, metavar="S",
                   help="exit after S seconds")
    w.add_argument("--plain", action="store_true", help="one line per refresh, no ANSI")
    w.set_defaults(func=cmd_watch)

    fx = sub.add_parser("foxglove", help="serve live telemetry to Foxglove (WebSocket)",
                        description="Bridge the vehicles' Zenoh telemetry, events and loop "
                                    "timing to Foxglove's WebSocket protocol (a process of "
                                    "its own: the service's loop does none of this work). "
                                    "In Foxglove: Open connection → Foxglove WebSocket → "
                                    "ws://HOST:PORT; layout docs/foxglove-layout.json.")
    _client_args(fx)
    fx.add_argument("--also", action="append", default=[], metavar="VEHICLE",
                    help="bridge more vehicles (through a router: the whole fleet)")
    fx.add_argument("--listen", default="127.0.0.1:8765", metavar="HOST:PORT",
                    help="Foxglove WebSocket server address (default 127.0.0.1:8765)")
    fx.add_argument("--duration", type=float, default=None, metavar="S",
                    help="exit after S seconds")
    fx.set_defaults(func=cmd_foxglove)

    r = sub.add_parser("router", help="run a zenoh router (several machines / vehicles)",
                       description="A Python zenoh session in router mode; with --config, "
                                   "its [zenoh] users and roles are enforced for spider/*.")
    r.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"listen endpoint (repeatable; default {DEFAULT_CONNECT})")
    r.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="other routers (repeatable)")
    r.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="service-style TOML whose [zenoh] users/users_file/tls apply")
    r.add_argument("--gossip", action="store_true", help="enable gossip scouting")
    r.set_defaults(func=cmd_router)

    from bridge.tools import log as log_cli  # here, not at the top: `serve` does not need it

    log_cli.register(sub)


# ---------------------------------------------------------------------------- serve
def cmd_serve(args: argparse.Namespace) -> int:
    """Run the service until SIGINT/SIGTERM (exit 0), or fail with one line (exit 2)."""
    from bridge.api.security import SecurityError
    from bridge.api.server import FleetServer, ServerError
    from bridge.backends.base import BackendError
    from bridge.flight.config import ConfigError, FleetConfig, load_fleet_config
    from spider_hil.gaintable import GainTableError

    over: dict = {"vehicle": args.vehicle, "backend": args.backend, "gains": args.gains}
    if args.listen:
        over["zenoh.listen"] = args.listen
    if args.connect:
        over["zenoh.connect"] = args.connect
    if args.recorder_dir:
        over["recorder.directory"] = args.recorder_dir
    share = _share(args.share)
    if args.share_router:
        # a client of the parent's router: a router routes for its clients to every node,
        # whereas a peer behind it is not reached by peers (the parent's own clients may be)
        over["zenoh.mode"] = "client"
        over["zenoh.listen"] = []
        over["zenoh.connect"] = [args.share_router]
    try:
        fleet = load_fleet_config(args.config, overrides=over)
    except ConfigError as exc:
        raise _user_error(str(exc)) from None
    from bridge.tools import shares

    if share is None:
        count = shares.process_count(fleet.vehicles[0].loop.processes, len(fleet.vehicles))
    else:
        index, count = share
        fleet = FleetConfig(vehicles=tuple(shares.split(fleet.vehicles, count)[index]))
    cfgs = fleet.vehicles
    many = len(cfgs) > 1 or share is not None  # a share's lines name their vehicle
    zc = fleet.zenoh
    if zc.insecure and zc.users_file is None and not zc.users and share is None:
        names = ", ".join(f"{c.vehicle} ({c.backend.split('?')[0]})" for c in cfgs)
        print("spider-hil serve: WARNING: zenoh.insecure = true: NO AUTHENTICATION — every "
              f"client that reaches {', '.join(zc.listen + zc.connect)} can "
              f"command {names}", file=sys.stderr, flush=True)
    if share is None and count > 1:
        signals = _StopSignals()
        flags = [*(["--gains", args.gains] if args.gains else []),
                 *(["--recorder-dir", args.recorder_dir] if args.recorder_dir else []),
                 "--start-timeout", repr(args.start_timeout),
                 *(x for ep in args.listen or [] for x in ("--listen", ep)),
                 *(x for ep in args.connect or [] for x in ("--connect", ep))]
        config = None if args.config is None else str(args.config)
        return shares.serve_in_shares(fleet, count, shares.ShareArgs(config, flags), signals,
                                      args.start_timeout, _user_error)
    from bridge.flight.scheduler import SharedLoop
    from bridge.flight.service import FlightService

    services: list[FlightService] = []
    shared = SharedLoop()  # the vehicles with loop.scheduler = "shared" (a thread once used)
    ready = threading.Event()  # every vehicle's outboxes wake one publisher thread
    try:
        for cfg in cfgs:
            try:
                services.append(FlightService(
                    cfg, scheduler=shared if cfg.loop.scheduler == "shared" else None,
                    ready=ready))
            except (BackendError, ValueError) as exc:
                raise _user_error(f"{cfg.vehicle + ': ' if many else ''}backend: {exc}") \
                    from None
    except BaseException:
        for svc in services:
            svc.stop()
        raise
    server = FleetServer(services, fleet)
    signals = _StopSignals()
    if share is not None:
        _land_when_the_parent_is_gone(signals)
    try:
        server.start()
    except (ServerError, SecurityError) as exc:
        for svc in services:
            svc.stop()
        raise _user_error(str(exc)) from None
    try:
        for svc, cfg in zip(services, cfgs, strict=True):
            who = f"{cfg.vehicle}: " if many else ""
            try:
                svc.start(timeout_s=args.start_timeout)
            except BackendError as exc:
                raise _user_error(f"{who}no plant answering at {cfg.backend}: {exc}") from None
            except GainTableError as exc:
                raise _user_error(f"{who}gain table: {exc}") from None
            except (OSError, ValueError, RuntimeError) as exc:
                raise _user_error(f"{who}cannot start: {exc}") from None
        side = _raise_side_threads(cfgs[0].loop.side_priority)
        for svc in services:
            svc.side_priority_status = side
        eps = ", ".join(zc.listen + zc.connect)
        if share is not None:
            eps = f"the parent's endpoint (process {share[0] + 1}/{share[1]})"
        for cfg in cfgs:
            print(f"spider-hil serve: {cfg.vehicle} ready on {eps} (backend {cfg.backend}, "
                  f"gains {Path(cfg.gains).name})", file=sys.stderr, flush=True)
        if share is not None:
            try:
                sys.stdout.write(f"{shares.READY}\n")
                sys.stdout.flush()
            except BrokenPipeError:
                signals.request("the parent serve gone")
        if not many:
            return _serve_until_stopped(services[0], cfgs[0], signals)
        # one shutdown per vehicle, side by side: each lands its own vehicle on a signal
        codes = [0] * len(services)

        def one(i: int, view: _StopSignals) -> None:
            codes[i] = _serve_until_stopped(services[i], cfgs[i], view, name_it=True)

        threads = [threading.Thread(target=one, args=(i, signals.view()),
                                    name=f"shutdown-{cfg.vehicle}", daemon=True)
                   for i, cfg in enumerate(cfgs)]
        for t in threads:
            t.start()
        for t in threads:
            while t.is_alive():
                t.join(0.5)
        return max(codes)
    finally:
        for svc in services:
            svc.stop()
        server.stop()


def _raise_side_threads(spec: str | int) -> str:
    """``loop.side_priority``, once every vehicle's loop runs: the process's other threads
    just below its real-time loops (spider_link.scheduling.raise_side_threads; docs/fleet.md,
    "Priorities"). First BLAS down to one thread: the service's matrices are a few dozen
    elements wide, and an OpenBLAS worker waits for its next piece of work by spinning,
    which at real-time priority takes its CPU from everything below it."""
    from spider_link.scheduling import raise_side_threads

    if spec != 0:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")
    return raise_side_threads(spec)


def _share(text: str | None) -> tuple[int, int] | None:
    """``--share I/K`` → ``(I, K)`` (0 ≤ I < K), None when absent."""
    if text is None:
        return None
    try:
        i, k = (int(x) for x in text.split("/"))
    except ValueError:
        raise _user_error(f"--share {text!r}: expected I/K") from None
    if not 0 <= i < k:
        raise _user_error(f"--share {text!r}: expected 0 <= I < K")
    return i, k


# ---------------------------------------------------------------------------- clients
def _password(args: argparse.Namespace) -> str | None:
    """The client's password: ``--password-file`` or $SPIDER_HIL_ZENOH_PASSWORD."""
    if args.password is not None:
        raise _user_error("--password is not accepted (a password on the command line is "
                          "visible to every user in ps and in the shell history): use "
                          "--password-file FILE or $SPIDER_HIL_ZENOH_PASSWORD")
    if args.password_file is None:
        return None
    try:
        text = Path(args.password_file).read_text(encoding="utf-8")
    except OSError as exc:
        raise _user_error(f"--password-file: cannot read {args.password_file}: "
                          f"{exc.strerror or exc}") from None
    pw = text.strip("\r\n")
    if not pw or "\n" in pw:
        raise _user_error(f"--password-file {args.password_file}: expected the password on "
                          "one line")
    return pw


def _vehicle(args: argparse.Namespace, name: str | None = None):
    from bridge.api.client import Vehicle

    return Vehicle(name or args.vehicle, connect=args.connect or [DEFAULT_CONNECT],
                   timeout_s=args.timeout, user=args.user, password=_password(args),
                   namespace=args.namespace, tls_root_ca=args.tls_ca, mode=args.mode)


def _client_call(fn):
    """Run ``fn()`` and turn client errors into one-line UserErrors."""
    from bridge.api.client import ClientError

    try:
        return fn()
    except ClientError as exc:
        raise _user_error(str(exc)) from None
    except TimeoutError as exc:
        raise _user_error(str(exc)) from None


def _parse_kv(items: list[str]) -> dict:
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise _user_error(f"trajectory parameter {item!r}: expected KEY=VALUE")
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def cmd_cmd(args: argparse.Namespace) -> int:
    """Send one command; print the JSON reply."""
    def run() -> dict | list | None:
        with _vehicle(args) as v:
            c = args.command
            if c == "list":
                from bridge.api.client import list_vehicles

                return list_vehicles(v.session, args.namespace, timeout_s=args.timeout)
            if c == "status":
                return v.status()
            if c == "schema":
                return v.schema()
            if c == "takeoff":
                return v.takeoff(args.altitude_m)
            if c == "goto":
                return v.goto(args.x_m, args.y_m, args.z_m, args.yaw_rad, args.duration_s)
            if c == "trajectory":
                return v.trajectory(args.kind, **_parse_kv(args.params))
            if c == "gains":
                return v.gains(args.path)
            if c == "setpoint":
                v.send_setpoint(x_m=args.x_m, y_m=args.y_m, z_m=args.z_m,
                                yaw_rad=args.yaw_rad)
                return {"ok": True, "sent": True}
            if c == "raw":
                return v.command_raw(args.raw_verb, args.payload)
            return v.command(c)

    reply = _client_call(run)
    print(json.dumps(reply, indent=2))
    return 0


def tracking_summary(states: list[dict]) -> dict:
    """Tracking metrics from ``telemetry/state`` samples.

    Parameters
    ----------
    states : list of dict
        Samples with ``t`` (s), ``x`` (12, NED) and ``ref`` ([x, y, z, ψ]).

    Returns
    -------
    dict
        ``samples``, ``duration_s`` (vehicle time), ``rms_error_m`` and ``max_error_m``
        (3-D position error), ``rms_xy_error_m``, ``rms_z_error_m``, ``final_error_m``.
    """
    from spider_hil.metrics import position_error_stats  # the statistics' one source

    errs = []
    for s in states:
        x, r = s.get("x"), s.get("ref")
        if not x or not r or any(v is None for v in (*x[:3], *r[:3])):
            continue
        errs.append((x[0] - r[0], x[1] - r[1], x[2] - r[2]))
    if not errs:
        return {"samples": 0}
    p = position_error_stats(errs)
    ts = [s["t"] for s in states if s.get("t") is not None]
    return {"samples": len(errs), "duration_s": round(max(ts) - min(ts), 3) if ts else 0.0,
            "rms_error_m": round(p["rms_m"], 4), "max_error_m": round(p["max_m"], 4),
            "rms_xy_error_m": round(p["rms_xy_m"], 4), "rms_z_error_m": round(p["rms_z_m"], 4),
            "final_error_m": round(p["final_m"], 4)}


def _wait_tracking_done(v, seen: list[str], timeout_s: float) -> str:
    """Wait until the vehicle has been TRACKING and left it; return the mode it left to."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v.check_alive()
        if "TRACKING" in seen:
            i = seen.index("TRACKING")
            after = [m for m in seen[i:] if m != "TRACKING"]
            if after:
                return after[0]
        st = v.latest_state()
        if st is None:  # no telemetry reaching us: fall back to status
            mode = v.status().get("mode")
            if mode and (not seen or seen[-1] != mode):
                seen.append(mode)
        time.sleep(0.05)
    raise TimeoutError(f"trajectory not finished within {timeout_s:g} s "
                       f"(modes seen: {' → '.join(seen) or 'none'})")


def _arm_when_settled(v, timeout_s: float = 10.0) -> dict:
    """Arm, retrying while the vehicle is still settling after a landing."""
    from bridge.api.client import CommandRejected

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return v.arm()
        except CommandRejected as exc:
            settling = "not on the ground" in exc.error or "not level" in exc.error
            if not settling or time.monotonic() > deadline:
                raise
        time.sleep(0.2)


def cmd_fly(args: argparse.Namespace) -> int:
    """Arm, take off, fly, land; print the tracking summary."""
    duration = args.duration if args.duration is not None else \
        args.loops * 2 * math.pi * args.period
    params: dict = {"ax_m": args.ax, "ay_m": args.ay, "period_s": args.period,
                    "duration_s": round(duration, 6)}
    if args.kind in ("helix", "lemniscate"):
        params["az_mps"] = args.az
    if args.kind == "ident":  # its own fixed length: the service's defaults
        from spider_hil.trajectories import Ident

        params, duration = {}, Ident().duration_s
    tracked: list[dict] = []
    seen: list[str] = []
    lock = threading.Lock()

    def on_state(st: dict) -> None:
        mode = st.get("mode")
        with lock:
            if not seen or seen[-1] != mode:
                seen.append(mode)
            if mode == "TRACKING":
                tracked.append(st)

    def run() -> dict:
        with _vehicle(args) as v:
            v.subscribe_state(on_state)
            mode = v.status()["mode"]
            if mode == "DISARMED":
                _say(args, f"{args.vehicle}: arm")
                _arm_when_settled(v)
                mode = "ARMED"
            if mode == "ARMED":
                _say(args, f"{args.vehicle}: take off to {args.altitude:g} m")
                v.takeoff(args.altitude)
                v.wait_for_mode("HOLD", timeout_s=30 + 10 * args.altitude)
            elif mode != "HOLD":
                raise _user_error(f"{args.vehicle} is in {mode}; fly needs DISARMED, ARMED "
                                  "or HOLD")
            _say(args, f"{args.vehicle}: {args.kind} for {duration:.1f} s")
            with lock:
                seen.clear()
            v.trajectory(args.kind, **params)
            end = _wait_tracking_done(v, seen, timeout_s=duration * 3 + 60)
            with lock:
                summary = tracking_summary(list(tracked))
            summary.update({"kind": args.kind, "params": params, "ended_in": end})
            if end not in ("HOLD",):
                summary["landed"] = False
                return summary
            if not args.no_land:
                _say(args, f"{args.vehicle}: land")
                v.land()
                v.wait_for_mode(("DISARMED",), timeout_s=30 + 10 * args.altitude)
                summary["landed"] = True
            return summary

    summary = _client_call(run)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.kind}: {summary.get('samples', 0)} samples over "
              f"{summary.get('duration_s', 0)} s vehicle time; position error rms "
              f"{summary.get('rms_error_m', float('nan'))} m, max "
              f"{summary.get('max_error_m', float('nan'))} m (xy rms "
              f"{summary.get('rms_xy_error_m', float('nan'))} m, z rms "
              f"{summary.get('rms_z_error_m', float('nan'))} m); ended in "
              f"{summary['ended_in']}{', landed' if summary.get('landed') else ''}")
    return 0 if summary["ended_in"] == "HOLD" else 1


def _say(args: argparse.Namespace, text: str) -> None:
    if not getattr(args, "json", False):
        print(text, file=sys.stderr, flush=True)


def cmd_watch(args: argparse.Namespace) -> int:
    """Live terminal view until Ctrl-C or ``--duration``."""
    from bridge.api.client import Vehicle
    from bridge.tools.watch import watch

    def run() -> int:
        with _vehicle(args) as first:
            others = [Vehicle(name, session=first.session, timeout_s=args.timeout,
                              namespace=args.namespace).open() for name in args.also]
            try:
                return watch([first, *others], refresh_s=args.refresh,
                             duration_s=args.duration, plain=args.plain or None)
            finally:
                for o in others:
                    o.close()

    return _client_call(run)


def cmd_foxglove(args: argparse.Namespace) -> int:
    """Serve live telemetry over Foxglove's WebSocket protocol until Ctrl-C/SIGTERM."""
    from spider_link.udp import parse_hostport

    try:
        from bridge.tools.foxglove import run_live
    except ModuleNotFoundError as exc:
        raise _user_error(f"{exc.name} is not installed: pip install "
                          "'spider-hil[foxglove]'") from None
    try:
        host, port = parse_hostport(args.listen)
    except ValueError as exc:
        raise _user_error(f"--listen: {exc}") from None
    stop = threading.Event()
    _stop_on_signals(stop)
    if args.duration is not None:
        threading.Timer(args.duration, stop.set).start()
    vehicles = [args.vehicle, *args.also]

    def ready(p: int) -> None:
        print(f"spider-hil foxglove: ws://{host}:{p} serving {', '.join(vehicles)} "
              "(Foxglove: Open connection → Foxglove WebSocket)", file=sys.stderr, flush=True)

    def run() -> int:
        with _vehicle(args) as v:
            stats = run_live(v.session, vehicles, host, port, namespace=args.namespace,
                             stop=stop, on_ready=ready)
        print(json.dumps({"bridged": stats}), flush=True)
        return 0

    return _client_call(run)


def cmd_router(args: argparse.Namespace) -> int:
    """Run a zenoh router until SIGINT/SIGTERM."""
    from bridge.api.router import Router, RouterError
    from bridge.api.security import SecurityError
    from bridge.flight.config import ConfigError, load_config

    zc = None
    namespace = "spider"
    if args.config is not None:
        try:
            cfg = load_config(args.config)
        except ConfigError as exc:
            raise _user_error(str(exc)) from None
        zc, namespace = cfg.zenoh, cfg.zenoh.namespace
    router = Router(args.listen or [DEFAULT_CONNECT], args.connect, zenoh_config=zc,
                    namespace=namespace, gossip_scouting=args.gossip)
    stop = threading.Event()
    _stop_on_signals(stop)
    try:
        router.start()
    except (RouterError, SecurityError) as exc:
        raise _user_error(str(exc)) from None
    try:
        auth = "users and roles enforced" if zc is not None and (zc.users or zc.users_file) \
            else "no authentication"
        print(f"spider-hil router: listening on {', '.join(router.listen)} ({auth})",
              file=sys.stderr, flush=True)
        stop.wait()
        return 0
    finally:
        router.stop()
