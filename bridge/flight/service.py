"""The flight service core: backend + estimator + controller + supervisor + loop thread.

:class:`FlightService` is what the Zenoh edge (:mod:`bridge.api.server`) wraps. It is
thread safe from the outside: :meth:`FlightService.submit` parses a command and has its
handler (:data:`bridge.flight.commands.VERBS`) validate it in the caller's thread (payload,
geofence, gain-table file), queues it, and waits for the loop thread to apply it at its
next tick; nothing a caller does can block or disturb the loop. What the loop publishes
goes out through two :class:`bridge.wire.Outbox` es (``telemetry``, ``events``) made here,
before anything starts, so a publisher can wait on them whatever starts first.
"""

from __future__ import annotations

import math
import os
import queue
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bridge.backends import create_backend
from bridge.flight.commands import VERBS, CommandError, Setpoint, parse_payload
from bridge.flight.config import ConfigError, ServiceConfig
from bridge.flight.loop import ControlLoop, Pending
from bridge.flight.scheduler import SharedLoop
from bridge.flight.supervisor import Supervisor
from bridge.flight.turns import side_turn
from bridge.wire import Outbox, error, event, is_ok, reply
from spider_hil.clock import Clock, MonotonicClock
from spider_link.control import stable_link_id
from spider_link.scheduling import placement

__all__ = ["FlightService"]

_REPLY_TIMEOUT_S = 3.0


class FlightService:
    """One vehicle's flight service.

    Parameters
    ----------
    config : ServiceConfig
    clock : Clock or None
        Wall clock of the real-time loop (default :class:`MonotonicClock` with
        ``config.loop.spin_us``).
    scheduler : SharedLoop or None
        The loop thread to tick in (``loop.scheduler = "shared"``); None: a thread of its
        own.
    ready : threading.Event or None
        The event its outboxes set on append; vehicles of one process given one event share
        one publisher thread (:class:`bridge.api.server.FleetServer`). None: an event of
        its own.

    Attributes
    ----------
    vehicle_id : str
    telemetry : bridge.wire.Outbox
        :class:`bridge.wire.StateSample` s appended by the loop at
        ``config.telemetry.state_hz`` (maxlen 512; the publisher pops from the left).
    events : bridge.wire.Outbox
        :class:`bridge.wire.Event` s (``seq`` numbered here) on every supervisor transition
        and refusal (maxlen 512).
    ready : threading.Event
        Set on every append to either (a publisher waits on it).

    Raises
    ------
    BackendError
        The backend URI is invalid (unknown scheme, bad parameters); nothing is opened.
    """

    def __init__(self, config: ServiceConfig, clock: Clock | None = None,
                 scheduler: SharedLoop | None = None, ready: threading.Event | None = None):
        self.config = config
        #: the loop thread this vehicle shares with others (``loop.scheduler = "shared"``),
        #: None: a thread of its own
        self.scheduler = scheduler
        #: what the process's other threads run at (``loop.side_priority``): set by
        #: ``spider-hil serve``, which owns the process; "off" in a program of one's own
        self.side_priority_status = "off"
        self._left: threading.Event | None = None
        self.vehicle_id = config.vehicle
        self.clock = clock or MonotonicClock(spin_ns=config.loop.spin_us * 1000)
        self.ready = ready if ready is not None else threading.Event()
        self.telemetry = Outbox(512, self.ready)
        self.events = Outbox(512, self.ready)
        self.backend = create_backend(config.backend)
        # one stable MAVLink identity per host and vehicle (docs/protocol.md, "Control
        # authority"): a restart here keeps it, another host gets another
        self.backend.link_id = stable_link_id(config.vehicle)
        self._event_seq = 0
        self._event_lock = threading.Lock()
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._urgent: queue.SimpleQueue = queue.SimpleQueue()  # kill: ahead of the others
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._loop: ControlLoop | None = None
        self._schedule = None
        self._gains_path: Path | None = None
        self._supervisor: Supervisor | None = None
        self._recorder = None
        self._started = False
        self._stopped = False
        self._lock = threading.Lock()
        self.rejected_commands = 0
        self.accepted_commands = 0
        #: refused streamed inputs by stream (malformed setpoint, malformed mocap pose)
        self.stream_rejected: dict[str, int] = {}
        self._stream_last: dict[str, float] = {}
        self._stream_lock = threading.Lock()

    # -- events ----------------------------------------------------------------------------
    def _on_event(self, ev: dict) -> None:
        if isinstance(ev.get("t"), float):
            ev = {**ev, "t": round(ev["t"], 6)}
        with self._event_lock:
            self._event_seq += 1
            ev = {"seq": self._event_seq, **ev}
            self.events.append(ev)
        rec = self._recorder
        if rec is not None:
            if ev.get("from") == "DISARMED" and ev.get("to") == "ARMED" and not rec.active:
                # the one place a flight file begins: with the flight's first event (the
                # loop records rows while it is active and ends it on DISARMED)
                rec.begin()
            rec.note_event(ev)

    # -- lifecycle -------------------------------------------------------------------------
    def _make_controller(self, schedule):
        from spider_hil.controller import TrackingController

        c = self.config.controller
        return TrackingController(schedule, form=c.form, scheduling=c.scheduling)

    def start(self, timeout_s: float = 5.0) -> None:
        """Load the gains, open the backend, start the loop thread.

        Raises
        ------
        GainTableError
            The gain table does not load (message names the problem).
        BackendError
            No vehicle answers within ``timeout_s``.
        RuntimeError
            Already started, or the loop did not tick within ``timeout_s``.
        """
        from spider_hil.gaintable import load_table

        with self._lock:
            if self._started:
                raise RuntimeError("service already started")
            if self._stopped:
                raise RuntimeError("service stopped: a stopped service does not start again")
            self._started = True
        cfg = self.config
        if cfg.recorder.directory is not None:
            _check_writable(cfg.recorder.directory)
        try:  # "auto" in lockstep: the CPU the lockstep plant's --cpu auto takes too
            loop_cpus = placement(cfg.loop.cpu, bool(self.backend.lockstep))
        except ValueError as exc:
            raise ConfigError(f"loop.cpu: {exc}") from None
        self._schedule = load_table(cfg.gains)
        self._gains_path = Path(cfg.gains)
        controller = self._make_controller(self._schedule)
        self.backend.open(timeout_s)
        if cfg.loop.switch_interval_us:
            sys.setswitchinterval(cfg.loop.switch_interval_us * 1e-6)
        try:
            estimator = self.backend.make_estimator(airframe=self._schedule.airframe)
            sup = Supervisor(cfg.safety, self._schedule.airframe.omega_sq_max,
                             on_event=self._on_event)
            self._supervisor = sup
            rec = None
            if cfg.recorder.directory is not None:
                from bridge.flight.recorder import FlightRecorder

                rec = FlightRecorder(cfg.recorder.directory, cfg.vehicle,
                                     meta=self._recorder_meta(),
                                     flush_interval_s=cfg.recorder.flush_interval_s)
                self._recorder = rec
            period = float(self._schedule.period_s)
            every = max(1, int(round(1.0 / (cfg.telemetry.state_hz * period))))
            self._loop = ControlLoop(
                self.backend, estimator, controller, sup, period, clock=self.clock,
                commands=self._commands, urgent=self._urgent, telemetry=self.telemetry,
                telemetry_every=every,
                recorder=rec, gc_mode=cfg.loop.gc_mode, on_gains=self._swap_gains,
                wait_timeout_s=min(0.05, cfg.safety.link_timeout_s / 2),
                realtime_priority=cfg.loop.realtime_priority, cpu=loop_cpus,
                recorder_min_free_bytes=int(cfg.recorder.min_free_mb * 1e6),
                recorder_on_failure=cfg.recorder.on_failure)
            if loop_cpus:
                self.backend.share_cpu_with_plant()
            self.backend.retransmit_s = min(self.backend.retransmit_s,
                                            cfg.loop.lockstep_retransmit_s)
            if self.scheduler is not None:
                try:
                    self._left = self.scheduler.add(self._loop, self._stop, self._loop_ended)
                except ValueError as exc:
                    raise ConfigError(f"loop.scheduler: {exc}") from None
            else:
                self._thread = threading.Thread(target=self._run,
                                                name=f"loop-{cfg.vehicle}", daemon=True)
                self._thread.start()
            if not self._loop.ticks_done.wait(timeout_s):
                raise RuntimeError("control loop did not start ticking within "
                                   f"{timeout_s:g} s")
        except BaseException:
            self.stop()
            raise

    def _run(self) -> None:
        try:
            self._loop.run(self._stop)
        except BaseException as exc:  # noqa: BLE001 - reported via status and an event
            self._loop_ended(exc)

    def _loop_ended(self, exc: BaseException | None) -> None:
        """The loop thread stopped ticking this vehicle: ``exc`` ended it (None: asked)."""
        if exc is not None:
            mode = self._supervisor.mode.value
            self._on_event(event(self._loop.t_s, mode, mode,
                                 f"loop crashed: {type(exc).__name__}: {exc}"))

    @property
    def loop_thread(self) -> threading.Thread | None:
        """The thread that ticks this vehicle (its own, or the shared loop's)."""
        return self.scheduler.thread if self.scheduler is not None else self._thread

    def _recorder_meta(self) -> dict:
        s = self._schedule
        return {"gains": {"id": s.table_id, "sha256": s.sha256, "path": str(self.config.gains)},
                "backend": self.config.backend, "lockstep": bool(self.backend.lockstep),
                "period_s": float(s.period_s),
                "controller": self.config.controller.model_dump(),
                "safety": self.config.safety.model_dump(mode="json")}

    def stop(self) -> None:
        """Stop the loop, close the backend and the recorder (idempotent)."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        if self._left is not None and self.loop_thread is not threading.current_thread():
            self._left.wait(5.0)
        try:
            self.backend.close()
        finally:
            if self._recorder is not None:
                self._recorder.close()

    def __enter__(self) -> FlightService:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """True while the loop thread runs."""
        return self._loop is not None and self._loop.running and not self._stop.is_set()

    # -- commands --------------------------------------------------------------------------
    def _reject(self, err: CommandError | dict) -> dict:
        self.rejected_commands += 1
        return err.as_reply() if isinstance(err, CommandError) else err

    def current_x(self) -> np.ndarray:
        """A copy of the newest state estimate, shape (12,) (zeros before the start)."""
        return self._loop.x.copy() if self._loop is not None else np.zeros(12)

    def _queue(self, p: Pending, urgent: bool, timeout_s: float, late: str) -> dict:
        """Hand ``p`` to the loop thread and wait for its reply; ``late`` is the error when
        the loop does not take it within ``timeout_s`` (the command is then cancelled: it
        is never applied later)."""
        (self._urgent if urgent else self._commands).put(p)
        if not p.done.wait(timeout_s):
            with p.lock:
                if p.result is None:  # (applied, its caller not woken yet: the reply stands)
                    p.cancelled = True
                    return error(late)
        return p.result or error("no result")

    def submit(self, verb: str, payload: bytes | str | dict | None = None) -> dict:
        """Validate and execute a command at the loop's next tick.

        Parameters
        ----------
        verb : str
            ``arm``, ``disarm``, ``takeoff``, ``land``, ``hold``, ``goto``, ``trajectory``,
            ``stop``, ``kill``, ``gains``, or ``setpoint``.
        payload : bytes, str, dict or None
            JSON object (empty = ``{}``).

        Returns
        -------
        dict
            ``{"ok": True, "mode": …, …}`` with what was done, or
            ``{"ok": False, "error": …, "field": …}``. Never raises for bad input.

        Notes
        -----
        The payload is parsed here (:func:`bridge.flight.commands.parse_payload`), then the verb's
        handler (:data:`bridge.flight.commands.VERBS`) validates it in this thread and applies it
        in the loop thread; ``kill`` goes ahead of the commands queued before it.
        """
        try:
            if not isinstance(verb, str):
                raise CommandError("verb must be a string", "verb")
            with side_turn():  # Python work: in the real-time loop's slack (turns.py)
                model = parse_payload(verb, payload)
        except CommandError as exc:
            return self._reject(exc)
        if verb == "setpoint":  # streamed: no reply from the loop
            err = self._put_model_setpoint(model)
            return err if err is not None else {"ok": True, "queued": True}
        if not self.running:
            if verb == "kill" and self._loop is not None:
                # the loop is gone (it sent motors off as its last act); obey anyway
                sent = self._loop.motors_off()
                sent = self.backend.kill_now() or sent
                return {"ok": sent, "mode": "KILLED", "note": "control loop not running: "
                        "motors off sent to the vehicle directly",
                        **({} if sent else {"error": "sending motors off failed"})}
            return self._reject(error("service not running"))
        handler = VERBS[verb]
        try:
            arg = handler.validate(self, model)  # (its Python work takes the turn itself)
        except CommandError as exc:
            return self._reject(exc)
        res = self._queue(Pending(verb, arg), handler.urgent, _REPLY_TIMEOUT_S,
                          f"the control loop did not take the command within "
                          f"{_REPLY_TIMEOUT_S:g} s")
        if is_ok(res):
            self.accepted_commands += 1
        else:
            self.rejected_commands += 1
        return res

    def shutdown(self, why: str) -> dict:
        """Begin a stop that lands first: a flying vehicle lands, an armed one disarms;
        from then on only ``land``, ``disarm`` and ``kill`` are accepted.

        Parameters
        ----------
        why : str
            What asked for it (``"SIGTERM"``), for the event.

        Returns
        -------
        dict
            ``{"ok": True, "mode": …, "landing": bool}``, or an error reply when the loop is
            not running (nothing to land: the loop's last act was motors off).
        """
        if not self.running:
            return error("service not running")
        return self._queue(Pending("shutdown", why), False, _REPLY_TIMEOUT_S,
                           "the control loop did not take the shutdown")

    @property
    def mode(self) -> str:
        """The supervisor's mode now (``DISARMED`` before the start)."""
        sup = self._supervisor
        return sup.mode.value if sup is not None else "DISARMED"

    def reset_vehicle(self, pose_ned=(0.0, 0.0, 0.0, 0.0)) -> dict:
        """Restart the vehicle's run where the backend supports it (the software plant).

        Only while DISARMED; executed in the loop thread (it blocks the loop for the
        plant's acknowledgement, at most ~2 s — harmless with the motors off).

        Parameters
        ----------
        pose_ned : sequence of 4 float
            ``(x_m, y_m, z_m, yaw_rad)`` of the new initial pose (``z = 0``: landed).

        Returns
        -------
        dict
            ``{"ok": True, …}`` or an error reply.
        """
        if not self.running:
            return error("service not running")
        try:
            x, y, z, yaw = (float(v) for v in pose_ned)
        except (TypeError, ValueError):
            return error("pose_ned must be 4 numbers", "pose_ned")
        if not all(math.isfinite(v) for v in (x, y, z, yaw)) or z > 0.0:
            return error("pose must be finite with z <= 0", "pose_ned")
        x0 = np.zeros(12)
        x0[[0, 1, 2, 5]] = x, y, z, yaw
        return self._queue(Pending("reset", x0), False, _REPLY_TIMEOUT_S + 2.0,
                           "the control loop did not take the reset")

    def load_gains(self, path_text: str) -> tuple:
        """``gains``' validation (caller's thread): load the table at ``path_text`` and
        build its controller.

        Returns
        -------
        tuple
            ``(schedule, controller, path)`` for :meth:`_swap_gains`.

        Raises
        ------
        CommandError
            The table does not load, or its period is not the loop's (field ``path``).
        """
        from spider_hil.gaintable import GainTableError, load_table

        path = Path(path_text).expanduser()
        if not path.is_absolute() and self._gains_path is not None:
            # a client does not know the service's working directory: a relative path is
            # first looked up next to the table flown now (the shipped tables' folder)
            beside = self._gains_path.parent / path
            if beside.exists():
                path = beside
        try:
            schedule = load_table(path)
        except GainTableError as exc:
            raise CommandError(str(exc), "path") from None
        except OSError as exc:
            raise CommandError(f"cannot read {path}: {exc.strerror}", "path") from None
        try:
            controller = self._make_controller(schedule)
        except ValueError as exc:
            raise CommandError(str(exc), "path") from None
        if abs(schedule.period_s - self._schedule.period_s) > 1e-12:
            raise CommandError(f"table period {schedule.period_s} s differs from the loop's "
                               f"{self._schedule.period_s} s", "path")
        return (schedule, controller, path)

    def _swap_gains(self, arg: tuple) -> dict:
        """``gains`` in the loop thread (DISARMED: checked by its handler): fly ``arg``,
        what :meth:`load_gains` returned."""
        schedule, controller, path = arg
        self._loop.controller = controller
        self._schedule = schedule
        self._gains_path = path
        mode = self._supervisor.mode.value
        self._on_event(event(self._loop.t_s, mode, mode,
                             f"gain table swapped to {schedule.table_id} ({path})"))
        return reply(mode, gains={"id": schedule.table_id, "sha256": schedule.sha256,
                                  "path": str(path)})

    def _put_model_setpoint(self, model: Setpoint) -> dict | None:
        if not self.running:
            return self._reject(error("service not running"))
        self._loop.put_setpoint(model)
        return None

    def put_setpoint(self, payload) -> dict | None:
        """Stream a setpoint (fire and forget; applied at the next tick).

        Returns
        -------
        dict or None
            None when queued; an error reply for a malformed payload. State refusals
            (not HOLD/TRACKING, outside the geofence) appear in :attr:`events` (the first
            of a run) and in ``status()["setpoints"]``.
        """
        try:
            with side_turn():  # a stream of them: each parse in the real-time loop's slack
                model = parse_payload("setpoint", payload)
        except CommandError as exc:
            self.note_rejected_stream("setpoint", exc.as_reply()["error"])
            return self._reject(exc)
        return self._put_model_setpoint(model)

    def note_rejected_stream(self, stream: str, why: str) -> None:
        """Count a refused streamed input (``setpoint``, ``mocap``); the first of a run (none
        in the second before) is an event. Safe from any thread."""
        now = time.monotonic()
        with self._stream_lock:
            n = self.stream_rejected.get(stream, 0) + 1
            self.stream_rejected[stream] = n
            first = now - self._stream_last.get(stream, -math.inf) > 1.0
            self._stream_last[stream] = now
        if first:
            sup = self._supervisor
            mode = sup.mode.value if sup is not None else "DISARMED"
            t = self._loop.t_s if self._loop is not None else 0.0
            self._on_event(event(t, mode, mode, f"rejected {stream}: {why} (first of a run; "
                                                "counted in status.setpoints / status.zenoh)",
                                 rejected=stream))

    def recorder_problem(self) -> str | None:
        """Why this vehicle's flight could not be recorded now, or None (``arm``'s
        validation: probes the recorder's folder in the caller's thread)."""
        loop = self._loop
        return None if loop is None else loop.recorder_problem()

    # -- status ----------------------------------------------------------------------------
    def loop_stats(self) -> dict:
        """Timing statistics (period error and compute time p50/p99/max in ms, overruns,
        stale observations, ticks)."""
        if self._loop is None:
            return {"ticks": 0}
        d = self._loop.stats.snapshot()
        d["lockstep"] = self._loop.lockstep
        d["realtime_priority"] = self._loop.priority_status
        d["side_priority"] = self.side_priority_status
        d["cpu"] = self._loop.cpu_status
        d["scheduler"] = "own" if self.scheduler is None else "shared"
        d["period_ms"] = self._loop.period_s * 1e3
        d["t_s"] = round(self._loop.t_s, 6)
        lp = self._loop
        d["faults"] = lp.faults
        d["fault_streak"] = lp.fault_streak
        d["estimator_faults"] = lp.estimator_faults
        d["last_fault"] = lp.last_fault or None
        d["vehicle_restarts"] = lp.vehicle_restarts
        d["stalls"] = lp.stalls
        return d

    def status(self) -> dict:
        """Everything an operator wants to see, as a JSON-ready dict."""
        sup = self._supervisor
        loop = self._loop
        out: dict = {"vehicle": self.vehicle_id, "backend": self.config.backend,
                     "running": self.running,
                     "mode": sup.mode.value if sup else "DISARMED",
                     "armed": bool(sup.armed) if sup else False,
                     "service": {"host": socket.gethostname(), "pid": os.getpid(),
                                 "stopping": sup.stopping if sup else None}}
        try:
            h = self.backend.health().as_dict()
        except Exception:  # noqa: BLE001 - status must always answer
            h = {"connected": False}
        # everything the service uses to refuse arming or to start a failsafe
        # (docs/zenoh-api.md, "status"): counters, the measured link quality (RTT, loss,
        # relay cut and lock, distrust), and who controls the vehicle
        b = self.backend
        for fn in (b.link_counters, b.link_stats):
            try:
                h.update(fn())
            except Exception:  # noqa: BLE001
                pass
        h["control"] = b.control_status()
        h["vehicle_mode"] = b.vehicle.mode if b.vehicle is not None else None
        h["vehicle_cut"] = b.vehicle_cut()
        if (battery := b.battery()) is not None:
            out["battery"] = battery
        try:  # read from the query thread while the loop thread updates the link
            ok, why = b.arm_allowed()
        except Exception as exc:  # noqa: BLE001 - status must always answer
            ok, why = False, f"not known now ({type(exc).__name__})"
        h["arm_allowed"] = ok
        h["arm_refusal"] = why or None
        if loop is not None and loop.last_obs_wall_ns:
            age = (time.monotonic_ns() - loop.last_obs_wall_ns) * 1e-9
            h["observation_age_s"] = round(age, 4)
            h["fresh"] = sup is not None and sup.link_fresh(age)
        else:
            h["observation_age_s"] = None
            h["fresh"] = False
        out["link"] = h
        s = self._schedule
        out["gains"] = {"id": s.table_id, "sha256": s.sha256, "path": str(self._gains_path)} \
            if s is not None else None
        out["controller"] = self.config.controller.model_dump()
        out["loop"] = self.loop_stats()
        if sup is not None and "battery" in out:
            out["battery"]["refuse_arm"] = sup.battery_refusal()
        if loop is not None:
            out["t_s"] = round(loop.t_s, 6)
            x = loop.x
            out["position_ned_m"] = [round(float(v), 4) for v in x[:3]]
            out["yaw_rad"] = round(float(x[5]), 4) if math.isfinite(x[5]) else None
            malformed = self.stream_rejected.get("setpoint", 0)
            out["setpoints"] = {"applied": loop.setpoints_applied,
                                "rejected": loop.setpoints_rejected + malformed,
                                "malformed": malformed}
            if loop.error is not None:
                out["loop_error"] = f"{type(loop.error).__name__}: {loop.error}"
            try:
                out["estimator"] = loop.estimator.health()
            except Exception:  # noqa: BLE001
                out["estimator"] = None
        if sup is not None:
            out["supervisor"] = sup.status()
        out["commands"] = {"accepted": self.accepted_commands,
                           "rejected": self.rejected_commands}
        rec = self._recorder
        out["recorder"] = None if rec is None else {
            "directory": str(rec.directory), "active": rec.active,
            "file": str(rec.path) if rec.path else None, "rows": rec.rows,
            "dropped_rows": rec.dropped_rows, "write_errors": rec.write_errors,
            "on_failure": self.config.recorder.on_failure,
            "error": getattr(self._loop, "recorder_error", None) or rec.error}
        return out


def _check_writable(directory) -> None:
    """Refuse to start when the recorder cannot write its folder (say which and why)."""
    from bridge.flight.config import ConfigError
    from bridge.flight.recorder import write_problem

    why = write_problem(directory)
    if why is not None:
        raise ConfigError(f"recorder.directory: {why}")
