"""The command pipeline without processes: one handler per verb (bridge.flight.commands.VERBS),
the arm checks gathered in one list, kill ahead of the queued commands, the gains mode
check in the loop thread only."""

from __future__ import annotations

import queue
import types

import numpy as np
import pytest

from bridge.backends.base import BackendBase
from bridge.flight.commands import COMMAND_MODELS, VERBS, CommandError, parse_payload
from bridge.flight.config import SafetyConfig
from bridge.flight.loop import COMMANDS_PER_TICK, ControlLoop, Pending
from bridge.flight.supervisor import Mode, Supervisor
from spider_hil.airframe import ROLLING_SPIDER


class _Backend(BackendBase):
    uri = "test://"
    period_s = 0.005

    def __init__(self, arm_ok=(True, ""), kill_sent=False):
        self._arm_ok = arm_ok
        self._kill_sent = kill_sent

    def arm_allowed(self):
        return self._arm_ok

    def kill_now(self):
        return self._kill_sent


def _loop(backend=None) -> tuple[ControlLoop, list[dict]]:
    events: list[dict] = []
    sup = Supervisor(SafetyConfig(), ROLLING_SPIDER.omega_sq_max, events.append)
    loop = ControlLoop(backend or _Backend(), estimator=None, controller=None, supervisor=sup,
                       period_s=0.005)
    return loop, events


def test_every_command_verb_has_one_handler():
    assert set(VERBS) == (set(COMMAND_MODELS) - {"setpoint"}) | {"shutdown", "reset"}
    assert [v for v, h in VERBS.items() if h.urgent] == ["kill"]


def test_arm_refusal_names_every_reason_the_first_first():
    loop, events = _loop(_Backend(arm_ok=(False, "RTT p95 45.0 ms > 30 ms")))
    x = np.zeros(12)
    x[2], x[3] = -0.5, 0.3  # half a metre up, rolled 0.3 rad
    loop.x[:] = x
    loop.sup.at(0.0, 0.0, loop.x)
    res = VERBS["arm"].apply(loop, parse_payload("arm", None), False)
    assert not res["ok"] and res["field"] is None
    why = res["error"].split("; ")
    assert why == ["link not ready to arm: RTT p95 45.0 ms > 30 ms",
                   "no fresh observation from the vehicle (link down)",
                   "vehicle not on the ground (z=-0.500 m)",
                   "vehicle not level (tilt 0.30 rad)"]
    assert events[-1] == {"t": 0.0, "from": "DISARMED", "to": "DISARMED", "rejected": "arm",
                          "reason": f"rejected arm: {res['error']}"}
    assert loop.sup.mode == Mode.DISARMED
    # outside DISARMED the mode is the reason (the pose is none then)
    loop.x[:] = 0.0  # on the ground, level
    loop.sup.at(0.0, 0.0, loop.x)
    assert loop.sup.arm_checks(True) == []
    loop.backend._arm_ok = (True, "")
    assert VERBS["arm"].apply(loop, None, True)["ok"]
    assert loop.sup.arm_checks(False) == ["only DISARMED accepts arm (mode is ARMED)"]


def test_kill_goes_ahead_of_the_commands_queued_before_it():
    loop, events = _loop(_Backend(kill_sent=True))
    held = [Pending("hold", parse_payload("hold", None)) for _ in range(COMMANDS_PER_TICK + 2)]
    for p in held:
        loop.commands.put(p)
    kill = Pending("kill", parse_payload("kill", None))
    loop.urgent.put(kill)
    loop._take_commands(0.0, 0.0, True)
    assert kill.result == {"ok": True, "mode": "KILLED", "from": "DISARMED",
                           "kill_command_sent": True}
    assert events[0]["to"] == "KILLED"  # before any of the holds was refused
    assert all(p.done.is_set() for p in held[:COMMANDS_PER_TICK])
    assert not any(p.done.is_set() for p in held[COMMANDS_PER_TICK:])  # the next tick's
    assert all(p.result["error"] == "not flying (mode KILLED)" for p in held[:COMMANDS_PER_TICK])


def test_gains_are_checked_against_the_mode_once_in_the_loop_thread():
    calls = []
    svc = types.SimpleNamespace(load_gains=lambda path: calls.append(path) or ("table", path))
    # the caller's thread loads (and checks) the table whatever the mode ...
    arg = VERBS["gains"].validate(svc, parse_payload("gains", {"path": "exact.npz"}))
    assert arg == ("table", "exact.npz") and calls == ["exact.npz"]

    def refuse(path):
        raise CommandError("cannot read x.npz: No such file or directory", "path")

    with pytest.raises(CommandError, match="cannot read"):
        VERBS["gains"].validate(types.SimpleNamespace(load_gains=refuse),
                                parse_payload("gains", {"path": "x.npz"}))
    # ... the loop refuses outside DISARMED, and swaps in DISARMED
    loop, events = _loop()
    swapped = []
    loop.on_gains = lambda a: swapped.append(a) or {"ok": True, "mode": "DISARMED"}
    loop.sup.at(0.0, 0.0, loop.x)
    assert VERBS["gains"].apply(loop, arg, True)["ok"] and swapped == [arg]
    assert VERBS["arm"].apply(loop, None, True)["ok"]
    res = VERBS["gains"].apply(loop, arg, True)
    assert res == {"ok": False, "field": None, "error": "gain tables can only be swapped "
                   "while DISARMED (mode is ARMED)"} and swapped == [arg]
    assert events[-1]["rejected"] == "gains"


def test_an_unknown_queued_verb_is_refused_not_raised():
    loop, events = _loop()
    p = Pending("frobnicate", None)
    loop.commands.put(p)
    loop._take_commands(0.0, 0.0, True)
    assert p.result == {"ok": False, "error": "unknown command 'frobnicate'", "field": "verb"}
    assert isinstance(loop.urgent, queue.SimpleQueue)


def test_a_tick_applies_no_more_queued_commands_than_its_grant():
    """A shared real-time loop grants each vehicle its queued commands round by round
    (``cmd_grant``); the urgent ``kill`` needs no grant."""
    loop, _events = _loop(_Backend(kill_sent=True))
    held = [Pending("hold", parse_payload("hold", None)) for _ in range(3)]
    for p in held:
        loop.commands.put(p)
    loop.cmd_grant = 0
    kill = Pending("kill", parse_payload("kill", None))
    loop.urgent.put(kill)
    loop._take_commands(0.0, 0.0, True)
    assert kill.done.is_set() and not any(p.done.is_set() for p in held)
    loop.cmd_grant = 2
    loop._take_commands(0.0, 0.0, True)
    assert [p.done.is_set() for p in held] == [True, True, False]


def test_a_shared_loop_grants_queued_commands_in_turn_across_its_vehicles():
    """At most ``COMMANDS_PER_ROUND`` a round in all, shared by the vehicles that have
    some, taken in turn from where the last round stopped: one vehicle flooded with
    commands delays another's by a round at most per ``COMMANDS_PER_ROUND`` waiting."""
    from bridge.flight.scheduler import COMMANDS_PER_ROUND, SharedLoop

    assert COMMANDS_PER_ROUND == 4
    shared = SharedLoop()
    loops = [types.SimpleNamespace(commands=queue.SimpleQueue(), cmd_grant=0)
             for _ in range(6)]
    shared._members = [types.SimpleNamespace(loop=lp) for lp in loops]

    def round_() -> list[int]:
        shared.grant_commands()
        grants = [lp.cmd_grant for lp in loops]
        for lp in loops:  # each applies what it was granted
            for _ in range(lp.cmd_grant):
                if not lp.commands.empty():
                    lp.commands.get_nowait()
        return grants

    assert round_() == [0] * 6  # nothing queued: nothing granted
    for _ in range(50):
        loops[0].commands.put("flood")
    for lp in loops[1:]:
        lp.commands.put("one")
    assert round_() == [1, 1, 1, 1, 0, 0]
    assert round_() == [1, 0, 0, 0, 1, 1]  # from vehicle 4 on, around to the flooder
    assert [lp.commands.empty() for lp in loops[1:]] == [True] * 5
    assert round_() == [4, 0, 0, 0, 0, 0]  # alone: the whole round's grant
    loops[3].commands.put("late")
    assert round_() == [2, 0, 0, 2, 0, 0]
    assert round_() == [4, 0, 0, 0, 0, 0]
