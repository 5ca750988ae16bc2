"""``Observation.link_trusted``: a sample the backend distrusts reaches the estimator but
counts as no sample at every freshness judgement — the arming check, hold/stop in FAILSAFE,
and the link-timeout FAILSAFE itself — exactly as a silent link does.

The vehicle is the real nonlinear model stepped in-process (tests/test_loop.py's
``ModelBackend``), on a manual clock: 5 ms per tick, link timeout 1.0 s = 200 ticks. The
real sensor link's distrust (flow dropout, through the plant) is covered by
tests/test_spider_backend.py."""

from __future__ import annotations

import pytest
from test_loop import make_loop

from bridge.flight.commands import parse_payload
from bridge.flight.loop import Pending
from bridge.flight.supervisor import Mode
from spider_hil.gaintable import load_table

_PAYLOAD = {"takeoff": {"altitude_m": 1.0}}


@pytest.fixture(scope="module")
def schedule():
    return load_table("gains/exact-vel.npz")


def _run(schedule, n_ticks, script, trusted):
    """Fly ``n_ticks`` real-time ticks; ``script`` {tick: verb} queues commands,
    ``trusted(tick)`` marks each observation. Returns (loop, backend, events, {tick: reply},
    {tick: mode})."""
    loop, be, stop, cmds, events = make_loop(schedule, False, n_ticks)
    be.x[2] = 0.0
    pending: dict[int, Pending] = {}
    modes: dict[int, Mode] = {}
    orig = be._obs

    def obs():
        k = be.k
        modes[k] = loop.sup.mode
        if k in script:
            verb = script[k]
            p = Pending(verb, parse_payload(verb, _PAYLOAD.get(verb)))
            pending[k] = p
            cmds.put(p)
        o = orig()
        o.link_trusted = trusted(k)
        return o

    be._obs = obs
    loop.run(stop)
    return loop, be, events, {k: p.result for k, p in pending.items()}, modes


def test_arm_refused_while_the_link_is_distrusted(schedule):
    # samples keep coming, distrusted from tick 50 on: 1 s later the link is not fresh
    loop, _, events, replies, _ = _run(schedule, 400, {300: "arm", 390: "arm"},
                                       trusted=lambda k: k < 50 or k >= 350)
    r = replies[300]
    assert not r["ok"] and "no fresh observation" in r["error"], r
    assert loop.stats.stale == 0  # every sample reached the estimator
    assert replies[390]["ok"], replies[390]  # trusted again: arming goes ahead
    assert loop.sup.mode == Mode.ARMED


def test_distrusted_link_in_flight_is_the_link_loss_failsafe(schedule):
    # arm, take off to 1 m, hold; distrusted from tick 1000 (5 s) on
    loop, be, events, replies, modes = _run(
        schedule, 2600, {5: "arm", 10: "takeoff"}, trusted=lambda k: k < 1000)
    assert replies[5]["ok"] and replies[10]["ok"]
    assert modes[1000] == Mode.HOLD
    fs = [i for i, e in enumerate(events) if e["to"] == "FAILSAFE"]
    assert fs, events
    assert "no trusted observation for" in events[fs[0]]["reason"]  # it says why
    # within the link timeout (1 s = 200 ticks) of the last trusted sample, not before it
    first = min(k for k, m in modes.items() if m == Mode.FAILSAFE)
    assert 1195 <= first <= 1205, first
    # the estimate still moved (distrusted samples reach the estimator): the failsafe
    # landing saw the touchdown and disarmed there, not at the backstop
    assert loop.sup.mode == Mode.DISARMED, events[-3:]
    assert events[-1]["reason"] == "landed (FAILSAFE)", events[-1]
    assert be.x[2] == pytest.approx(0.0, abs=0.05)
    assert loop.stats.stale == 0


@pytest.mark.parametrize("verb", ["hold", "stop"])
def test_hold_and_stop_refused_in_failsafe_while_the_link_is_distrusted(schedule, verb):
    # FAILSAFE from ~tick 1200; asked to hold at 1300 (distrusted: refused) and at 1450
    # (trusted again from 1400: accepted)
    loop, _, events, replies, modes = _run(
        schedule, 1500, {5: "arm", 10: "takeoff", 1300: verb, 1450: verb},
        trusted=lambda k: k < 1000 or k >= 1400)
    assert modes[1300] == Mode.FAILSAFE
    r = replies[1300]
    assert not r["ok"] and "link still down" in r["error"], r
    assert replies[1450]["ok"], replies[1450]
    assert loop.sup.mode == Mode.HOLD
