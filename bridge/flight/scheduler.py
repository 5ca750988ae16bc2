"""One loop thread for several vehicles: ``loop.scheduler = "shared"`` (docs/fleet.md).

A fleet whose vehicles each have their own loop thread (``loop.scheduler = "own"``, the
default) hands the interpreter's lock from thread to thread in the middle of ticks: from
ten vehicles on, on a 2-vCPU machine, a tick waits for the lock longer than it works
(docs/BENCHMARKS.md, "A fleet"). :class:`SharedLoop` ticks every vehicle that joins it in
one thread, one after the other in the order they joined, so no tick waits for another
thread's:

- **Real time:** one deadline ``t0 + k·T`` for the round; at it each vehicle polls its
  backend (never blocks) and ticks. A vehicle's deadline error is the time its tick started
  after the round's deadline, so it includes the vehicles ahead of it — and so does its
  sensor-to-command latency. A round that ends past the next deadline is an overrun of
  every vehicle in it (each of them misses a tick).
- **Lockstep:** a vehicle ticks as soon as its plant's next state is in (one ``poll`` of
  every vehicle's socket a pass tells which have data, and those are polled, never waited
  for, so a silent plant delays no other vehicle); with no state for
  ``loop.lockstep_retransmit_s`` it ticks on the last one (the last command is sent again:
  the lockstep re-send); DISARMED or KILLED it is paced at the wall clock as a loop of its
  own is.

Each vehicle stays its own failure domain for what a thread can contain: a tick that raises
is caught and handled for that vehicle alone (:meth:`ControlLoop.tick_polled`), a recorder
that fails is that vehicle's recorder. What it cannot contain is shared fate, as for every
vehicle of one process: a tick that blocks (no backend call blocks in a shared loop), and
this thread itself failing — then every vehicle of the loop gets its motors-off and the
"loop crashed" event, and each vehicle's watchdog (plant, relay) still applies.

Every vehicle of a shared loop has the same control period and the same kind of link
(real time or lockstep); the thread takes the CPU, priority and collector policy of the
first vehicle that joins (a fleet file gives shared vehicles one ``[loop]``:
:class:`bridge.flight.config.FleetConfig`).
"""

from __future__ import annotations

import math
import select
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from bridge.flight.cputime import ThreadTimes
from bridge.flight.loop import ControlLoop
from bridge.flight.turns import loop_turn_at, realtime_loop
from spider_hil.clock import Clock, MonotonicClock

__all__ = ["SharedLoop"]

#: After this long with no vehicle ticked, a lockstep round sleeps (s) before it polls
#: again: every plant is silent or every vehicle idle, and busy-polling would take the CPU
#: from the plants.
_SPIN_S = 0.001
_NAP_S = 0.0002
_NEVER_NS = 1 << 62  # lockstep: a link that never re-sends is never late


@dataclass(eq=False)
class _Member:
    loop: ControlLoop
    stop: threading.Event
    on_exit: Callable[[BaseException | None], None]
    finished: threading.Event = field(default_factory=threading.Event)
    t0_ns: int = 0  # real time: the member's loop time 0 (its first round's deadline)
    last_tick_ns: int = 0  # lockstep: wall time of its last tick
    next_idle_ns: int = 0  # lockstep, idle: when it ticks next
    fd: int | None = None  # lockstep: readable when its backend may have a new state
    first: bool = True  # lockstep: not polled yet (its backend may hold a state read at open)
    late_ns: int = 0  # lockstep: no state for this long, tick on the last (the re-send)


#: Real time: queued commands (all but the urgent ``kill``) applied per round across the
#: loop's vehicles. Applying one costs the round 0.15–0.5 ms (an ``arm``'s checks, the
#: events); twenty at once, a client's command to a whole fleet, stretched a round past
#: its period (docs/fleet.md, "Commands to a whole fleet").
COMMANDS_PER_ROUND = 4


class SharedLoop:
    """A loop thread that ticks several :class:`ControlLoop` s in turn.

    Parameters
    ----------
    clock : Clock or None
        Wall clock for pacing (default :class:`MonotonicClock`).
    name : str
        The thread's name.

    Notes
    -----
    The thread starts with the first vehicle that joins and ends when the last one has
    left; a vehicle that joins later starts it again.
    """

    def __init__(self, clock: Clock | None = None, name: str = "loop-shared"):
        self.clock = clock or MonotonicClock()
        self.name = name
        self._lock = threading.Lock()
        self._joining: list[_Member] = []
        self._members: list[_Member] = []
        self._thread: threading.Thread | None = None
        self._period_ns: int | None = None
        self._lockstep: bool | None = None
        #: rounds run (real time) or polling passes (lockstep), for status and tests
        self.rounds = 0
        self._granted: list[ControlLoop] = []  # real time: the loops granted commands
        self._grant_from = 0  # real time: the member index the next grant starts from
        self._changed = False  # the members changed (lockstep: watch their descriptors)
        self.error: BaseException | None = None
        #: the thread's (cpu_status, priority_status), as its first vehicle's loop got them
        self._thread_status = ("any", "off")

    @property
    def thread(self) -> threading.Thread | None:
        """The thread that ticks the vehicles (None before the first one joins)."""
        return self._thread

    def add(self, loop: ControlLoop, stop: threading.Event,
            on_exit: Callable[[BaseException | None], None]) -> threading.Event:
        """Tick ``loop`` from the next round on, until ``stop`` is set.

        Parameters
        ----------
        loop : ControlLoop
            Built, not running.
        stop : threading.Event
            Set it to take the vehicle out: its last act is motors off
            (:meth:`ControlLoop.finish`).
        on_exit : callable
            Called in the loop thread once the vehicle is out, with the exception that
            ended the thread (None: ``stop`` was set).

        Returns
        -------
        threading.Event
            Set when the vehicle is out.

        Raises
        ------
        ValueError
            Its control period or its kind of link is not the other vehicles'.
        """
        m = _Member(loop, stop, on_exit)
        with self._lock:
            if self._period_ns is not None and (loop.period_ns != self._period_ns
                                                or loop.lockstep != self._lockstep):
                raise ValueError(
                    f"a shared loop ticks one period and one kind of link: this vehicle "
                    f"has {loop.period_s * 1e3:g} ms {'lockstep' if loop.lockstep else 'real time'}"
                    f", the loop {self._period_ns * 1e-6:g} ms "
                    f"{'lockstep' if self._lockstep else 'real time'}")
            self._period_ns, self._lockstep = loop.period_ns, loop.lockstep
            self._joining.append(m)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, args=(m.loop,),
                                                name=self.name, daemon=True)
                self._thread.start()
        return m.finished

    # -- the thread ------------------------------------------------------------------------
    def _take_joiners(self, now_ns: int) -> bool:
        """Move the vehicles that joined into the round; False when none is left (the
        thread then ends, under the lock, so a vehicle joining now starts a new one).

        A vehicle stopped before its first tick leaves unticked; one whose ``begin``
        raises leaves with that exception (motors off): neither touches the others."""
        with self._lock:
            joining, self._joining = self._joining, []
        for m in joining:
            exc = None
            if not m.stop.is_set():
                try:
                    m.loop.begin()
                except Exception as e:  # noqa: BLE001 - that vehicle's, not the loop's
                    exc = e
                else:
                    m.loop.cpu_status, m.loop.priority_status = self._thread_status
                    m.t0_ns = m.last_tick_ns = m.next_idle_ns = now_ns
                    if not m.loop.lockstep:  # real time: commands by grant, round by round
                        m.loop.cmd_grant = 0
                    resend_s = m.loop.backend.retransmit_s  # inf: a link that never re-sends
                    m.late_ns = int(resend_s * 1e9) if math.isfinite(resend_s) else _NEVER_NS
                    try:
                        m.fd = m.loop.backend.readable_fd() if m.loop.lockstep else None
                    except Exception:  # noqa: BLE001 - then it is polled at every pass
                        m.fd = None
                    self._members.append(m)
                    self._changed = True
                    continue
            if exc is not None:
                m.loop.error = exc
            try:
                self._leave(m, exc)
            except Exception:  # noqa: BLE001, S110 - the other joiners still join
                pass
        with self._lock:
            if not self._members and not self._joining:
                self._thread = None
                self._period_ns = self._lockstep = None
                return False
            return True

    def _leave(self, m: _Member, exc: BaseException | None) -> None:
        try:
            m.loop.finish()
        finally:
            try:
                m.on_exit(exc)
            finally:
                m.finished.set()

    def _drop_stopped(self) -> None:
        members = self._members
        if any(m.stop.is_set() for m in members):
            for m in [m for m in members if m.stop.is_set()]:
                members.remove(m)
                self._changed = True
                self._leave(m, None)

    def _run(self, first: ControlLoop) -> None:
        first.begin_thread()
        # what the thread got (CPU, scheduling) is every member's: each reports it
        self._thread_status = (first.cpu_status, first.priority_status)
        try:
            if first.lockstep:
                self._run_lockstep(first)
            else:
                with realtime_loop():
                    self._run_realtime(first)
        except BaseException as exc:  # noqa: BLE001 - every vehicle of the loop is told
            self.error = exc
            with self._lock:
                gone = list(dict.fromkeys(self._members + self._joining))
                self._members, self._joining = [], []
                self._thread = None
                self._period_ns = self._lockstep = None
            for m in gone:
                m.loop.error = exc
                try:
                    self._leave(m, exc)
                except BaseException:  # noqa: BLE001, S110 - the others still get theirs
                    pass
        finally:
            first.finish_thread()

    def _run_realtime(self, first: ControlLoop) -> None:
        clock = self.clock
        now = clock.now_ns()
        if not self._take_joiners(now):
            return
        period = first.period_ns
        t0 = now
        k = 0
        round_ns = 0  # the last round's length from its deadline
        members = self._members
        with ThreadTimes() as times:  # cputime.py: where a late round went
            while True:
                self._drop_stopped()
                deadline = t0 + k * period
                if not self._take_joiners(deadline):
                    return
                cpu0, queue0 = times.read()
                with loop_turn_at(clock, deadline, period, round_ns):  # turns.py
                    self.grant_commands()
                    for m in members:
                        lp = m.loop
                        start = clock.now_ns()
                        lp.t_s = (deadline - m.t0_ns) * 1e-9
                        lp.tick_polled(start, start - deadline, lp.t_s)
                    round_ns = clock.now_ns() - deadline
                for m in members:  # the commands' callers wake after the round, not in it
                    if m.loop.answered:
                        m.loop.hand_replies()
                k += 1
                self.rounds += 1
                end = clock.now_ns()
                nxt = t0 + k * period
                if end > nxt:
                    cpu1, queue1 = times.read()
                    for m in members:  # the round was each vehicle's tick
                        m.loop.stats.add_overrun(end - deadline, cpu1 - cpu0,
                                                 queue1 - queue0, period)
                    k = (end - t0) // period + 1
                elif k % 20 == 0 and nxt - end > 1_500_000:
                    first._collect(k)

    def grant_commands(self) -> None:
        """Real time, at a round's start: which vehicles may apply queued commands in it.

        At most :data:`COMMANDS_PER_ROUND` in all. The vehicles whose queues hold some
        share them, taken in turn from where the last grant stopped, so a client that
        floods one vehicle delays another's command by at most a round per
        ``COMMANDS_PER_ROUND`` vehicles waiting. Urgent commands (``kill``) take no grant.
        """
        for lp in self._granted:
            lp.cmd_grant = 0
        members = self._members
        n = len(members)
        start = self._grant_from % n if n else 0
        want = [i for i in range(start, n) if not members[i].loop.commands.empty()]
        if len(want) < COMMANDS_PER_ROUND:
            want += [i for i in range(start) if not members[i].loop.commands.empty()]
        if not want:
            self._granted = []
            return
        chosen = want[:COMMANDS_PER_ROUND]
        each = COMMANDS_PER_ROUND // len(chosen)
        self._granted = [members[i].loop for i in chosen]
        for lp in self._granted:
            lp.cmd_grant = each
        self._grant_from = chosen[-1] + 1

    def _run_lockstep(self, first: ControlLoop) -> None:
        clock = self.clock
        now = clock.now_ns()
        if not self._take_joiners(now):
            return
        period = first.period_ns
        members = self._members
        spin_ns = int(_SPIN_S * 1e9)
        last_any = now
        ticks = 0
        poller, watched = select.poll(), False
        while True:
            self._drop_stopped()
            now = clock.now_ns()
            if not self._take_joiners(now):
                return
            if self._changed:  # one poll() tells which of the vehicles' sockets have data
                self._changed = False
                poller, watched = select.poll(), False
                for m in members:
                    if m.fd is not None:
                        poller.register(m.fd, select.POLLIN)
                        watched = True
            ready = {fd for fd, _ev in poller.poll(0)} if watched else ()
            ticked = False
            parked = False  # a state waits in the socket of an idle vehicle not yet due
            for m in members:
                lp = m.loop
                idle = lp.idle
                if idle and now < m.next_idle_ns:
                    if m.fd in ready:
                        parked = True
                    continue
                if m.fd is not None and m.fd not in ready and not m.first \
                        and now - m.last_tick_ns < m.late_ns:
                    continue  # nothing has come for it, and it is not late yet
                m.first = False
                try:
                    obs = lp.backend.poll()
                except Exception as exc:  # noqa: BLE001 - no input may end the loop
                    lp._fault(exc)  # counted as a tick: once a period when idle, as its own
                    m.last_tick_ns = now
                    if idle:
                        m.next_idle_ns = now + period
                    continue
                if obs is None and now - m.last_tick_ns < m.late_ns:
                    continue  # its plant has not answered yet: the next vehicle
                lp.tick_observed(obs, now)
                now = clock.now_ns()
                m.last_tick_ns = now
                if lp.idle:  # paced at the wall clock, as a loop of its own (no catch-up)
                    nxt = m.next_idle_ns + period
                    m.next_idle_ns = nxt if nxt > now else now
                else:
                    m.next_idle_ns = now
                ticked = True
                ticks += 1
                if ticks % 20 == 0:
                    first._collect(ticks)
            self.rounds += 1
            if ticked:
                last_any = now
            elif now - last_any > spin_ns:
                if watched and not parked:  # until a state comes (or 1 ms at the most)
                    poller.poll(_NAP_S * 1e3)
                else:  # (a parked state keeps its socket readable: poll would not nap)
                    clock.sleep_until(now + int(_NAP_S * 1e9))
