"""Where a real-time loop's late round went: its own CPU, a run queue, or elsewhere.

A round that ends after the next deadline is an overrun (``TimingStats.overruns``). On a
small shared machine most of them are not the loop's work: the round would have fitted
had its thread been running. To tell the two apart, the loop thread reads its own
scheduler figures at the top of each round, and again at the end of one that overran
(:class:`ThreadTimes`: its CPU clock, and a ``pread`` of ``/proc/thread-self/schedstat``;
about 2.5 µs a read on this repository's VM), and an overrun is split into
(docs/fleet.md, "Why a round is late"):

- **computing**: the thread's time on a CPU (``CLOCK_THREAD_CPUTIME_ID``: with the
  hypervisor's steal time accounted, as on this VM, a stolen slice is not in it; the
  schedstat file's own CPU figure is not used: it moves only at the scheduler's ticks);
- **run queue**: the thread was runnable, but another thread of this machine had the CPU
  (the schedstat ``run_delay``: a wake-up onto a busy CPU, a preemption; a wait is in it
  once it ended, and the thread reading it is running);
- **elsewhere**: the rest of the round's wall time from its deadline: the thread waited
  for the interpreter's lock, for a turn (turns.py), or its virtual CPU was not running
  (the hypervisor's steal).

An overrun whose own CPU reached a period is *computing-bound*
(``TimingStats.overruns_computing``): no host would have saved it. Where the schedstat
file cannot be read (not Linux), the run-queue wait counts as elsewhere.
"""

from __future__ import annotations

import os
import time


class ThreadTimes:
    """The calling thread's time on a CPU and its run-queue wait, both in ns.

    Open it in the thread it measures (``/proc/thread-self`` names the opener); a context
    manager. Reads never raise: a schedstat file that fails once is given up (the
    run-queue wait then reads 0).
    """

    def __init__(self) -> None:
        self._fd: int | None = None

    def __enter__(self) -> ThreadTimes:
        try:
            self._fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        except OSError:
            self._fd = None
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Release the file (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def read(self) -> tuple[int, int]:
        """``(on_cpu_ns, run_queue_ns)`` of the thread since it started (the second is 0
        when the schedstat file is not there)."""
        on_cpu = time.thread_time_ns()
        fd = self._fd
        if fd is not None:
            try:
                return on_cpu, int(os.pread(fd, 64, 0).split()[1])
            except (OSError, ValueError, IndexError):
                self.close()
        return on_cpu, 0
