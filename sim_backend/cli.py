"""``spider-hil plant`` (the software plant) and ``spider-hil netem`` (impairment proxy)."""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import sys
import threading

from spider_link.scheduling import (
    AUTO_RT_PRIORITY,
    pin_cpus,
    placement,
    request_fifo,
    single_cpu,
)

__all__ = ["register", "cmd_plant", "cmd_netem", "plant_airframes", "AUTO_RT_PRIORITY"]


def _floats(text: str, n: tuple[int, ...], what: str) -> tuple[float, ...]:
    from spider_hil.cli import UserError

    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"{what}: {text!r} is not a comma-separated list of numbers") from None
    if len(vals) not in n:
        raise UserError(f"{what}: expected {' or '.join(map(str, n))} numbers, got {len(vals)}")
    return vals


def register(sub) -> None:
    """Register the ``plant`` and ``netem`` verbs."""
    p = sub.add_parser(
        "plant", help="run the software plant (simulated drone over MAVLink/UDP)",
        description="The nonlinear Rolling Spider over MAVLink 2/UDP; protocol in "
                    "docs/protocol.md. One stats line a second on stderr; exits cleanly "
                    "on SIGINT/SIGTERM.")
    p.add_argument("--bind", default="127.0.0.1:14560", metavar="HOST:PORT",
                   help="address of vehicle 0; vehicle i binds PORT+i (port 0: free ports)")
    p.add_argument("--lockstep", action="store_true",
                   help="plant-owned clock: step once per command (default: real time)")
    p.add_argument("--profile", choices=("truth", "sensors"), default="truth",
                   help="send ODOMETRY (truth) or IMU/sonar/flow (sensors)")
    p.add_argument("--vehicles", type=int, default=1, metavar="N")
    p.add_argument("--sign", metavar="KEYFILE",
                   help="MAVLink 2 signing key file (64 hex chars); require signed input")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--faults", default="", metavar="KEY=VALUE,...",
                   help="fault injection, e.g. drop=5,tx.delay_ms=3,rx.dup=2 "
                        "(rx/tx as seen from the plant)")
    p.add_argument("--emit-truth", action="store_true",
                   help="sensors profile: also send truth ODOMETRY from component 25 "
                        "(evaluation only)")
    p.add_argument("--airframe", action="append", default=None, metavar="FILE.toml",
                   help="fly this airframe: the [airframe] table (keys and SI units of the "
                        "gain-table specs, gains/*.toml; missing keys keep the Rolling "
                        "Spider's), e.g. examples/airframe-heavy.toml; once for every "
                        "vehicle or once per vehicle (--vehicles N: vehicle i gets the i-th)")
    p.add_argument("--motor-tau", type=float, default=None, metavar="SECONDS",
                   help="first-order motor time constant (default: the airframe's, 0); "
                        "overrides --airframe's motor_tau_s")
    p.add_argument("--wind", default=None, metavar="FX,FY,FZ",
                   help="constant disturbance force (N, NED)")
    p.add_argument("--gust", default=None, metavar="SIGMA_N[,TAU_S]",
                   help="Gauss-Markov gust force std per axis (N) and correlation time (s)")
    p.add_argument("--initial-pose", default=None, metavar="X,Y,Z,YAW",
                   help="start pose (m NED, rad); z=0 landed")
    p.add_argument("--physics", choices=("fast", "compiled", "reference"), default="fast",
                   help="fast: scalar RK4 (default); compiled: the same RK4 compiled "
                        "(numba, spider-hil[fast]): for fleets and fast lockstep; "
                        "reference: the array model")
    p.add_argument("--substeps", type=int, default=1)
    p.add_argument("--resend-timeout-ms", type=float, default=20.0)
    p.add_argument("--lockstep-spin-us", type=float, default=None, metavar="US",
                   help="lockstep: busy-poll this long for the next command before sleeping "
                        "while the peer answers that fast (default 0 when pinned, else 2000)")
    p.add_argument("--cpu", default="off", metavar="off|auto|LIST",
                   help="pin the plant to these CPUs (e.g. 0 or 0,1); auto: in lockstep the "
                        "lowest CPU available, where the service's loop.cpu = auto puts its "
                        "loop thread too (one CPU: a round trip is a context switch, no "
                        "busy-polling — the choice on a small or loaded machine); in real "
                        "time unpinned. off (default): not pinned; in lockstep both sides "
                        "then busy-poll on two CPUs (fastest with two free cores)")
    p.add_argument("--watchdog-ms", type=float, default=100.0,
                   help="real time: cut the motors (latched until a disarmed command) when "
                        "no command came for this long while they run (default 100)")
    p.add_argument("--battery-minutes", type=float, default=8.0, metavar="M",
                   help="hover endurance of the simulated 1S LiPo from full to empty, in "
                        "plant time (default 8, the Rolling Spider's); the motors are cut at "
                        "empty; 0 = an ideal battery that never runs down")
    p.add_argument("--timing-log", default=None, metavar="PATH",
                   help="real time: write every step's lateness (ns) as JSON on exit")
    p.add_argument("--rt-priority", default="auto", metavar="PRIO",
                   help="SCHED_FIFO priority 1-99, 0 = normal scheduling, auto (default) = "
                        "try 10 in real time and fall back to normal if not permitted, "
                        "normal in lockstep")
    p.add_argument("--quiet", action="store_true", help="no stats lines")
    p.set_defaults(func=cmd_plant)

    n = sub.add_parser(
        "netem", help="UDP impairment proxy (drop, delay, jitter, dup, reorder, corrupt)",
        description="Forward UDP between one client (whoever sends to --listen) and "
                    "--target, impairing both directions (seeded).")
    n.add_argument("--listen", required=True, metavar="HOST:PORT")
    n.add_argument("--target", required=True, metavar="HOST:PORT")
    n.add_argument("--drop", type=float, default=0.0, metavar="PCT")
    n.add_argument("--delay-ms", type=float, default=0.0)
    n.add_argument("--jitter-ms", type=float, default=0.0)
    n.add_argument("--dup", type=float, default=0.0, metavar="PCT")
    n.add_argument("--reorder", type=float, default=0.0, metavar="PCT")
    n.add_argument("--reorder-ms", type=float, default=10.0)
    n.add_argument("--corrupt", type=float, default=0.0, metavar="PCT")
    n.add_argument("--spec", default="", metavar="DIR.KEY=VALUE,...",
                   help="per-direction overrides, e.g. up.drop=5,down.delay_ms=2 "
                        "(up = client to target)")
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--quiet", action="store_true")
    n.set_defaults(func=cmd_netem)


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def _err(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def plant_airframes(files: list[str], vehicles: int, motor_tau_s: float | None = None
                    ) -> list:
    """The airframes of ``--airframe`` given ``files`` times for ``vehicles`` vehicles: one
    (every vehicle; the Rolling Spider when no file), or one per vehicle.

    Parameters
    ----------
    files : list of str
        The ``--airframe`` files, in order.
    vehicles : int
        ``--vehicles``.
    motor_tau_s : float or None
        ``--motor-tau`` (s): replaces every airframe's ``motor_tau_s``.

    Returns
    -------
    list of Airframe
        One (every vehicle flies it) or ``vehicles`` (vehicle *i* flies the *i*-th).

    Raises
    ------
    UserError
        A count other than 0, 1 or ``vehicles``; a file :func:`load_airframe_toml` refuses
        (``--airframe FILE: <reason>``); a negative ``motor_tau_s``.
    """
    from pydantic import ValidationError

    from spider_hil.airframe import ROLLING_SPIDER, AirframeFileError, load_airframe_toml
    from spider_hil.cli import UserError

    if len(files) not in (0, 1, vehicles):
        raise UserError(f"--airframe given {len(files)} times for {vehicles} vehicle(s): give it "
                        f"once (every vehicle) or {vehicles} times (vehicle i gets the i-th)")
    out = []
    for f in files:
        try:
            out.append(load_airframe_toml(f))
        except AirframeFileError as exc:
            raise UserError(f"--airframe {f}: {exc}") from None
    out = out or [ROLLING_SPIDER]
    if motor_tau_s is not None:
        try:
            out = [type(af).model_validate({**af.fingerprint(), "motor_tau_s": motor_tau_s})
                   for af in out]
        except ValidationError:
            raise UserError(f"--motor-tau must be >= 0, got {motor_tau_s}") from None
    return out


def cmd_plant(args: argparse.Namespace) -> int:
    """Run the plant until SIGINT/SIGTERM."""
    from pydantic import ValidationError

    from spider_hil.cli import UserError
    from spider_link.keys import KeyFileError, load_key
    from spider_link.udp import parse_hostport

    from .plant import Plant, PlantConfig

    try:
        host, port = parse_hostport(args.bind)
    except ValueError as exc:
        raise UserError(f"--bind: {exc}") from None
    key = None
    if args.sign:
        try:
            key = load_key(args.sign)
        except KeyFileError as exc:
            raise UserError(f"--sign: {exc}") from None
    kw: dict = {}
    airframes = plant_airframes(args.airframe or [], args.vehicles, args.motor_tau)
    if len(airframes) == 1:
        kw["airframe"] = airframes[0]
    elif airframes:
        kw["vehicle_airframes"] = tuple(airframes)
    if args.wind:
        kw["wind_ned_n"] = _floats(args.wind, (3,), "--wind")
    if args.gust:
        g = _floats(args.gust, (1, 2), "--gust")
        kw["gust_sigma_n"] = g[0]
        if len(g) == 2:
            kw["gust_tau_s"] = g[1]
    if args.initial_pose:
        kw["initial_pose"] = _floats(args.initial_pose, (4,), "--initial-pose")
    try:
        cpus = placement(args.cpu, args.lockstep)
    except ValueError as exc:
        raise UserError(f"--cpu: {exc}") from None
    try:
        cfg = PlantConfig(host=host, port=port, vehicles=args.vehicles, lockstep=args.lockstep,
                          profile=args.profile, emit_truth=args.emit_truth, seed=args.seed,
                          faults=args.faults, physics=args.physics, substeps=args.substeps,
                          resend_timeout_s=args.resend_timeout_ms * 1e-3,
                          lockstep_spin_s=(args.lockstep_spin_us if args.lockstep_spin_us
                                           is not None else
                                           (0.0 if cpus or single_cpu() else 2000.0))
                          * 1e-6,
                          watchdog_s=args.watchdog_ms * 1e-3,
                          battery_minutes=args.battery_minutes, **kw)
    except ValidationError as exc:
        e = exc.errors()[0]
        loc = ".".join(str(x) for x in e.get("loc", ()))
        raise UserError(f"invalid option {loc}: {e['msg']}") from None
    if cfg.port and cfg.port + cfg.vehicles - 1 > 65535:
        raise UserError("--vehicles: ports would go past 65535")
    plant = Plant(cfg, key, log=None if args.quiet else _err,
                  record_timing=bool(args.timing_log))
    try:
        plant.open()
    except OSError as exc:
        raise UserError(str(exc.strerror or exc)) from None
    if cpus:
        try:
            pin_cpus(cpus)
        except ValueError as exc:
            plant.close()
            raise UserError(f"--cpu: {exc}") from None
    sched = "normal"
    if args.rt_priority == "auto":
        prio, required = (0 if cfg.lockstep else AUTO_RT_PRIORITY), False
    else:
        try:
            prio, required = int(args.rt_priority), True
        except ValueError:
            plant.close()
            raise UserError(f"--rt-priority must be auto or 0..99, got {args.rt_priority!r}"
                            ) from None
    if prio:
        granted, sched = request_fifo(prio)
        if not granted and required:
            plant.close()
            raise UserError(f"--rt-priority {prio}: {sched}") from None
    stop = threading.Event()
    _stop_on_signals(stop)
    gc.collect()
    gc.freeze()  # start-up objects are never scanned again: shorter GC pauses
    mode = "lockstep" if cfg.lockstep else "real time"
    addrs = " ".join(f"{h}:{p}" for h, p in plant.addresses)
    cpus = ",".join(str(c) for c in sorted(os.sched_getaffinity(0)))
    _err(f"plant listening {addrs} ({mode}, {cfg.profile}, {cfg.vehicles} vehicle(s), "
         f"signing {'on' if key else 'off'}, seed {cfg.seed}, scheduling {sched}, "
         f"cpus {cpus}, airframe {' '.join(args.airframe) if args.airframe else 'default'})")
    try:
        plant.serve_forever(stop)
    finally:
        plant.close()
        if args.timing_log:
            with open(args.timing_log, "w") as f:
                json.dump({"period_ns": cfg.period_us * 1000,
                           "lateness_ns": list(plant.lateness_ns),
                           "step_times_ns": list(plant.step_times_ns),
                           "stats": plant.stats()["total"]}, f)
        if not args.quiet:
            _err("final " + plant.stats_line())
    return 0


def cmd_netem(args: argparse.Namespace) -> int:
    """Run the impairment proxy until SIGINT/SIGTERM."""
    from spider_hil.cli import UserError
    from spider_link.netem import FAULT_KEYS, parse_fault_spec
    from spider_link.proxy import run_proxy
    from spider_link.udp import parse_hostport

    try:
        listen = parse_hostport(args.listen)
        target = parse_hostport(args.target)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    base = {"drop": args.drop, "delay_ms": args.delay_ms, "jitter_ms": args.jitter_ms,
            "dup": args.dup, "reorder": args.reorder, "reorder_ms": args.reorder_ms,
            "corrupt": args.corrupt}
    assert set(base) <= set(FAULT_KEYS)
    spec = ",".join(f"{k}={v}" for k, v in base.items())
    if args.spec:
        spec += "," + args.spec
    try:
        d = parse_fault_spec(spec, ("up", "down"))
    except ValueError as exc:
        raise UserError(str(exc)) from None
    stop = threading.Event()
    _stop_on_signals(stop)
    def ready(addr):
        _err(f"netem listening {addr[0]}:{addr[1]} -> {target[0]}:{target[1]} "
             f"up={d['up'].model_dump()} down={d['down'].model_dump()} seed={args.seed}")

    try:
        res = run_proxy(listen, target, d["up"], d["down"], args.seed, stop, ready=ready,
                        log=None if args.quiet else _err)
    except OSError as exc:
        raise UserError(str(exc)) from None
    _err(f"netem final {res}")
    return 0
