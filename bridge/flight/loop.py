"""The 5 ms control loop: one code path for real-time and lockstep backends.

Each tick:

1. the newest observation — real time: sleep (then spin) to the absolute deadline
   ``t0 + k·T`` on the :class:`~spider_hil.clock.Clock`, then ``backend.poll()`` (never
   blocks); lockstep: ``backend.wait()`` for the plant's next state (the plant's time is the
   loop's time, so a flight runs as fast as the work allows);
2. the estimator folds it in (identity for truth links);
3. queued commands (the urgent ``kill`` first, then at most 8 others, or the tick's share
   of a shared real-time loop's four a round; each by its handler in
   :data:`bridge.flight.commands.VERBS`) and the newest streamed setpoint are applied
   (:class:`Supervisor`);
4. the supervisor's safety rules and mode progression;
5. the reference at the loop time, the controller step (integrator frozen on the ground),
   or motors off / idle by the supervisor;
6. ``backend.send``; the flight recorder row; decimated telemetry into a deque (a
   publisher drains it; nothing here can block on it); timing statistics.

An overrun (the tick ends past the next deadline) is counted and the loop resumes on the
next future deadline — no burst of catch-up ticks. The garbage collector is kept out of the
hot path: ``gc.freeze()`` + ``gc.disable()`` while any loop of the process runs (the first
to start takes the collector over, the last to stop gives it back: a fleet's loops share
it), with young-generation collections only in the slack after a tick's work.

In lockstep, while the vehicle is DISARMED (or KILLED) the loop is paced at the wall clock,
so an idle service does not spin the plant at full speed.
"""

from __future__ import annotations

import array
import gc
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from bridge.flight.commands import VERBS
from bridge.flight.cputime import ThreadTimes
from bridge.flight.supervisor import Mode, MotorState, Supervisor
from bridge.flight.turns import loop_turn_at, realtime_loop
from bridge.wire import error, event, reply, state_sample
from spider_hil.clock import Clock, MonotonicClock
from spider_hil.conventions import N_INPUTS, N_REF, N_STATES
from spider_link.scheduling import AUTO_RT_PRIORITY, pin_cpus, request_fifo

__all__ = ["ControlLoop", "TimingStats", "Pending", "FAULT_FAILSAFE_TICKS",
           "FAULT_KILL_TICKS"]

#: Consecutive ticks that raise before a flying vehicle goes to FAILSAFE (land): 0.1 s.
FAULT_FAILSAFE_TICKS = 20
#: … and before the motors are cut (KILLED): 1 s with no tick that completes.
FAULT_KILL_TICKS = 200
#: Commands applied per tick, urgent ones (``kill``) first: a flood cannot stretch a tick.
URGENT_PER_TICK = 8
COMMANDS_PER_TICK = 8

_MODE_CODE = {m: i for i, m in enumerate(Mode)}
_MODES = list(Mode)


#: The collector is the process's, shared by every loop of a fleet (docs/fleet.md): the
#: first loop to start takes it over (collect, freeze, disable), the last one to stop
#: gives it back as it found it, so a loop that stops never turns automatic collection
#: back on under the loops still flying.
_GC = {"holders": 0, "frozen": 0, "was_enabled": True}
_GC_LOCK = threading.Lock()


def _gc_hold(freeze: bool) -> None:
    with _GC_LOCK:
        if _GC["holders"] == 0:
            _GC["was_enabled"] = gc.isenabled()
            gc.collect()
            gc.disable()
        if freeze and _GC["frozen"] == 0:
            gc.freeze()
        _GC["holders"] += 1
        _GC["frozen"] += int(freeze)


def _gc_release(freeze: bool) -> None:
    with _GC_LOCK:
        _GC["holders"] -= 1
        _GC["frozen"] -= int(freeze)
        if freeze and _GC["frozen"] == 0:
            gc.unfreeze()
        if _GC["holders"] == 0 and _GC["was_enabled"]:
            gc.enable()


class TimingStats:
    """Loop timing, kept continuously without per-tick allocation.

    Two views: a ring of the last ``window`` ticks (recent percentiles) and all-time
    histograms with 10 µs bins up to ``hist_max_ms`` (percentiles over the whole run).

    Parameters
    ----------
    window : int
        Ring length (ticks).
    hist_max_ms : float
        Top of the histograms (ms); larger values land in the last bin (max kept exactly).
    """

    BIN_NS = 10_000

    def __init__(self, window: int = 8192, hist_max_ms: float = 50.0):
        self.window = int(window)
        # typed arrays: a per-tick item write is a few times cheaper than to an ndarray, and
        # snapshot() reads them as ndarrays without converting
        self._err = array.array("q", bytes(8 * self.window))
        self._cpu = array.array("q", bytes(8 * self.window))
        nb = int(hist_max_ms * 1e6 / self.BIN_NS) + 1
        self._herr = array.array("q", bytes(8 * nb))
        self._hcpu = array.array("q", bytes(8 * nb))
        self._hlat = array.array("q", bytes(8 * nb))
        self._nb = nb
        self.max_lat_ns = 0
        self.ticks = 0
        self.overruns = 0
        self.overruns_computing = 0  # overruns whose own CPU reached a period (cputime.py)
        self.overrun_cpu_ns = 0  # the overruns' wall time from their deadlines, split
        self.overrun_run_queue_ns = 0
        self.overrun_elsewhere_ns = 0
        self.stale = 0
        self.nonfinite = 0
        self.retransmits = 0
        self.max_err_ns = 0
        self.max_cpu_ns = 0
        self.started_wall_ns = time.monotonic_ns()

    def reset(self) -> None:
        """Zero everything."""
        self.__init__(self.window, (self._nb - 1) * self.BIN_NS / 1e6)

    def add(self, period_err_ns: int, compute_ns: int) -> None:
        """Record one tick (no allocation beyond small ints)."""
        i = self.ticks % self.window
        self._err[i] = period_err_ns
        self._cpu[i] = compute_ns
        e = period_err_ns if period_err_ns > 0 else -period_err_ns
        b = e // self.BIN_NS
        self._herr[b if b < self._nb else self._nb - 1] += 1
        b = compute_ns // self.BIN_NS
        self._hcpu[b if b < self._nb else self._nb - 1] += 1
        if e > self.max_err_ns:
            self.max_err_ns = e
        if compute_ns > self.max_cpu_ns:
            self.max_cpu_ns = compute_ns
        self.ticks += 1

    def add_overrun(self, wall_ns: int, cpu_ns: int, run_queue_ns: int,
                    period_ns: int) -> None:
        """Record one overrun: a round that ended ``wall_ns`` after its deadline, of which
        its thread spent ``cpu_ns`` on a CPU and ``run_queue_ns`` waiting on a run queue
        since the round's top (:mod:`bridge.flight.cputime`); all ns."""
        self.overruns += 1
        if cpu_ns >= period_ns:
            self.overruns_computing += 1
        self.overrun_cpu_ns += cpu_ns
        self.overrun_run_queue_ns += run_queue_ns
        self.overrun_elsewhere_ns += max(0, wall_ns - cpu_ns - run_queue_ns)

    def add_latency(self, latency_ns: int) -> None:
        """Record one sensor-to-command latency: from the observation's arrival to the
        command built from it leaving (ns)."""
        b = latency_ns // self.BIN_NS
        self._hlat[b if 0 <= b < self._nb else (0 if b < 0 else self._nb - 1)] += 1
        if latency_ns > self.max_lat_ns:
            self.max_lat_ns = latency_ns

    @staticmethod
    def _hist_pcts(h, qs: tuple[float, ...], bin_ns: int, max_ns: int) -> list[float]:
        """Percentiles ``qs`` (fractions) of histogram ``h`` (counts per ``bin_ns`` bin,
        the last bin holding everything above it), each its bin's upper edge (ms).

        Only the bins up to the one holding ``max_ns`` (the largest value counted) are
        summed: above it they are empty, and a run's values fill a few hundred of the
        5001 bins. One cumulative sum serves every percentile. The loop thread keeps
        counting meanwhile: a value counted during the call may be missed, never
        double-counted."""
        top = min(len(h), max(0, max_ns) // bin_ns + 1)
        c = np.cumsum(np.frombuffer(h, dtype=np.int64, count=top))
        n = int(c[-1])
        if n == 0:
            return [0.0] * len(qs)
        idx = np.searchsorted(c, [q * n for q in qs], side="left")
        return [(int(i) + 1) * bin_ns * 1e-6 for i in idx]

    @staticmethod
    def _window_pct(a: np.ndarray) -> dict:
        """p50, p99 (linear interpolation, as ``np.percentile``) and max of ``a`` (ns,
        int64, shape (n,); ``np.partition`` sorts a copy) in ms: one partition at the ranks
        the two percentiles and the max need, a third of ``np.percentile``'s time on 8192
        ticks (a fleet's status is asked for many times a second)."""
        n = a.size
        if n == 0:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        hs = ((n - 1) * 0.5, (n - 1) * 0.99)
        ranks = {min(int(h) + d, n - 1) for h in hs for d in (0, 1)} | {n - 1}  # n-1: max
        p = np.partition(a, sorted(ranks))
        out = {}
        for key, h in zip(("p50", "p99"), hs, strict=True):
            lo = int(h)
            v_lo, v_hi = float(p[lo]), float(p[min(lo + 1, n - 1)])
            out[key] = round((v_lo + (h - lo) * (v_hi - v_lo)) * 1e-6, 4)
        out["max"] = round(float(p[-1]) * 1e-6, 4)
        return out

    def snapshot(self) -> dict:
        """Statistics now (allocates; call from any thread at a low rate).

        Returns
        -------
        dict
            ``ticks``, ``overruns`` (with ``overruns_computing`` and ``overrun_ms``:
            ``computing``/``run_queue``/``elsewhere``, :mod:`bridge.flight.cputime`),
            ``stale_observations``, ``period_error_ms`` and
            ``compute_ms`` (each ``p50``/``p99``/``max`` over the recent window, plus
            ``p99_all`` from the all-time histogram, upper bin edge, 10 µs bins), and
            ``latency_ms``: sensor to command (an observation's arrival to the command
            built from it leaving), ``p50``/``p99``/``max`` over the whole run
            (histogram, upper bin edge).
        """
        n = min(self.ticks, self.window)
        err = np.abs(np.frombuffer(self._err, dtype=np.int64)[:n])
        cpu = np.frombuffer(self._cpu, dtype=np.int64)[:n]
        pe, pc = self._window_pct(err), self._window_pct(cpu)
        b = self.BIN_NS
        # each maximum read before its histogram: a value counted after it lies above
        # the bins summed, and is left out of that call
        e_max, c_max, l_max = self.max_err_ns, self.max_cpu_ns, self.max_lat_ns
        pe["p99_all"] = round(self._hist_pcts(self._herr, (0.99,), b, e_max)[0], 3)
        pe["max_all"] = round(e_max * 1e-6, 4)
        pc["p99_all"] = round(self._hist_pcts(self._hcpu, (0.99,), b, c_max)[0], 3)
        pc["max_all"] = round(c_max * 1e-6, 4)
        l50, l99 = self._hist_pcts(self._hlat, (0.50, 0.99), b, l_max)
        return {"ticks": self.ticks, "overruns": self.overruns,
                "overruns_computing": self.overruns_computing,
                "overrun_ms": {"computing": round(self.overrun_cpu_ns * 1e-6, 3),
                               "run_queue": round(self.overrun_run_queue_ns * 1e-6, 3),
                               "elsewhere": round(self.overrun_elsewhere_ns * 1e-6, 3)},
                "stale_observations": self.stale, "nonfinite_estimates": self.nonfinite,
                "retransmits": self.retransmits,
                "window_ticks": n, "period_error_ms": pe, "compute_ms": pc,
                "latency_ms": {"p50": round(l50, 3), "p99": round(l99, 3),
                               "max": round(l_max * 1e-6, 4)}}


class Pending:
    """A command on its way to the loop thread, and its reply.

    Attributes
    ----------
    verb : str
        A key of :data:`bridge.flight.commands.VERBS`.
    arg : object
        What its ``validate`` returned (the parsed payload, a built trajectory, a loaded
        gain table), applied by its ``apply``.
    done : threading.Event
    result : dict or None
    """

    __slots__ = ("verb", "arg", "done", "result", "cancelled", "lock")

    def __init__(self, verb: str, arg):
        self.verb = verb
        self.arg = arg
        self.done = threading.Event()
        self.result: dict | None = None
        self.cancelled = False
        self.lock = threading.Lock()


class ControlLoop:
    """The loop thread's body.

    Parameters
    ----------
    backend : Backend
        Opened backend.
    estimator : Estimator
    controller : TrackingController
    supervisor : Supervisor
    period_s : float
        Control period T (s).
    clock : Clock or None
        Wall clock for real-time pacing (default :class:`MonotonicClock`).
    commands : queue.SimpleQueue of Pending
        Commands in arrival order; at most ``COMMANDS_PER_TICK`` are applied per tick.
    urgent : queue.SimpleQueue of Pending or None
        Commands that go ahead of ``commands`` (``kill``).
    telemetry : deque
        Decimated telemetry dicts are appended here.
    telemetry_every : int
        Append telemetry every this many ticks.
    recorder : object or None
        Flight recorder (``begin``/``record``/``end``), see :mod:`bridge.flight.recorder`.
    gc_mode : {"freeze", "disable", "normal"}
    on_gains : callable or None
        Called in the loop thread as ``on_gains(arg)`` (what ``gains``' validate loaded) to
        swap the controller; returns the reply dict.
    """

    def __init__(self, backend, estimator, controller, supervisor: Supervisor, period_s: float,
                 clock: Clock | None = None, commands: queue.SimpleQueue | None = None,
                 urgent: queue.SimpleQueue | None = None, telemetry: deque | None = None,
                 telemetry_every: int = 4, recorder=None,
                 gc_mode: str = "freeze", on_gains: Callable | None = None,
                 wait_timeout_s: float = 0.05, realtime_priority: int | str = 0,
                 cpu: set[int] | None = None, recorder_min_free_bytes: int = 0,
                 recorder_on_failure: str = "continue"):
        self.backend = backend
        self.estimator = estimator
        self.controller = controller
        self.sup = supervisor
        self.period_s = float(period_s)
        self.period_ns = int(round(period_s * 1e9))
        self.clock = clock or MonotonicClock()
        self.commands = commands if commands is not None else queue.SimpleQueue()
        self.urgent = urgent if urgent is not None else queue.SimpleQueue()
        #: queued (not urgent) commands this tick may apply; None: ``COMMANDS_PER_TICK``.
        #: A shared real-time loop grants them round by round across its vehicles
        #: (:meth:`bridge.flight.scheduler.SharedLoop.grant_commands`).
        self.cmd_grant: int | None = None
        self.telemetry = telemetry if telemetry is not None else deque(maxlen=512)
        self.telemetry_every = max(1, int(telemetry_every))
        self.recorder = recorder
        self.recorder_error: str | None = None
        self.recorder_min_free_bytes = int(recorder_min_free_bytes)
        self.recorder_on_failure = recorder_on_failure
        self._rec_failures_seen = 0
        self.gc_mode = gc_mode
        self.on_gains = on_gains
        self.wait_timeout_s = float(wait_timeout_s)
        if realtime_priority == "auto":  # real time only: lockstep waits for its plant
            realtime_priority = 0 if backend.lockstep else \
                AUTO_RT_PRIORITY
        self.realtime_priority = int(realtime_priority)
        #: "off", "SCHED_FIFO <p>", or why it was refused.
        self.priority_status = "off"
        self.cpu = cpu
        #: "any" or the CPU the loop thread is pinned to, or why pinning was refused.
        self.cpu_status = "any"
        self.lockstep = bool(backend.lockstep)
        self.stats = TimingStats()
        self.x = np.zeros(N_STATES)  # estimate (published copy)
        self.x_obs = np.full(N_STATES, np.nan)
        #: the newest raw IMU sample of a sensor link, for the flight file: (specific force
        #: (3,) in m/s², body rates (3,) in rad/s), body FRD, as the backend gave them (no
        #: copy); (None, None) until one came (truth links: always)
        self.imu_newest: tuple = (None, None)
        self.ref = np.zeros(N_REF)
        self.u = np.zeros(N_INPUTS)
        self.u_prev = np.zeros(N_INPUTS)
        self.t_s = 0.0  # loop (reference) time
        self.t_cmd_s = 0.0  # vehicle time of the newest observation
        self.last_obs_wall_ns = 0
        self.last_est_wall_ns = 0
        self.seq = 0
        self.running = False
        self.error: BaseException | None = None
        self._setpoint = None  # (Setpoint, wall_ns, n)
        self._sp_seen = 0
        self._sp_wall_ns = 0
        self._sp_rejects = 0
        self.setpoints_rejected = 0
        self.setpoints_applied = 0
        self.ticks_done = threading.Event()
        #: A real-time loop wakes the callers of the commands it applied after its turn
        #: (:meth:`hand_replies`), not in the middle of its round (bridge/flight/turns.py).
        self.defer_replies = False
        self.answered: list[Pending] = []
        #: ticks that raised (caught: the loop goes on), the current streak, the last reason
        self.faults = 0
        self.fault_streak = 0
        self.last_fault = ""
        self.estimator_faults = 0
        #: the backend's run counter seen last (a vehicle restart increments it)
        self.run_id = int(backend.run_id)
        self.vehicle_restarts = 0
        self._pop_notices = backend.pop_notices
        #: what the vehicle says about itself (MAVLink backends: HEARTBEAT, SYS_STATUS;
        #: None: it says nothing)
        self._vehicle_cut = backend.vehicle_cut
        self._vehicle = backend.vehicle
        self._battery_rx_ns = 0
        #: Σω² of the four rotors at hover (rad²/s²), for the battery's sag under load
        af = getattr(getattr(controller, "schedule", None), "airframe", None)
        self.hover_omega_sq_sum = 4.0 * af.hover_omega_sq if af is not None else 0.0
        #: the vehicle's command watchdog (s): a real-time tick later than this after the
        #: previous one means the vehicle has cut its motors (we stalled)
        self.watchdog_s = float(backend.watchdog_s)
        self._stall_ns = self.watchdog_s * 1e9
        self._tick_start_ns = 0  # real time: when the last tick began (0: none yet)
        self.stalls = 0
        self._est_fault_tick = -10**9

    # -- inputs from other threads ---------------------------------------------------------
    def put_setpoint(self, sp) -> None:
        """Hand over the newest validated setpoint (replaces any not yet applied)."""
        n = (self._setpoint[2] + 1) if self._setpoint is not None else 1
        self._setpoint = (sp, time.monotonic_ns(), n)

    # -- the loop --------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """Run until ``stop`` is set (call in the loop thread)."""
        self.begin_thread()
        self.begin()
        try:
            if self.lockstep:
                self._run_lockstep(stop)
            else:
                with realtime_loop():
                    self._run_realtime(stop)
        except BaseException as exc:  # noqa: BLE001 - reported through status()
            self.error = exc
            raise
        finally:
            self.finish()
            self.finish_thread()

    def begin_thread(self) -> None:
        """What the thread that ticks this loop takes on for it: its CPU, its scheduling
        priority and the collector (a shared loop does this once for all its vehicles)."""
        if self.cpu:
            try:
                self.cpu_status = ",".join(str(c) for c in sorted(pin_cpus(self.cpu)))
            except ValueError as exc:
                self.cpu_status = f"refused: {exc}"
        if self.realtime_priority > 0:
            _ok, self.priority_status = request_fifo(self.realtime_priority)
        if self.gc_mode != "normal":
            _gc_hold(self.gc_mode == "freeze")

    def finish_thread(self) -> None:
        """Give back what :meth:`begin_thread` took."""
        if self.gc_mode != "normal":
            _gc_release(self.gc_mode == "freeze")

    def begin(self) -> None:
        """The vehicle's first tick comes next."""
        self.backend.loop_started()  # the link's quality is measured from now (not the start-up)
        # real time (a loop of its own or a shared one): replies after the turn (turns.py)
        self.defer_replies = not self.lockstep
        self.running = True

    def finish(self) -> None:
        """Whatever ended the vehicle's ticking, its last act is motors off (then the
        flight file's end)."""
        self.running = False
        self.motors_off()
        self.hand_replies()
        if self.recorder is not None:
            try:
                self.recorder.end("loop stopped")
            except Exception:  # noqa: BLE001 - a full disk must not mask the stop
                pass

    def _run_realtime(self, stop: threading.Event) -> None:
        clock = self.clock
        period = self.period_ns
        t0 = clock.now_ns()
        k = 0
        tick_ns = 0  # the last tick's length from its deadline
        with ThreadTimes() as times:  # cputime.py: where a late tick went
            while not stop.is_set():
                deadline = t0 + k * period
                cpu0, queue0 = times.read()
                with loop_turn_at(clock, deadline, period, tick_ns) as now:  # turns.py
                    self.t_s = (deadline - t0) * 1e-9
                    self.tick_polled(now, now - deadline, self.t_s)
                    tick_ns = clock.now_ns() - deadline
                if self.answered:
                    self.hand_replies()
                k += 1
                end = clock.now_ns()
                nxt = t0 + k * period
                if end > nxt:
                    cpu1, queue1 = times.read()
                    self.stats.add_overrun(end - deadline, cpu1 - cpu0, queue1 - queue0,
                                           period)
                    k = (end - t0) // period + 1
                elif k % 20 == 0 and nxt - end > 1_500_000:
                    self._collect(k)

    def tick_polled(self, now_ns: int, period_err_ns: int, t_s: float) -> None:
        """One real-time tick: the backend's newest observation (never blocks), then the
        tick's work; a tick that raises is counted and handled (:meth:`_fault`), never
        passed on — no input may end the loop, nor delay another vehicle's tick. A tick
        that begins later than the vehicle's command watchdog after the previous one finds
        the motors cut (:meth:`_stalled`)."""
        prev = self._tick_start_ns
        if prev and now_ns - prev > self._stall_ns:
            self._stalled(now_ns - prev)
        self._tick_start_ns = now_ns
        try:
            self._tick(self.backend.poll(), now_ns, period_err_ns, t_s)
        except Exception as exc:  # noqa: BLE001 - no input may end the loop
            self._fault(exc)
        else:
            self.fault_streak = 0

    def tick_observed(self, obs, now_ns: int) -> None:
        """One lockstep tick on ``obs`` (None: the plant's state is late; the last command
        is sent again), at the observation's plant time; faults as :meth:`tick_polled`."""
        try:
            t = obs.t_s if obs is not None else self.t_s
            self.t_s = t
            self._tick(obs, now_ns, 0, t)
        except Exception as exc:  # noqa: BLE001 - no input may end the loop
            self._fault(exc)
        else:
            self.fault_streak = 0

    @property
    def idle(self) -> bool:
        """DISARMED or KILLED: a lockstep loop is then paced at the wall clock."""
        return self.sup.mode in (Mode.DISARMED, Mode.KILLED)

    def _run_lockstep(self, stop: threading.Event) -> None:
        wall = self.clock
        period = self.period_ns
        w0 = wall.now_ns()
        k = 0
        paced = False
        while not stop.is_set():
            try:
                obs = self.backend.wait(self.wait_timeout_s)
            except Exception as exc:  # noqa: BLE001 - no input may end the loop
                self._fault(exc)
            else:
                self.tick_observed(obs, wall.now_ns())
            if self.idle:
                # idle: pace at the wall clock (the plant waits for us; no busy stepping)
                if not paced:
                    paced, w0, k = True, wall.now_ns(), 0
                k += 1
                nxt = w0 + k * period
                end = wall.now_ns()
                if end > nxt:
                    w0, k = end, 0
                else:
                    if k % 20 == 0:
                        self._collect(k)
                    wall.sleep_until(nxt)
            else:
                paced = False
                if self.stats.ticks % 20 == 0:
                    self._collect(self.stats.ticks)

    def motors_off(self) -> bool:
        """Send motors off to the backend now (any thread); False if that failed too."""
        try:
            self.u[:] = 0.0
            self.backend.send(self.t_cmd_s, self.u, False)
            return True
        except Exception:  # noqa: BLE001 - best effort: the relay's 50 ms cut is next
            return False

    def _fault(self, exc: Exception) -> None:
        """A tick raised: count it, report the first of a streak, keep the vehicle safe.

        The tick's command is replaced by the last one (motors keep their state for one
        period); a streak of ``FAULT_FAILSAFE_TICKS`` puts a flying vehicle into FAILSAFE
        (land); ``FAULT_KILL_TICKS`` — nothing can fly it — cuts the motors (KILLED).
        """
        self.faults += 1
        self.fault_streak += 1
        self.last_fault = f"{type(exc).__name__}: {exc}"
        sup = self.sup
        try:
            if self.fault_streak == 1:
                sup.on_event(event(self.t_s, sup.mode.value, sup.mode.value,
                                   f"loop fault (tick raised, caught): {self.last_fault}",
                                   fault=True))
            if self.fault_streak == FAULT_FAILSAFE_TICKS:
                sup.fault_failsafe(self.t_s, f"{self.fault_streak} ticks in a row raised: "
                                   f"{self.last_fault}")
            elif self.fault_streak == FAULT_KILL_TICKS:
                sup.fault_kill(f"{self.fault_streak} ticks in a row raised: "
                               f"{self.last_fault}")
        except Exception:  # noqa: BLE001 - the supervisor itself may be what fails
            pass
        try:
            if sup.motors == MotorState.OFF:
                self.motors_off()
            else:
                self.backend.send(self.t_cmd_s, self.u_prev, True)
        except Exception:  # noqa: BLE001
            pass

    def _stalled(self, gap_ns: int) -> None:
        """The loop did not run for longer than the vehicle's command watchdog (SIGSTOP, a
        swap storm, a debugger): the vehicle has cut its motors meanwhile. Treat it as what
        happened (never fly the fallen vehicle back up by itself)."""
        self.stalls += 1
        sup = self.sup
        if sup.motors == MotorState.OFF:
            return
        try:
            sup.vehicle_cut(self.t_s, f"service stalled {gap_ns * 1e-9:.2f} s (longer than "
                                      f"the vehicle's {self.watchdog_s * 1e3:.0f} ms command "
                                      "watchdog): the vehicle has cut its motors")
        except Exception:  # noqa: BLE001 - the next tick's fault handling reports it
            pass

    def _battery_now(self) -> float | None:
        """The battery voltage the vehicle reported last (V), None when unknown."""
        v = self._vehicle
        return None if v is None else v.battery_v

    def _vehicle_says(self, t_s: float) -> None:
        """The vehicle's own report: a cut we did not command, a new battery voltage."""
        sup = self.sup
        if sup.motors != MotorState.OFF:
            cut = self._vehicle_cut()
            if cut:
                sup.vehicle_cut(t_s, f"the vehicle reports its motors cut ({cut})")
        v = self._vehicle
        if v.battery_rx_ns != self._battery_rx_ns:
            self._battery_rx_ns = v.battery_rx_ns
            if v.battery_v is not None:
                load = 0.0
                if sup.motors != MotorState.OFF and self.hover_omega_sq_sum > 0:
                    load = max(0.0, float(self.u_prev.sum()) / self.hover_omega_sq_sum) ** 1.5
                sup.battery(t_s, v.battery_v, load)

    def _vehicle_restarted(self, t_s: float) -> None:
        """The backend saw a new run (battery swap): nothing of the old run is kept."""
        self.vehicle_restarts += 1
        self.estimator.reset(None)
        self.controller.reset()
        self.x_obs[:] = np.nan
        self.imu_newest = (None, None)
        self.last_obs_wall_ns = 0
        self.last_est_wall_ns = 0
        # commands carry the new run's time from its first sample on; until then 0 (the
        # old run's time would be in the new run's future: refused, or stored as the
        # relay's newest command time and every later one taken as stale)
        self.t_cmd_s = 0.0
        self.sup.vehicle_restarted(t_s, f"vehicle restarted (run {self.run_id})")

    def _notices(self) -> None:
        sup = self.sup
        for text in self._pop_notices():
            sup.on_event(event(self.t_s, sup.mode.value, sup.mode.value, text, link=True))

    def _collect(self, k: int) -> None:
        if self.gc_mode == "normal":
            return
        # young generation every call (every 20 ticks), older ones now and then
        gc.collect(2 if k % 12000 == 0 else (1 if k % 2000 == 0 else 0))

    def _tick(self, obs, now_ns: int, period_err_ns: int, t_s: float) -> None:
        sup = self.sup
        rid = self.backend.run_id
        if rid != self.run_id:
            self.run_id = rid
            # the backend's notice says why (it is queued before the run id changes): out
            # now, in this tick, ahead of any command the tick applies (an arm in the new
            # run), not with the next batch of notices
            self._notices()
            self._vehicle_restarted(t_s)
        if self.stats.ticks % 20 == 0:
            self._notices()
        if self._vehicle is not None:
            self._vehicle_says(t_s)
        if obs is not None:
            try:
                x = self.estimator.update(obs, self.u_prev)
            except Exception as exc:  # noqa: BLE001 - a bad sample is a missing sample
                self.estimator_faults += 1
                self.last_fault = f"estimator: {type(exc).__name__}: {exc}"
                if self.stats.ticks - self._est_fault_tick > 200:  # first of a run of them
                    sup.on_event(event(t_s, sup.mode.value, sup.mode.value,
                                       "estimator fault (sample ignored): "
                                       f"{type(exc).__name__}: {exc}", fault=True))
                self._est_fault_tick = self.stats.ticks
                x = self.x
                obs = None
        # (the sum of the estimate's floats is NaN or inf when one of them is: 0.5 µs,
        # against 2 µs for numpy's sum of 12 values)
        if obs is not None and not math.isfinite(sum(x.tolist())):
            # A non-finite estimate is never fed to the controller (its integrators would
            # stay NaN for good): the tick counts as a stale observation, so a persisting
            # fault ends in the link-timeout FAILSAFE.
            self.stats.nonfinite += 1
            obs = None
        if obs is not None:
            self.x[:] = x
            self.last_est_wall_ns = now_ns
            if obs.x is not None:
                self.x_obs[:] = obs.x
            if (frame := obs.sensors) is not None and (imu := frame.imu) is not None:
                self.imu_newest = (imu.acc_mps2, imu.gyro_radps)
            if obs.link_trusted:
                # a distrusted sample moves the estimate (a failsafe landing flies on it)
                # but not the link's age: arming, hold/stop in FAILSAFE and the
                # link-timeout FAILSAFE all see it as a silent link
                self.last_obs_wall_ns = obs.recv_ns
            self.t_cmd_s = obs.t_s
            fresh_obs = True
        else:
            self.stats.stale += 1
            fresh_obs = False
        x = self.x
        wall_s = now_ns * 1e-9
        obs_age_s = (now_ns - self.last_obs_wall_ns) * 1e-9 if self.last_obs_wall_ns else \
            math.inf
        fresh = sup.link_fresh(obs_age_s)
        if not (self.urgent.empty() and self.commands.empty()):
            self._take_commands(t_s, wall_s, fresh)
        sp = self._setpoint
        if sp is not None and sp[2] != self._sp_seen:
            self._sp_seen = sp[2]
            self._sp_wall_ns = sp[1]
            err = sup.setpoint(sp[0], t_s, wall_s, x)
            if err is None:
                self.setpoints_applied += 1
                self._sp_rejects = 0
            else:
                self.setpoints_rejected += 1
                self._sp_rejects += 1
                if self._sp_rejects == 1:  # note the first of a run of rejections
                    sup.on_event(event(t_s, sup.mode.value, sup.mode.value,
                                       f"rejected setpoint: {err['error']}",
                                       rejected="setpoint"))
        sp_age = (now_ns - self._sp_wall_ns) * 1e-9 if self._sp_wall_ns else math.inf
        est_age = (now_ns - self.last_est_wall_ns) * 1e-9 if self.last_est_wall_ns else math.inf
        sup.tick(t_s, wall_s, x, obs_age_s, sp_age, est_age)
        if sup.pop_controller_reset():
            self.controller.reset()
        sup.fill_ref(t_s, self.ref)
        u = self.u
        motors = sup.motors
        ctrl = self.controller
        if motors == MotorState.CONTROL:
            if fresh_obs or not self.lockstep:
                ctrl.freeze_integrator = sup.freeze_integrator
                u[:] = ctrl.step(x, self.ref)
            # lockstep without a new state: plant time did not move, so the same command
            # is re-sent (no second integration of the same sample)
        elif motors == MotorState.IDLE:
            ctrl.freeze_integrator = True
            u[:] = sup.idle_omega_sq
        else:
            ctrl.freeze_integrator = True
            u[:] = 0.0
        self.backend.send(self.t_cmd_s, u, motors != MotorState.OFF)
        if fresh_obs:  # arrivals are stamped on the service's clock (monotonic_ns)
            self.stats.add_latency(self.clock.now_ns() - obs.recv_ns)
        self.u_prev[:] = u
        mode = sup.mode
        rec = self.recorder
        compute_ns = self.clock.now_ns() - now_ns
        if rec is not None:
            try:
                # only flights make flight files: the service begins one at the arming
                # event (FlightService._on_event: the file starts with it), it ends here on
                # DISARMED (a kill while DISARMED is not a flight)
                if rec.active:
                    rec.record(t_s, wall_s, self.t_cmd_s, fresh_obs, self.x_obs, x, self.ref,
                               u, _MODE_CODE[mode], period_err_ns, compute_ns,
                               ctrl.saturated and motors == MotorState.CONTROL,
                               math.nan if (bv := self._battery_now()) is None else bv,
                               *self.imu_newest)
                    if mode == Mode.DISARMED:
                        rec.end("disarmed")
                rec.service()
                if rec.flight_failures != self._rec_failures_seen:
                    self._rec_failures_seen = rec.flight_failures
                    self.recorder_error = rec.error
                    sup.recorder_failed(t_s, rec.error or "?", self.recorder_on_failure)
            except OSError as exc:
                # A full disk or a vanished folder must never stop the vehicle: stop
                # recording, say so in status.
                self.recorder = None
                self.recorder_error = f"{type(exc).__name__}: {exc}"
        self.seq += 1
        if self.seq % self.telemetry_every == 0 and getattr(self.telemetry, "heard", True):
            self.telemetry.append(state_sample(t_s, x, self.ref, u, mode.value, self.seq,
                                               self._battery_now()))
        self.stats.add(period_err_ns, compute_ns)
        if self.stats.ticks == 1:
            self.ticks_done.set()

    def arm_checks(self, fresh: bool, recorder_problem: str | None = None) -> list[str]:
        """Every reason not to arm now, the first first (:meth:`Supervisor.arm_checks`
        orders them), with what only the loop can ask: the backend's verdict on its link
        and, while DISARMED and recording, ``recorder_problem`` — the recorder's verdict on
        its folder, probed by the caller before the command reached the loop
        (:meth:`recorder_problem`: a file-system call, kept out of the tick)."""
        ok, link = self.backend.arm_allowed()
        recorder = recorder_problem \
            if self.recorder is not None and self.sup.mode == Mode.DISARMED else None
        return self.sup.arm_checks(fresh, link=None if ok else link, recorder=recorder)

    def recorder_problem(self) -> str | None:
        """Why the recorder could not record a flight now (folder, permissions, free
        space), or None; probes the folder (any thread but this loop's)."""
        rec = self.recorder
        return None if rec is None else rec.check(self.recorder_min_free_bytes)

    def reset_vehicle(self, x0: np.ndarray) -> dict:
        """``reset`` (loop thread): restart the vehicle's run at ``x0`` (shape (12,)) where
        the backend can (the software plant); only while DISARMED."""
        sup = self.sup
        if sup.mode != Mode.DISARMED:
            return sup.refuse("reset", "the vehicle can only be reset while DISARMED "
                                       f"(mode is {sup.mode.value})")
        try:
            self.backend.reset(x0)
        except Exception as exc:  # noqa: BLE001 - BackendError, OSError
            return error(f"reset failed: {exc}")
        self.estimator.reset(None)
        self.controller.reset()
        return reply(sup.mode.value)

    def _take_commands(self, t_s: float, wall_s: float, fresh: bool) -> None:
        """Apply the urgent commands first, then the others in arrival order (each queue
        bounded per tick: a flood cannot stretch a tick; the others also by
        :attr:`cmd_grant`)."""
        self.sup.at(t_s, wall_s, self.x)
        grant = COMMANDS_PER_TICK if self.cmd_grant is None else self.cmd_grant
        for q, most in ((self.urgent, URGENT_PER_TICK), (self.commands, grant)):
            for _ in range(most):
                try:
                    p = q.get_nowait()
                except queue.Empty:
                    break
                self._apply(p, fresh)

    def _apply(self, p: Pending, fresh: bool) -> None:
        with p.lock:
            if p.cancelled:
                return
            verb = VERBS.get(p.verb)
            try:
                res = verb.apply(self, p.arg, fresh) if verb is not None else \
                    self.sup.refuse(p.verb, f"unknown command {p.verb!r}", "verb")
            except Exception as exc:  # noqa: BLE001 - a bug must not kill the loop
                res = error(f"internal error: {type(exc).__name__}: {exc}")
            p.result = res
            if self.defer_replies:
                self.answered.append(p)
            else:
                p.done.set()

    def hand_replies(self) -> None:
        """Wake the callers of the commands applied in the turn that just ended (a real-time
        loop's replies wait for its turn's end: a caller woken in the middle of a round
        would take the interpreter from it, bridge/flight/turns.py)."""
        answered = self.answered
        for p in answered:
            p.done.set()
        answered.clear()
