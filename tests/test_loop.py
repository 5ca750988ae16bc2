"""The control loop's own rules, deterministically: absolute deadlines, overrun policy (count,
no catch-up burst), plant-time clock in lockstep, GC kept out, telemetry decimation, timing
statistics. The vehicle is the real nonlinear model stepped in-process (no network here;
the UDP path is covered by test_service_sim.py)."""

from __future__ import annotations

import gc
import queue
import threading
from collections import deque

import numpy as np
import pytest

import bridge.flight.turns as turns
from bridge.backends.base import BackendBase, IdentityEstimator, LinkHealth, Observation
from bridge.flight.config import SafetyConfig
from bridge.flight.loop import ControlLoop, Pending, TimingStats
from bridge.flight.supervisor import Mode, Supervisor
from bridge.flight.turns import TURN_LEAD_NS, realtime_loop, turn_lead_ns
from spider_hil.clock import ManualClock
from spider_hil.controller import TrackingController
from spider_hil.gaintable import load_table
from spider_hil.model import plant_step

PERIOD_NS = 5_000_000


@pytest.fixture(scope="module")
def schedule():
    return load_table("gains/exact-vel.npz")


class ModelBackend(BackendBase):
    """The nonlinear model, stepped in-process; real time (poll) or lockstep (wait)."""

    def __init__(self, clock: ManualClock, lockstep: bool, stop: threading.Event, n_ticks: int,
                 cost_ns=lambda k: 100_000):
        self.uri = "model://"
        self.lockstep = lockstep
        self.period_s = 0.005
        self.clock = clock
        self.stop = stop
        self.n_ticks = n_ticks
        self.cost_ns = cost_ns
        self.x = np.zeros(12)
        self.t_usec = 0
        self.u = np.zeros(4)
        self.armed = False
        self.k = 0
        self.tick_times: list[int] = []
        self.gc_enabled: list[bool] = []
        self.sent_times: list[float] = []

    def _obs(self):
        self.tick_times.append(self.clock.now_ns())
        self.gc_enabled.append(gc.isenabled())
        self.clock.advance_ns(self.cost_ns(self.k))  # the tick's compute time
        self.k += 1
        if self.k >= self.n_ticks:
            self.stop.set()
        return Observation(t_s=self.t_usec * 1e-6, recv_ns=self.clock.now_ns(), x=self.x.copy())

    def poll(self):
        if not self.lockstep:
            self._step()
        return self._obs()

    def wait(self, timeout_s):
        return self._obs()

    def _step(self):
        u = self.u if self.armed else np.zeros(4)
        self.x, _ = plant_step(self.x, u, 0.005)
        self.t_usec += 5000

    def send(self, t_s, u, armed):
        self.sent_times.append(t_s)
        self.u = np.array(u, dtype=float)
        self.armed = armed
        if self.lockstep:
            assert round(t_s * 1e6) == self.t_usec  # commands answer the newest state
            self._step()

    def open(self, timeout_s=5.0):
        pass

    def close(self):
        pass

    def reset(self, x0=None):
        pass

    def make_estimator(self):
        return IdentityEstimator()

    def health(self):
        return LinkHealth(connected=True)


def make_loop(schedule, lockstep, n_ticks, cost_ns=lambda k: 100_000, every=4):
    clock = ManualClock(1_000_000_000)
    stop = threading.Event()
    be = ModelBackend(clock, lockstep, stop, n_ticks, cost_ns)
    events: list = []
    # link timeout in wall time: generous, the manual clock moves only as the loop works
    sup = Supervisor(SafetyConfig(link_timeout_s=1.0), schedule.airframe.omega_sq_max,
                     events.append)
    cmds: queue.SimpleQueue = queue.SimpleQueue()
    loop = ControlLoop(be, be.make_estimator(), TrackingController(schedule), sup, 0.005,
                       clock=clock, commands=cmds, telemetry=deque(maxlen=100_000),
                       telemetry_every=every)
    return loop, be, stop, cmds, events


def test_realtime_absolute_deadlines_and_no_catch_up_burst(schedule):
    slow = {50: 12_100_000}  # one tick takes 12.1 ms (2.4 periods)
    loop, be, stop, _, _ = make_loop(schedule, False, 100, lambda k: slow.get(k, 200_000))
    loop.run(stop)
    t = np.array(be.tick_times) - be.tick_times[0]
    assert loop.stats.overruns == 1
    # every tick starts exactly on a deadline t0 + k·T (no drift)
    assert np.all(t % PERIOD_NS == 0)
    d = np.diff(t) // PERIOD_NS
    # the slow tick (250 ms → 262.1 ms) is followed by the next future deadline (265 ms):
    # two deadlines skipped, then one period again — no burst of catch-up ticks
    assert d[50] == 3 and np.all(np.delete(d, 50) == 1)
    assert loop.stats.ticks == 100
    snap = loop.stats.snapshot()
    assert snap["overruns"] == 1 and snap["ticks"] == 100
    assert snap["compute_ms"]["max"] == pytest.approx(12.1, abs=0.01)


def test_gc_is_kept_out_of_the_loop_and_restored(schedule):
    assert gc.isenabled()
    loop, be, stop, _, _ = make_loop(schedule, False, 50)
    loop.run(stop)
    assert not any(be.gc_enabled)
    assert gc.isenabled()


def test_lockstep_loop_runs_on_plant_time_and_flies(schedule):
    n = int(8.0 / 0.005)
    loop, be, stop, cmds, events = make_loop(schedule, True, n)
    script = {10: ("arm", None), 20: ("takeoff", None)}
    from bridge.flight.commands import parse_payload

    orig = be._obs

    def obs_with_commands():
        k = be.k
        if k in script:
            verb, _ = script[k]
            payload = {"altitude_m": 1.0} if verb == "takeoff" else None
            cmds.put(Pending(verb, parse_payload(verb, payload)))
        return orig()

    be._obs = obs_with_commands
    loop.run(stop)
    # the loop time is the plant time: ticks at 0, 5, 10 ms …, commands stamped with it
    assert be.sent_times[:3] == [0.0, 0.005, 0.01]
    assert loop.t_s == pytest.approx((n - 1) * 0.005)
    assert [e["to"] for e in events] == ["ARMED", "TAKEOFF", "HOLD"]
    assert loop.sup.mode == Mode.HOLD
    # the nonlinear vehicle climbed to 1 m and holds (tolerance 2 cm: transient after the
    # min-jerk takeoff of ~3.8 s, 4 s of hold)
    assert be.x[2] == pytest.approx(-1.0, abs=0.02)
    tel = list(loop.telemetry)
    assert [m["seq"] for m in tel[:3]] == [4, 8, 12]
    assert len(tel) == n // 4
    assert set(tel[-1]) == {"t", "x", "ref", "u", "mode", "seq", "battery_v"}
    assert tel[-1]["mode"] == "HOLD"
    assert tel[-1]["battery_v"] is None  # this backend reports no battery


def test_stale_observations_counted_and_link_loss_failsafe(schedule):
    loop, be, stop, cmds, events = make_loop(schedule, False, 500)
    be.x[2] = 0.0
    orig = be.poll
    from bridge.flight.commands import parse_payload

    def poll():
        if be.k == 5:
            cmds.put(Pending("arm", parse_payload("arm", None)))
        if be.k == 10:
            cmds.put(Pending("takeoff", parse_payload("takeoff", {"altitude_m": 1.0})))
        if be.k >= 200:  # the link goes silent
            be.tick_times.append(be.clock.now_ns())
            be.clock.advance_ns(100_000)
            be.k += 1
            if be.k >= be.n_ticks:
                stop.set()
            return None
        return orig()

    be.poll = poll
    loop.run(stop)
    assert loop.stats.stale == 300
    # 1.0 s link timeout at 5 ms per tick: FAILSAFE after 200 of the 300 silent ticks
    assert loop.sup.mode == Mode.FAILSAFE
    assert events[-1]["to"] == "FAILSAFE"


def test_timing_stats_percentiles():
    st = TimingStats(window=1000)
    for i in range(2000):
        st.add(period_err_ns=(i % 100) * 10_000, compute_ns=50_000)
    snap = st.snapshot()
    assert snap["ticks"] == 2000 and snap["window_ticks"] == 1000
    # errors uniform on 0…0.99 ms: p50 ≈ 0.5 ms, p99 ≈ 0.98 ms, max 0.99 (exact samples)
    assert snap["period_error_ms"]["p50"] == pytest.approx(0.495, abs=0.01)
    assert snap["period_error_ms"]["max"] == pytest.approx(0.99)
    assert snap["period_error_ms"]["p99_all"] == pytest.approx(0.99, abs=0.011)  # 10 µs bins
    assert snap["compute_ms"]["p50"] == pytest.approx(0.05)
    st.add(-3_000_000, 60_000_000)  # late beyond the histogram: kept exactly in max
    snap = st.snapshot()
    assert snap["period_error_ms"]["max_all"] == pytest.approx(3.0)
    assert snap["compute_ms"]["max_all"] == pytest.approx(60.0)


@pytest.mark.parametrize("n", [1, 2, 3, 7, 100, 1000, 1500])
def test_timing_stats_window_percentiles_are_numpy_s(n):
    """The window's p50/p99/max come from one partition, not ``np.percentile``; they are
    its linear-interpolation values for any window fill (1 sample, a few, full and
    wrapped), to the 4 decimals (0.1 µs) a snapshot rounds to, for signed period errors
    (their magnitude) and compute times."""
    rng = np.random.default_rng(n)
    st = TimingStats(window=1000)
    for e, c in zip(rng.integers(-3_000_000, 3_000_000, n), rng.integers(0, 900_000, n),
                    strict=True):
        st.add(period_err_ns=int(e), compute_ns=int(c))
    kept = bytes(st._err), bytes(st._cpu)
    snap = st.snapshot()
    # the loop's ring buffers keep their order (the next tick overwrites the oldest)
    assert (bytes(st._err), bytes(st._cpu)) == kept
    k = min(n, 1000)
    for key, raw in (("period_error_ms", np.abs(np.frombuffer(st._err, np.int64)[:k])),
                     ("compute_ms", np.frombuffer(st._cpu, np.int64)[:k])):
        ms = raw * 1e-6
        p50, p99 = np.percentile(ms, [50, 99])
        assert snap[key]["p50"] == pytest.approx(p50, abs=6e-5)  # 4-decimal rounding
        assert snap[key]["p99"] == pytest.approx(p99, abs=6e-5)
        assert snap[key]["max"] == pytest.approx(ms.max(), abs=6e-5)


@pytest.mark.parametrize("seed", range(6))
def test_timing_stats_histogram_percentiles_read_only_the_bins_in_use(seed):
    """The all-time percentiles (``p99_all``, ``latency_ms``) sum the histogram only up to
    the bin of the largest value counted. They equal the whole histogram's percentile
    (its bin's upper edge), for values spread over a few bins or many, negative latencies
    (bin 0) and values past the histogram's top (its last bin)."""
    rng = np.random.default_rng(seed)
    st = TimingStats(window=1000, hist_max_ms=50.0)
    scale = (30_000, 900_000, 5_000_000, 80_000_000)[seed % 4]
    for _ in range(3000):
        st.add(period_err_ns=int(rng.integers(-scale, scale)),
               compute_ns=int(rng.integers(0, scale)))
        st.add_latency(int(rng.integers(-scale // 10, scale)))
    snap = st.snapshot()

    def whole(h, q):  # the percentile over every bin (the upper edge, ms)
        c = np.cumsum(np.frombuffer(h, dtype=np.int64))
        return (int(np.searchsorted(c, q * c[-1], side="left")) + 1) * st.BIN_NS * 1e-6

    assert snap["period_error_ms"]["p99_all"] == round(whole(st._herr, 0.99), 3)
    assert snap["compute_ms"]["p99_all"] == round(whole(st._hcpu, 0.99), 3)
    assert snap["latency_ms"]["p50"] == round(whole(st._hlat, 0.50), 3)
    assert snap["latency_ms"]["p99"] == round(whole(st._hlat, 0.99), 3)
    assert TimingStats().snapshot()["latency_ms"] == {"p50": 0.0, "p99": 0.0, "max": 0.0}


def test_sensor_to_command_latency_is_measured_from_the_observation_s_arrival(schedule):
    """``latency_ms``: from an observation's arrival (its ``recv_ns``) to the command built
    from it leaving. Observations here arrived 3 ms before the tick polls them (on the
    manual clock nothing else moves time after the poll), so every latency is 3 ms: the
    percentiles are the 10 µs histogram bin's upper edge, the maximum is exact."""
    loop, be, stop, _, _ = make_loop(schedule, False, 200)
    obs_of = be._obs

    def aged():
        o = obs_of()
        return Observation(t_s=o.t_s, recv_ns=o.recv_ns - 3_000_000, x=o.x)

    be._obs = aged
    loop.run(stop)
    lat = loop.stats.snapshot()["latency_ms"]
    assert lat["max"] == pytest.approx(3.0, abs=1e-9)
    assert lat["p50"] == pytest.approx(3.01, abs=1e-9) and lat["p99"] == lat["p50"]


def test_the_collector_is_given_back_by_the_last_loop_of_a_fleet():
    """Every loop of a fleet shares the process's collector: the first to start disables
    (and freezes) it, a loop that stops while another flies leaves it off, the last one
    restores it as it found it."""
    from bridge.flight.loop import _gc_hold, _gc_release

    assert gc.isenabled()
    _gc_hold(True)
    _gc_hold(True)
    assert not gc.isenabled() and gc.get_freeze_count() > 0
    _gc_release(True)
    assert not gc.isenabled() and gc.get_freeze_count() > 0  # one loop still flies
    _gc_release(True)
    assert gc.isenabled() and gc.get_freeze_count() == 0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_estimate_never_reaches_the_controller(schedule, bad):
    # From tick 300 on (the vehicle up and holding), the estimator answers with one
    # non-finite element. Such a tick counts as a stale observation: the controller
    # keeps its last finite estimate, every command stays finite, and the fault, as it
    # persists, ends in the link-timeout FAILSAFE (1 s here: 200 ticks).
    loop, be, stop, cmds, events = make_loop(schedule, False, 700)
    from bridge.flight.commands import parse_payload

    est_update = loop.estimator.update

    def update(obs, u_prev):
        x = est_update(obs, u_prev)
        if be.k == 5:
            cmds.put(Pending("arm", parse_payload("arm", None)))
        if be.k == 10:
            cmds.put(Pending("takeoff", parse_payload("takeoff", {"altitude_m": 1.0})))
        if be.k > 300:
            x = x.copy()
            x[7] = bad
        return x

    seen: list[np.ndarray] = []
    step = loop.controller.step

    def controller_step(x, ref):
        seen.append(np.array(x))
        return step(x, ref)

    loop.estimator.update = update
    loop.controller.step = controller_step
    sent: list[np.ndarray] = []
    send = be.send

    def send_u(t_s, u, armed):
        sent.append(np.array(u))
        send(t_s, u, armed)

    be.send = send_u
    loop.run(stop)
    assert loop.stats.nonfinite == 700 - 300  # ticks 300…699 (be.k counts from 1)
    assert loop.stats.stale == loop.stats.nonfinite
    assert len(seen) > 300 and all(np.isfinite(s).all() for s in seen)
    assert all(np.isfinite(u).all() for u in sent)
    assert np.isfinite(loop.x).all()
    assert loop.sup.mode == Mode.FAILSAFE
    assert events[-1]["to"] == "FAILSAFE"


def test_the_turn_lead_leaves_the_side_threads_a_fifth_of_the_period(monkeypatch):
    """A real-time loop takes its turn ``TURN_LEAD_NS`` (1 ms) before its deadline, less
    when its last round and the lead would leave the service's other threads under a fifth
    of the period, and never while another real-time loop of the process takes turns."""
    monkeypatch.setattr(turns, "_running", [0])  # this process's loops, counted afresh
    period = 5_000_000
    assert TURN_LEAD_NS == 1_000_000
    with realtime_loop():
        assert turn_lead_ns(period, 0) == TURN_LEAD_NS
        assert turn_lead_ns(period, 3_000_000) == TURN_LEAD_NS  # 3 + 1 + 1 = 5 ms
        assert turn_lead_ns(period, 3_600_000) == 400_000
        assert turn_lead_ns(period, 3_800_000) == 0  # 0.2 ms: under MIN_LEAD_NS, none
        assert turn_lead_ns(period, 4_500_000) == 0
        assert turn_lead_ns(2_500_000, 0) == 500_000  # 400 Hz: a fifth of the period
        assert turn_lead_ns(1_000_000, 0) == 0  # 1 kHz: a fifth is under MIN_LEAD_NS
        with realtime_loop():  # two loops of their own in one process
            assert turn_lead_ns(period, 0) == 0
        assert turn_lead_ns(period, 0) == TURN_LEAD_NS
    assert turn_lead_ns(period, 0) == 0  # no real-time loop running
