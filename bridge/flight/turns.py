"""The real-time loop and the service's other Python work take turns (docs/fleet.md).

One interpreter runs every thread of a service, and a thread that releases the
interpreter's lock (the loop does at every socket call: a poll and a send per vehicle a
tick) finds it taken on its return by whichever other thread was waiting, and waits for
it. A burst of work in other threads (twenty ``status`` queries of a fleet at once, each
a few hundred µs of Python; twenty ``arm`` commands and their events) is then spread over
the loop's round, not its slack: measured on this repository's VM, twenty ``status``
queries at once stretched a twenty-vehicle round by 20–50 ms, and twenty ``arm`` commands
by up to 100 ms, longer than the vehicle's command watchdog (docs/BENCHMARKS.md).

So they take turns. A real-time loop holds :func:`loop_turn` while it computes (a round
of a shared loop, a tick of a loop of its own; never while it sleeps, but for its lead
below), and every other thread that does Python work of some length holds
:func:`side_turn` around that work — only the work, never a wait or a file-system call: a
status and its encoding, a command's (a setpoint's, a pose's) parsing, a trajectory's
sampling, the publisher's encoding of a vehicle's samples, the recorder's encoding of an
event. The side threads first queue among themselves, so at most one piece of side work
runs at a time, and none starts while a loop holds its turn. A piece that began before the
loop took its turn and still runs at the deadline (≈ 0.1 ms of Python for a status, but
its thread is an ordinary one, and another process's real-time thread can take its CPU
for milliseconds) is waited for :data:`SIDE_WAIT_NS` past the deadline at most; then it
ends beside the round, at the round's socket calls — one piece, never a queue of them.
(Until 2026-12-21 the loop waited for it as long as it took: a priority inversion that
started two fleet processes' rounds 2–9 ms late, the main cause of their overruns,
docs/BENCHMARKS.md.) A lockstep loop has no deadline to keep and never takes the turn
(the other threads then only take turns among themselves).

A real-time loop takes its turn :data:`TURN_LEAD_NS` before its deadline and sleeps the
rest holding it (:func:`turn_lead_ns`), so that a piece of side work that begins just before
the deadline has that long to end before the round is due, and none begins after. The lead
shrinks so that it and a round as long as the last one leave the side threads a fifth of
the period (a loop that runs long never starves the threads that parse its commands), and
is waived while more than one real-time loop runs in the process (loops of their own, one per
vehicle: each would hold the one turn through its lead, and theirs add up).

Loops of their own (several real-time loops in one process) take the turn one at a time, so
their ticks never interleave either.

Order: the turn is the outermost lock a thread takes (nothing holding another lock asks
for it), and it is not re-entrant (no side work runs inside a side turn or a loop turn).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from spider_hil.clock import Clock

__all__ = ["MIN_LEAD_NS", "SIDE_WAIT_NS", "TURN_LEAD_NS", "loop_turn", "loop_turn_at",
           "realtime_loop", "side_turn", "turn_lead_ns"]

_LOOP = threading.Lock()  # the loops' turn among themselves (loops of their own)
_SIDE = threading.Lock()  # the side threads' queue
_BUSY = threading.Condition(threading.Lock())  # guards _busy; side threads wait on it
_busy = [0]  # loops holding their turn now: no piece of side work starts meanwhile
_side_on = [False]  # a piece of side work runs
#: How long past its deadline a loop waits for a piece of side work still running (ns):
#: one that ends soon is cheaper to wait for than to share the round with, and one whose
#: thread lost its CPU is not waited for longer (docs/BENCHMARKS.md, 2026-12-21 evening).
SIDE_WAIT_NS = 500_000
_COUNT = threading.Lock()
_running = [0]  # real-time loops running in the process


#: How long before its deadline a real-time loop takes its turn (ns): longer than a piece
#: of side work (a ``status`` and its JSON, ≈ 0.4 ms of Python) takes on a busy host.
TURN_LEAD_NS = 1_000_000


#: A shorter lead is none (ns): the loop sleeps to its lead without a busy-wait, and wakes
#: up to a few hundred µs late; to a deadline it sleeps and then spins.
MIN_LEAD_NS = 300_000


def turn_lead_ns(period_ns: int, last_round_ns: int) -> int:
    """How long before its next deadline a real-time loop takes its turn (ns).

    Parameters
    ----------
    period_ns : int
        The loop's period (ns).
    last_round_ns : int
        How long its last round (or tick) held the turn, from its deadline (ns).

    Returns
    -------
    int
        :data:`TURN_LEAD_NS` (at most a fifth of the period), shortened so that the lead
        and a round as long as the last leave the side threads a fifth of the period; 0
        when that is under :data:`MIN_LEAD_NS`, and while other real-time loops run here.
    """
    if _running[0] != 1:
        return 0
    lead = min(TURN_LEAD_NS, period_ns // 5, period_ns - period_ns // 5 - last_round_ns)
    return lead if lead >= MIN_LEAD_NS else 0


@contextmanager
def realtime_loop() -> Iterator[None]:
    """``with realtime_loop(): …`` around a real-time loop's run: counts the loops that
    take the turn, for :func:`turn_lead_ns`."""
    with _COUNT:
        _running[0] += 1
    try:
        yield
    finally:
        with _COUNT:
            _running[0] -= 1


class _LoopTurn:
    """``with loop_turn(): …``: the loops take it one at a time; while one holds it no
    piece of side work starts (one already running ends beside it)."""

    def __enter__(self) -> _LoopTurn:
        _LOOP.acquire()
        with _BUSY:
            _busy[0] += 1
        return self

    def __exit__(self, *exc: object) -> None:
        with _BUSY:
            _busy[0] -= 1
            if not _busy[0]:
                _BUSY.notify_all()
        _LOOP.release()


_TURN = _LoopTurn()


def loop_turn() -> _LoopTurn:
    """The real-time loop's turn: ``with loop_turn(): …`` around a round's computation."""
    return _TURN


@contextmanager
def loop_turn_at(clock: Clock, deadline_ns: int, period_ns: int,
                 last_round_ns: int) -> Iterator[int]:
    """A real-time loop's turn for the round (or tick) due at ``deadline_ns``:
    ``with loop_turn_at(…) as now: …``.

    Sleeps to the lead (:func:`turn_lead_ns`) without a busy-wait (with one when there is
    no lead), takes the turn, and sleeps to the deadline holding it. A piece of side work
    that began before the lead and still runs at the deadline (its thread preempted, on a
    busy host) is waited for :data:`SIDE_WAIT_NS` at most, then ends beside the round, at
    the round's socket calls; none begins until the round ends.

    Parameters
    ----------
    clock : Clock
    deadline_ns : int
        When the round is due (ns, on ``clock``).
    period_ns, last_round_ns : int
        As :func:`turn_lead_ns` (ns).

    Yields
    ------
    int
        ``clock``'s time when the round starts (ns): the deadline, or up to
        :data:`SIDE_WAIT_NS` after it when a piece of side work ran late.
    """
    lead = turn_lead_ns(period_ns, last_round_ns)
    clock.sleep_until(deadline_ns - lead, spin=not lead)
    with loop_turn():  # the service's other threads work in the slack
        now = clock.sleep_until(deadline_ns)
        if _side_on[0]:
            with _BUSY:
                _BUSY.wait_for(lambda: not _side_on[0],
                               (deadline_ns + SIDE_WAIT_NS - now) * 1e-9)
            now = clock.now_ns()
        yield now


@contextmanager
def side_turn() -> Iterator[None]:
    """A side thread's turn: ``with side_turn(): …`` around a piece of Python work.

    Waits, queued behind the other side threads, until no loop holds its turn."""
    with _SIDE:
        with _BUSY:
            while _busy[0]:
                _BUSY.wait()
            _side_on[0] = True
        try:
            yield
        finally:
            with _BUSY:
                _side_on[0] = False
                if _busy[0]:
                    _BUSY.notify_all()
