"""The real-time loop and the service's other Python work take turns (docs/fleet.md).

One interpreter runs every thread of a service, and a thread that releases the
interpreter's lock (the loop does at every socket call: a poll and a send per vehicle a
tick) finds it taken on its return by whichever other thread was waiting, and waits for
it. A burst of work in other threads (twenty ``status`` queries of a fleet at once, each
a few hundred µs of Python; twenty ``arm`` commands and their events) is then spread over
the loop's round, not its slack: measured on this repository's VM, twenty ``status``
queries at once stretched a twenty-vehicle round by 20–50 ms, and twenty ``arm`` commands
by up to 100 ms, longer than the vehicle's command watchdog (docs/BENCHMARKS.md).

So they take turns. A real-time loop holds :func:`loop_turn` while it computes (a round of
a shared loop, a tick of a loop of its own; never while it sleeps), and every other thread
that does Python work of some length holds :func:`side_turn` around that work — only the
work, never a wait or a file-system call: a status and its encoding, a command's (a
setpoint's, a pose's) parsing, a trajectory's sampling, the publisher's encoding of a
vehicle's samples, the recorder's encoding of an event. The side threads first queue among
themselves, so at most one of them ever waits beside the loop: a round that comes due while
one holds its turn waits for that one piece of work (≈ 0.4 ms for a status), never for a
queue of them. A lockstep loop has no deadline to keep and never takes
the turn (the other threads then only take turns among themselves).

Order: the turn is the outermost lock a thread takes (nothing holding another lock asks
for it), and it is not re-entrant (no side work runs inside a side turn or a loop turn).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["loop_turn", "side_turn"]

_LOOP = threading.Lock()  # the loop's turn, and the one side thread waiting beside it
_SIDE = threading.Lock()  # the side threads' queue


def loop_turn() -> threading.Lock:
    """The real-time loop's turn: ``with loop_turn(): …`` around a round's computation."""
    return _LOOP


@contextmanager
def side_turn() -> Iterator[None]:
    """A side thread's turn: ``with side_turn(): …`` around a piece of Python work."""
    with _SIDE, _LOOP:
        yield
