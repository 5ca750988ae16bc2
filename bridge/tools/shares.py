"""A fleet flown by several processes: ``loop.processes`` in a fleet file.

One interpreter runs every thread of a ``serve`` process, so a real-time fleet in one
process is bound by one CPU's worth of Python (docs/fleet.md, "When to use it"). With
``loop.processes = K`` (or ``"auto"``: one per CPU) ``spider-hil serve`` is a parent that

- splits the ``[[vehicles]]``, in the file's order, into ``K`` shares of nearly equal size
  (:func:`split`: the first ones take one more);
- when the config listens (``zenoh.listen``), opens a Zenoh router session on those
  endpoints and on a private loopback one (:class:`bridge.api.router.Router`, no
  authentication: refused in the config), so clients see one endpoint as before; behind
  a router (``zenoh.connect`` only) it opens nothing and each child connects there itself;
- starts one child ``serve`` per share (``--share I/K``, its own interpreter, loop and
  Zenoh session; a new session of the operating system, so a terminal's Ctrl-C reaches the
  parent only) and forwards every SIGINT/SIGTERM to each child, which lands its own vehicles
  exactly as a one-process fleet does (the second-signal rule included);
- keeps each child's standard input open: a child whose parent is gone (SIGKILL, a crash)
  reads end-of-file there and lands its vehicles as on a signal;
- reports a child that exits on its own and lets the other shares fly on (their vehicles are
  in other processes: a native crash of one share is no longer every vehicle's fate);
- exits when every child has exited, with the worst exit code (0 when each landed).

A child that fails to start (its message is on the shared standard error) stops the
others, and the parent exits 2.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

__all__ = ["READY", "ShareArgs", "process_count", "serve_in_shares", "split"]

T = TypeVar("T")

#: What a child writes on its standard output once every vehicle of its share is started.
READY = "ready"
#: How long the parent waits for its children after the backstop of the slowest landing
#: before it SIGKILLs what still runs (s); their plants' watchdogs then cut the motors.
EXIT_GRACE_S = 15.0


def process_count(setting: int | str, vehicles: int, cpus: int | None = None) -> int:
    """The number of processes a fleet is flown by.

    Parameters
    ----------
    setting : int or "auto"
        ``loop.processes``.
    vehicles : int
        Vehicles in the fleet (at least 1).
    cpus : int or None
        CPUs this process may run on; None = ``os.sched_getaffinity(0)``.

    Returns
    -------
    int
        At least 1, at most ``vehicles``: ``"auto"`` is one per CPU.
    """
    if setting == "auto":
        if cpus is None:
            cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
                else (os.cpu_count() or 1)
        setting = cpus
    return max(1, min(int(setting), vehicles))


def split(items: Sequence[T], k: int) -> list[list[T]]:
    """``items`` in order, cut into ``k`` contiguous shares whose sizes differ by one at
    most (the first ``len(items) % k`` take one more); ``k`` is clamped to 1…len."""
    k = max(1, min(k, len(items)))
    each, extra = divmod(len(items), k)
    out, start = [], 0
    for i in range(k):
        end = start + each + (1 if i < extra else 0)
        out.append(list(items[start:end]))
        start = end
    return out


class ShareArgs:
    """What a child ``serve`` is started with besides ``--share``.

    Parameters
    ----------
    config : str or None
        ``--config``.
    passthrough : list of str
        The parent's other flags for the whole process (``--gains``, ``--recorder-dir``,
        ``--start-timeout``, ``--listen``, ``--connect``).
    """

    def __init__(self, config: str | None, passthrough: list[str]) -> None:
        self.config = config
        self.passthrough = list(passthrough)

    def argv(self, index: int, count: int, router: str | None) -> list[str]:
        """The child's command line (``router``: the parent's private endpoint, or None
        when the child connects where the config says)."""
        cmd = [sys.executable, "-m", "spider_hil", "serve"]
        if self.config is not None:
            cmd += ["--config", self.config]
        cmd += [*self.passthrough, "--share", f"{index}/{count}"]
        if router is not None:
            cmd += ["--share-router", router]
        return cmd


def _say(text: str) -> None:
    sys.stderr.write(f"spider-hil serve: {text}\n")
    sys.stderr.flush()


def _names(share: Sequence) -> str:
    """``v0`` or ``v0…v3``: the vehicle ids of a share (``ServiceConfig``s)."""
    return share[0].vehicle if len(share) == 1 else f"{share[0].vehicle}…{share[-1].vehicle}"


def serve_in_shares(fleet, count: int, args: ShareArgs, signals,
                    start_timeout_s: float, user_error: Callable[[str], Exception]) -> int:
    """The parent of a fleet split into ``count`` processes: run until every child exits.

    Parameters
    ----------
    fleet : bridge.flight.config.FleetConfig
        The whole fleet (validated).
    count : int
        Shares (2 or more).
    args : ShareArgs
        The children's command line.
    signals : bridge.tools.cli._StopSignals
        SIGINT/SIGTERM as they arrive (installed by the caller before anything starts).
    start_timeout_s : float
        Each vehicle's backend start timeout (s): a share is given that per vehicle, plus
        60 s for its interpreter and Zenoh session, to report ready.
    user_error : callable
        Builds the one-line error ``serve`` exits 2 with.

    Returns
    -------
    int
        The worst exit code of the children (a signal's death counts 1).
    """
    from bridge.api.router import Router, RouterError
    from spider_link.udp import free_port

    shares = split(fleet.vehicles, count)
    zc = fleet.zenoh
    backstop_s = max(v.safety.failsafe_backstop_s for v in fleet.vehicles)
    router: Router | None = None
    private: str | None = None
    if zc.listen:
        private = f"tcp/127.0.0.1:{free_port('tcp')}"
        router = Router([*zc.listen, private], zc.connect, namespace=zc.namespace)
        try:
            router.start()  # (a second copy of this fleet fails here: its port is taken)
        except RouterError as exc:
            raise user_error(f"zenoh: {exc}".replace(f", {private}", "")) from None
    procs: list[subprocess.Popen] = []
    try:
        for i in range(len(shares)):
            procs.append(subprocess.Popen(args.argv(i, len(shares), private),
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                          start_new_session=True))
        return _supervise(procs, shares, fleet, signals, start_timeout_s, backstop_s,
                          user_error)
    finally:
        for p in procs:
            if p.poll() is None:  # only after an error of the parent itself
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(backstop_s + EXIT_GRACE_S)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            if p.stdin is not None:
                p.stdin.close()
        if router is not None:
            router.stop()


def _supervise(procs: list[subprocess.Popen], shares: list[list], fleet, signals,
               start_timeout_s: float, backstop_s: float,
               user_error: Callable[[str], Exception]) -> int:
    ready = [threading.Event() for _ in procs]

    def read(i: int, p: subprocess.Popen) -> None:
        assert p.stdout is not None
        for line in p.stdout:
            if line.decode(errors="replace").strip() == READY:
                ready[i].set()

    for i, p in enumerate(procs):
        threading.Thread(target=read, args=(i, p), name=f"share-{i}", daemon=True).start()
    who = [f"process {i + 1}/{len(procs)} ({_names(s)}, pid {p.pid})"
           for i, (p, s) in enumerate(zip(procs, shares, strict=True))]
    limit_s = 60.0 + start_timeout_s * max(len(s) for s in shares)
    start_by = time.monotonic() + limit_s
    codes: dict[int, int] = {}
    forwarded = 0
    first_signal: float | None = None
    started = False
    while len(codes) < len(procs):
        signals.arrived.wait(0.1)
        signals.arrived.clear()
        for t_sig, name in signals.seen[forwarded:]:
            forwarded += 1
            first_signal = t_sig if first_signal is None else first_signal
            for i, p in enumerate(procs):
                if i not in codes and p.poll() is None:
                    p.send_signal(signal.Signals[name])
        for i, p in enumerate(procs):
            if i in codes or (rc := p.poll()) is None:
                continue
            codes[i] = rc
            if not started and first_signal is None:
                _stop_all(procs, codes)
                raise user_error(f"{who[i]} failed to start (exit {rc}; its message is "
                                 "above); the other processes were stopped")
            if first_signal is None:
                _say(f"{who[i]} exited with code {rc} unasked: its vehicles are left to "
                     "their plants' (relays') watchdogs; the other processes fly on")
        if not started and all(r.is_set() for r in ready):
            started = True
            eps = ", ".join(fleet.zenoh.listen + fleet.zenoh.connect)
            _say(f"{len(fleet.vehicles)} vehicles in {len(procs)} processes, on {eps}: "
                 + "; ".join(who))
        now = time.monotonic()
        if not started and first_signal is None and now > start_by:
            late = [who[i] for i, r in enumerate(ready) if not r.is_set()]
            _stop_all(procs, codes)
            raise user_error(f"{', '.join(late)}: not ready within {limit_s:.0f} s; "
                             "every process was stopped")
        if first_signal is not None and now > first_signal + backstop_s + EXIT_GRACE_S:
            for i, p in enumerate(procs):
                if p.poll() is None:
                    _say(f"{who[i]} still running {backstop_s + EXIT_GRACE_S:.0f} s after "
                         "the stop request: killed (its plants' watchdogs cut the motors)")
                    p.kill()
    return max((1 if rc < 0 else rc) for rc in codes.values())


def _stop_all(procs: list[subprocess.Popen], codes: dict[int, int]) -> None:
    """SIGTERM to every child still running, and wait for it (they are on the ground: a
    child that has not started has flown nothing)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for i, p in enumerate(procs):
        try:
            codes[i] = p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[i] = p.wait()
