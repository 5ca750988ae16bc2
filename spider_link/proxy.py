"""A UDP proxy between two peers that impairs each direction (the ``spider-hil netem`` verb).

It composes the transport (:mod:`spider_link.udp`) with the impairment layer
(:mod:`spider_link.netem`), which is why it lives apart from both: the link takes an
impairment, the impairment knows no sockets, and only this tool needs the two.
"""

from __future__ import annotations

import select
import threading
import time

from .netem import LinkImpairment, NetemParams
from .udp import UdpLink

__all__ = ["run_proxy"]


def run_proxy(listen: tuple[str, int], target: tuple[str, int], up: NetemParams,
              down: NetemParams, seed: int = 0, stop: threading.Event | None = None,
              ready=None, stats_period_s: float = 1.0, log=None) -> dict:
    """Forward UDP between one client and ``target``, impairing each direction.

    The client is whoever last sent a datagram to ``listen``; its datagrams go to
    ``target`` through ``up`` and the target's replies come back through ``down``.

    Parameters
    ----------
    listen : (host, port)
        Where clients send.
    target : (host, port)
        The server.
    up, down : NetemParams
        Client → target and target → client impairments.
    seed : int
    stop : threading.Event, optional
        Set to stop; runs forever otherwise.
    ready : callable, optional
        Called as ``ready((host, port))`` with the bound listen address once both sockets
        are bound (``listen`` may use port 0).
    stats_period_s : float
        Interval of ``log`` calls (s).
    log : callable, optional
        ``log(str)`` for one stats line per period.

    Returns
    -------
    dict
        Final per-direction stats.
    """
    stop = stop or threading.Event()
    up_imp = LinkImpairment(tx=up, seed=seed)
    down_imp = LinkImpairment(tx=down, seed=seed + 1)
    front = UdpLink(bind=listen, impairment=down_imp)
    back = UdpLink(bind=("0.0.0.0" if target[0] not in ("127.0.0.1", "localhost")
                         else "127.0.0.1", 0), remote=target, impairment=up_imp)
    with front, back:
        if ready is not None:
            ready(front.local_addr)
        client = None
        next_log = time.monotonic() + stats_period_s
        socks = [front.fileno(), back.fileno()]
        while not stop.is_set():
            now_ns = time.monotonic_ns()
            due = [t for t in (up_imp.next_due_ns(), down_imp.next_due_ns()) if t is not None]
            timeout = 0.05
            if due:
                timeout = max(0.0, min(timeout, (min(due) - now_ns) * 1e-9))
            r, _, _ = select.select(socks, [], [], timeout)
            for data, addr in front.recv_all():
                client = addr
                back.send(data)
            for data, _ in back.recv_all():
                if client is not None:
                    front.send(data, client)
            front.flush()
            back.flush()
            if log is not None and time.monotonic() >= next_log:
                next_log += stats_period_s
                u, d = up_imp.tx.stats, down_imp.tx.stats
                log(f"netem up: in={u.submitted} drop={u.dropped} dup={u.duplicated} "
                    f"reord={u.reordered} corrupt={u.corrupted} | down: in={d.submitted} "
                    f"drop={d.dropped} dup={d.duplicated} reord={d.reordered} "
                    f"corrupt={d.corrupted}")
        return {"up": up_imp.tx.stats.as_dict(), "down": down_imp.tx.stats.as_dict()}
