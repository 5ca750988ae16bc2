"""A swappable clock: real time and lockstep share one loop, tests never sleep.

The service's loop asks a :class:`Clock` for the time and waits on it for deadlines. A
:class:`MonotonicClock` is the wall clock (``time.monotonic_ns`` with sleep-then-spin);
a :class:`ManualClock` only moves when told (lockstep, tests).
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "MonotonicClock", "ManualClock"]


@runtime_checkable
class Clock(Protocol):
    """What the control loop needs of time."""

    def now_ns(self) -> int:
        """Current time (ns) on this clock's monotonic time base."""
        ...

    def sleep_until(self, deadline_ns: int, spin: bool = True) -> int:
        """Block until ``deadline_ns`` (or return at once if past); return :meth:`now_ns`.
        ``spin=False``: a real clock may wake a little late (no busy-wait to absorb the
        operating system's wake-up latency), for a wait whose end needs no precision."""
        ...


class MonotonicClock:
    """The wall clock: ``time.monotonic_ns``, sleeping then spinning the last fraction.

    Parameters
    ----------
    spin_ns : int
        How long before a deadline to stop sleeping and spin (ns); absorbs the OS's
        wake-up latency.
    """

    def __init__(self, spin_ns: int = 300_000):
        self.spin_ns = int(spin_ns)

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int, spin: bool = True) -> int:
        now = time.monotonic_ns()
        remaining = deadline_ns - now - (self.spin_ns if spin else 0)
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        now = time.monotonic_ns()
        while spin and now < deadline_ns:
            now = time.monotonic_ns()
        return now


class ManualClock:
    """A clock that moves only when set or advanced (lockstep plants, tests).

    ``sleep_until`` jumps straight to the deadline, so a loop driven by it runs as fast as
    its work allows and is deterministic.

    Parameters
    ----------
    start_ns : int
        Initial time (ns).
    """

    def __init__(self, start_ns: int = 0):
        self._t = int(start_ns)

    def now_ns(self) -> int:
        return self._t

    def set_ns(self, t_ns: int) -> None:
        """Jump to ``t_ns`` (never backwards)."""
        if t_ns < self._t:
            raise ValueError(f"clock cannot go backwards: {t_ns} < {self._t}")
        self._t = int(t_ns)

    def advance_ns(self, dt_ns: int) -> int:
        """Move forward by ``dt_ns`` and return the new time."""
        if dt_ns < 0:
            raise ValueError("dt_ns must be >= 0")
        self._t += int(dt_ns)
        return self._t

    def sleep_until(self, deadline_ns: int, spin: bool = True) -> int:
        if deadline_ns > self._t:
            self._t = int(deadline_ns)
        return self._t
