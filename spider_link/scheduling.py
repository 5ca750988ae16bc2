"""CPU placement of the time-critical threads (plant process, service loop thread).

On a virtual machine a UDP round trip between two threads on *different* vCPUs costs a
virtual inter-processor interrupt and a halt/wake-up of the idle vCPU each way — hundreds of
microseconds on a shared host — unless both busy-poll — while on *one* CPU it is a plain
context switch. So a lockstep run either leaves both unpinned and busy-polling (the
default: fastest with two free cores) or pins the plant and the service's loop thread to
the same CPU (``spider-hil plant --cpu auto``, ``loop.cpu = "auto"``: steadier on a small
or loaded machine); measured in ``docs/BENCHMARKS.md``.
"""

from __future__ import annotations

import os

__all__ = ["parse_cpus", "pin_cpus", "placement", "raise_normal_threads",
           "raise_side_threads", "realtime_priorities", "request_fifo", "single_cpu",
           "why_fifo_refused"]


def single_cpu() -> bool:
    """Whether this process may run on one CPU only (a cpuset, ``taskset``, a pinned
    parent). Busy-polling for a lockstep peer then only takes the CPU the peer needs to
    answer, so the lockstep defaults turn it off (the plant's ``--lockstep-spin-us``, the
    ``sim+udp`` backend's ``spin_us``), as they do when the process is pinned on purpose."""
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else {0, 1}
    return len(allowed) <= 1


def placement(spec: str | int, lockstep: bool) -> set[int] | None:
    """The CPUs a plant or a service loop should be pinned to, or None for "not pinned".

    Parameters
    ----------
    spec : str or int
        ``"off"``; ``"auto"`` — in lockstep the lowest CPU this process may use (so a plant
        and a service started alike land on the same CPU), in real time not pinned; or a
        CPU list as :func:`parse_cpus` reads it.
    lockstep : bool
        Whether the run is lockstep.

    Raises
    ------
    ValueError
        As :func:`parse_cpus`.
    """
    if isinstance(spec, str) and spec.strip().lower() in ("off", "auto"):
        if spec.strip().lower() == "off" or not lockstep:
            return None
        allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else {0}
        return {min(allowed)}
    return parse_cpus(spec)


def parse_cpus(spec: str | int | list[int]) -> set[int]:
    """CPU numbers from ``"0"``, ``"0,2"``, ``"0-3"``, an int or a list of ints.

    Raises
    ------
    ValueError
        Malformed, empty, negative, or not a CPU this process may run on.
    """
    if isinstance(spec, int):
        cpus = {spec}
    elif isinstance(spec, list | tuple | set):
        cpus = {int(c) for c in spec}
    else:
        cpus = set()
        for part in str(spec).split(","):
            part = part.strip()
            if not part:
                raise ValueError(f"empty entry in CPU list {spec!r}")
            lo, _, hi = part.partition("-")
            try:
                a, b = int(lo), int(hi) if hi else int(lo)
            except ValueError:
                raise ValueError(f"CPU list {spec!r}: {part!r} is not a number or a "
                                 "range like 0-3") from None
            if a > b:
                raise ValueError(f"CPU list {spec!r}: range {part!r} runs backwards")
            cpus.update(range(a, b + 1))
    if not cpus or min(cpus) < 0:
        raise ValueError(f"CPU list {spec!r} must name CPUs >= 0")
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else cpus
    bad = sorted(cpus - allowed)
    if bad:
        raise ValueError(f"CPU(s) {bad} not available to this process (allowed: "
                         f"{','.join(str(c) for c in sorted(allowed))})")
    return cpus


def pin_cpus(spec: str | int | list[int]) -> set[int]:
    """Pin the *calling thread* (Linux ``sched_setaffinity(0, …)``) to the CPUs of ``spec``.

    Threads started afterwards inherit the mask; threads already running keep theirs.

    Returns
    -------
    set of int
        The CPUs now in the mask.

    Raises
    ------
    ValueError
        As :func:`parse_cpus`, or the OS refused.
    """
    cpus = parse_cpus(spec)
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError("CPU pinning is not supported on this OS")
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        raise ValueError(f"sched_setaffinity({sorted(cpus)}): {exc.strerror or exc}") from None
    return set(os.sched_getaffinity(0))


def _rt_runtime_us() -> tuple[str, int] | None:
    """This process's cgroup-v1 ``cpu.rt_runtime_us`` (path, value), or None (v2/none)."""
    try:
        lines = open("/proc/self/cgroup").read().splitlines()
    except OSError:
        return None
    for line in lines:
        _, controllers, path = line.split(":", 2)
        if "cpu" in controllers.split(","):
            for base in ("/sys/fs/cgroup/cpu,cpuacct", "/sys/fs/cgroup/cpu"):
                for p in (f"{base}{path}/cpu.rt_runtime_us", f"{base}/cpu.rt_runtime_us"):
                    try:
                        return p, int(open(p).read().strip())
                    except (OSError, ValueError):
                        continue
    return None


def why_fifo_refused(exc: BaseException) -> str:
    """A sentence on why ``SCHED_FIFO`` was refused and what gives it.

    Reads the two usual causes: a cgroup-v1 real-time budget of 0 (a container on a
    cgroup-v1 host: ``cpu.rt_runtime_us``) and, for a process without CAP_SYS_NICE, an
    ``RLIMIT_RTPRIO`` of 0.
    """
    parts = [f"{type(exc).__name__}: {exc}"]
    rt = _rt_runtime_us()
    if rt is not None and rt[1] == 0:
        parts.append(f"{rt[0]} is 0 (cgroup v1 gives this cgroup no real-time budget: "
                     "docker/compose.rt-cgroupv1.yaml, docs/lab-guide.md)")
    try:
        import resource

        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        if soft == 0 and os.geteuid() != 0:
            parts.append("RLIMIT_RTPRIO is 0 for this non-root user (compose: ulimits "
                         "rtprio; or CAP_SYS_NICE)")
    except (ImportError, AttributeError, OSError, ValueError):
        pass
    return "; ".join(parts)


#: The SCHED_FIFO priority "auto" asks for (the real-time plant's ``--rt-priority auto``,
#: the service's ``loop.realtime_priority = "auto"``): above normal work, below the
#: kernel's own threads (50).
AUTO_RT_PRIORITY = 10


def request_fifo(priority: int) -> tuple[bool, str]:
    """Ask for ``SCHED_FIFO`` at ``priority`` for the calling thread; say what it got.

    The policy is read back from the kernel (``sched_getscheduler``), so the answer is
    what the thread really runs with, not what was asked for.

    Parameters
    ----------
    priority : int
        1…99.

    Returns
    -------
    granted : bool
    status : str
        ``"SCHED_FIFO 50"`` when granted, else ``"normal (SCHED_FIFO 50 refused: …why…)"``.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, ValueError) as exc:
        return False, f"normal (SCHED_FIFO {priority} refused: {why_fifo_refused(exc)})"
    policy = os.sched_getscheduler(0)
    got = os.sched_getparam(0).sched_priority
    if policy != os.SCHED_FIFO:
        return False, f"normal (asked SCHED_FIFO {priority}, kernel reports policy {policy})"
    return True, f"SCHED_FIFO {got}"


def _threads() -> list[int] | None:
    """This process's thread ids, in order, or None where ``/proc`` does not list them."""
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return None


def raise_normal_threads(priority: int) -> tuple[int, str]:
    """Put every thread of this process that runs at normal scheduling (``SCHED_OTHER``) on
    ``SCHED_FIFO`` at ``priority``; threads already real-time (a service's loop) are left.

    Why: a real-time loop shares its interpreter's lock with the process's other threads
    (Zenoh's, the query workers, the publisher). When one of them holds the lock and loses
    its CPU (at normal scheduling, to any other work of the machine), the loop waits for
    it for milliseconds — a priority inversion the lock cannot resolve (it has no priority
    inheritance). Raised just below the loop, the holder is preempted only by real-time
    threads at its priority or above: the loops, a plant at its default 10
    (docs/fleet.md, "Priorities").

    A thread created later inherits its creator's policy (``pthread_create``'s default), so
    one call after start-up covers the threads the raised ones start afterwards.

    Parameters
    ----------
    priority : int
        1…99.

    Returns
    -------
    raised : int
        How many threads were raised.
    status : str
        ``"SCHED_FIFO 9 (23 threads raised)"``, or ``"normal (…why…)"`` when refused (the
        threads then stay as they were).
    """
    tids = _threads()
    if tids is None:
        return 0, "normal (no /proc/self/task to list the threads)"
    raised = 0
    for tid in tids:
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                continue
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:
            continue  # the thread ended meanwhile
        except (AttributeError, OSError, ValueError) as exc:
            if raised:
                # a later refusal after a grant (a limit changed meanwhile): say both
                return raised, (f"SCHED_FIFO {priority} ({raised} threads raised, then "
                                f"refused: {why_fifo_refused(exc)})")
            return 0, f"normal (SCHED_FIFO {priority} refused: {why_fifo_refused(exc)})"
        raised += 1
    return raised, f"SCHED_FIFO {priority} ({raised} threads raised)"


def realtime_priorities() -> list[int]:
    """The ``SCHED_FIFO``/``SCHED_RR`` priorities of this process's threads (a service's
    loops), lowest first; empty when none runs real-time (or off Linux)."""
    found = []
    for tid in _threads() or []:
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                found.append(os.sched_getparam(tid).sched_priority)
        except (AttributeError, OSError):
            continue
    return sorted(found)


def raise_side_threads(spec: str | int) -> str:
    """``loop.side_priority`` applied: the process's normal threads raised just below its
    real-time loops (:func:`raise_normal_threads`); call it once the loops run.

    Parameters
    ----------
    spec : "auto" or int
        ``"auto"``: one below the lowest real-time priority a thread of this process runs
        at, nothing when none does; 0: nothing; P: P, when it is below every loop's.

    Returns
    -------
    str
        What the side threads run at: ``"SCHED_FIFO 9 (23 threads raised)"``, ``"normal
        (…why…)"`` or ``"off"``.
    """
    if spec == 0:
        return "off"
    loops = realtime_priorities()
    if not loops:
        return "normal (no loop of this process runs real-time)"
    priority = loops[0] - 1 if spec == "auto" else int(spec)
    if priority < 1:
        return f"normal (the lowest loop priority is {loops[0]}: none is below it)"
    if priority >= loops[0]:
        return (f"normal (side_priority {priority} is not below the lowest loop "
                f"priority, {loops[0]})")
    return raise_normal_threads(priority)[1]
