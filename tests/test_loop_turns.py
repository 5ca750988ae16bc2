"""The real-time loop and the service's other Python work take turns (bridge/flight/turns.py,
docs/fleet.md "Turns"): a burst of queries and commands from a client never runs inside a
round of the loop.

A real-time plant hosting three vehicles, three services on one shared real-time loop in
this process, a Zenoh server for each on loopback, and client sessions that fire ``status``
queries and commands from several threads at once. Every tick of the loop and every
status and command parse the servers do are timed where they run; no status and no parse
may begin inside a tick, nor inside the loop's turn, which it takes ``TURN_LEAD_NS`` before
each round's deadline. Without the turns they do, many times a burst: the loop releases
the interpreter at every socket call of its round, and a waiting thread then takes it.
And the loop waits ``SIDE_WAIT_NS`` at most for a piece of side work that runs long: it
ends beside the round, and the next one waits for the round to end.
"""

from __future__ import annotations

import bisect
import threading
import time

import pytest
import service_fixtures as sf
from stack import wait_until

import bridge.flight.service as service_mod
import bridge.flight.turns as turns_mod
from bridge.api.client import CommandRejected, Vehicle
from bridge.flight.config import load_config
from bridge.flight.scheduler import SharedLoop
from bridge.flight.service import FlightService
from bridge.flight.turns import TURN_LEAD_NS, loop_turn
from sim_backend.testing import PlantProcess
from spider_hil.clock import MonotonicClock

pytestmark = [pytest.mark.timeout(120), pytest.mark.realtime, pytest.mark.serial]

N = 3


def _timed(fn, spans: list[tuple[int, int]]):
    """``fn`` that appends its (start, end) ``time.monotonic_ns`` to ``spans``."""
    def wrapper(*a, **k):
        t0 = time.monotonic_ns()
        try:
            return fn(*a, **k)
        finally:
            spans.append((t0, time.monotonic_ns()))
    return wrapper


class _TurnAndClock:
    """The shared loop's turn and clock, recorded: when its thread held the turn, and at
    each of its sleeps whether it held it."""

    def __init__(self):
        self.lock, self.clock = loop_turn(), MonotonicClock()
        self.held = False
        self.spans: list[tuple[int, int]] = []  # (taken, given back), ns
        self.sleeps: list[tuple[int, bool]] = []  # (until, holding the turn)

    def __enter__(self):
        self.lock.__enter__()
        self.t, self.held = time.monotonic_ns(), True
        return self

    def __exit__(self, *exc):
        self.held = False
        self.spans.append((self.t, time.monotonic_ns()))
        self.lock.__exit__(*exc)

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def sleep_until(self, deadline_ns: int, spin: bool = True) -> int:
        self.sleeps.append((deadline_ns, self.held))
        return self.clock.sleep_until(deadline_ns, spin)


def _begun_inside(ticks: list[tuple[int, int]], side: list[tuple[int, int]]) -> list:
    """The side spans that begin inside some tick span (both closed intervals, ns)."""
    ticks = sorted(ticks)
    starts = [a for a, _b in ticks]
    bad = []
    for s0, s1 in side:
        i = bisect.bisect_right(starts, s0)  # the last tick starting at or before s0
        if i and ticks[i - 1][1] >= s0:
            bad.append(((s0, s1), ticks[i - 1]))
    return bad


def test_a_burst_of_queries_and_commands_never_runs_inside_a_real_time_round(
        tmp_path, monkeypatch):
    ticks: list[tuple[int, int]] = []
    statuses: list[tuple[int, int]] = []
    parses: list[tuple[int, int]] = []
    monkeypatch.setattr(service_mod, "parse_payload",
                        _timed(service_mod.parse_payload, parses))
    turn = _TurnAndClock()
    monkeypatch.setattr(turns_mod, "loop_turn", lambda: turn)
    with PlantProcess(["--vehicles", str(N), "--quiet"]) as plant:
        shared = SharedLoop(clock=turn)
        svcs = sf.started_on_shared_loop(plant.addresses, "t", shared, tmp_path)
        try:
            for svc in svcs:  # the server calls service.status(); the loop, tick_polled
                svc.status = _timed(svc.status, statuses)
                svc._loop.tick_polled = _timed(svc._loop.tick_polled, ticks)
            with sf.zenoh_edge(svcs[0]) as (_s0, ep0), sf.zenoh_edge(svcs[1]) as (_s1, ep1), \
                    sf.zenoh_edge(svcs[2]) as (_s2, ep2):
                vs = [Vehicle(f"t{i}", connect=[ep], timeout_s=10.0).open()
                      for i, ep in enumerate((ep0, ep1, ep2))]
                try:
                    wait_until(lambda: len(ticks) > 3 * N, timeout_s=10, what="ticks")

                    def burst(v: Vehicle) -> None:
                        for _ in range(15):
                            v.status()
                            try:
                                v.land()  # refused in the loop (not flying): parsed first
                            except CommandRejected:
                                pass

                    threads = [threading.Thread(target=burst, args=(v,))
                               for v in vs for _ in range(3)]
                    for t in threads:
                        t.start()
                    for t in threads:
                        t.join()
                finally:
                    for v in vs:
                        v.close()
        finally:
            for svc in svcs:
                svc.stop()
    # every query and command of the burst reached its service (none was lost to a busy
    # queue), while the loop ticked all along
    assert len(statuses) >= 3 * 3 * 15 and len(parses) >= 3 * 3 * 15
    assert len(ticks) > 100
    for spans, what in ((ticks, "a tick"), (turn.spans, "the loop's turn")):
        bad_status = _begun_inside(spans, statuses)
        bad_parse = _begun_inside(spans, parses)
        assert not bad_status and not bad_parse, (
            f"{len(bad_status)} of {len(statuses)} statuses and {len(bad_parse)} of "
            f"{len(parses)} command parses began inside {what}; first: "
            f"{(bad_status + bad_parse)[:3]}")
    # each round: a sleep to its deadline less the lead without the turn, then to the
    # deadline holding it; the lead is the full one unless the last round ran long
    leads = []
    for (until0, held0), (until1, held1) in zip(turn.sleeps, turn.sleeps[1:], strict=False):
        if held1:
            assert not held0, turn.sleeps[:6]
            leads.append(until1 - until0)
    # every round (a span of the turn) began so; the last may have been cut by the stop
    assert len(leads) >= len(turn.spans) - 1 > 30, (len(leads), len(turn.spans))
    assert all(0 <= d <= TURN_LEAD_NS for d in leads), sorted(set(leads))[:5]
    assert TURN_LEAD_NS in leads


def test_a_fleet_s_commands_queued_at_once_are_applied_a_few_a_round(tmp_path):
    """Six vehicles on one real-time shared loop; one command queued for each at once (in
    a side turn, so no round starts between them), and ten more for the first. At most
    ``COMMANDS_PER_ROUND`` are applied in any round, the five single ones within two
    rounds of the first, and every one of them is answered."""
    from bridge.flight.commands import parse_payload
    from bridge.flight.loop import Pending
    from bridge.flight.scheduler import COMMANDS_PER_ROUND
    from bridge.flight.turns import side_turn

    n = 6
    applied: list[tuple[int, int]] = []  # (round, vehicle)
    with PlantProcess(["--vehicles", str(n), "--quiet"]) as plant:
        shared = SharedLoop()
        svcs = sf.started_on_shared_loop(plant.addresses, "g", shared)
        try:
            for i, svc in enumerate(svcs):
                lp = svc._loop
                apply = lp._apply

                def recorded(p, fresh, i=i, apply=apply):
                    applied.append((shared.rounds, i))
                    return apply(p, fresh)
                lp._apply = recorded
            wait_until(lambda: shared.rounds > 5, timeout_s=10, what="rounds")
            pend = [(i, Pending("hold", parse_payload("hold", None)))
                    for i in [0] * 10 + list(range(n))]
            with side_turn():  # no round runs meanwhile
                for i, p in pend:
                    svcs[i]._loop.commands.put(p)
            for _i, p in pend:
                assert p.done.wait(10), "a command was never answered"
        finally:
            for svc in svcs:
                svc.stop()
    assert all(p.result is not None and not p.result["ok"] for _i, p in pend)  # not flying
    per_round: dict[int, int] = {}
    for r, _i in applied:
        per_round[r] = per_round.get(r, 0) + 1
    assert len(applied) == len(pend) and max(per_round.values()) <= COMMANDS_PER_ROUND, \
        per_round
    first = min(per_round)
    singles = [r for r, i in applied if i != 0] + [min(r for r, i in applied if i == 0)]
    assert max(singles) <= first + 1, applied  # each vehicle's first within two rounds


def test_a_piece_of_side_work_that_runs_long_never_holds_up_the_loop():
    """A side turn held far longer than a period (as a preempted thread holds it): the
    real-time loop's rounds go on meanwhile, and another side thread's piece waits until
    the long one ends. Before 2026-12-21 the loop waited for it as long as it took (a
    priority inversion); now ``SIDE_WAIT_NS`` past each deadline at most."""
    from bridge.flight.turns import side_turn

    with PlantProcess(["--vehicles", "1", "--quiet"]) as plant:
        shared = SharedLoop()
        (h, p), = plant.addresses
        svc = FlightService(load_config(None, {
            "vehicle": "s0", "backend": f"sim+udp://{h}:{p}", "recorder.directory": None,
            "loop.scheduler": "shared"}, env={}), scheduler=shared)
        svc.start(timeout_s=30)
        try:
            wait_until(lambda: shared.rounds > 5, timeout_s=10, what="rounds")
            other: list[int] = []
            with side_turn():
                r0 = shared.rounds
                t = threading.Thread(target=lambda: other.append(_in_side_turn()))
                t.start()
                # the loop rounds on while this thread holds its side turn
                wait_until(lambda: shared.rounds >= r0 + 20, timeout_s=10,
                           what="rounds while a side turn is held")
                assert not other, "a second piece of side work began beside the first"
                released = time.monotonic_ns()
            t.join(10)
            assert other and other[0] >= released
        finally:
            svc.stop()


def _in_side_turn() -> int:
    from bridge.flight.turns import side_turn

    with side_turn():
        return time.monotonic_ns()
