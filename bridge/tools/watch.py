"""``spider-hil watch``: a live terminal view of one or more vehicles.

On a terminal the view redraws in place (ANSI cursor movement); piped or with ``--plain``
it prints one line per vehicle per refresh, which is what tests and logs read.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TextIO

from bridge.api.client import Vehicle, VehicleUnavailable

__all__ = ["format_state", "watch"]


def _f(v: object, fmt: str = "+6.2f") -> str:
    return format(v, fmt) if isinstance(v, int | float) and math.isfinite(v) else "   n/a"


def format_state(vehicle: str, st: dict | None, rate_hz: float = 0.0,
                 last_event: dict | None = None) -> str:
    """One status line: mode, time, position (NED, m), yaw (deg), tracking error (m).

    Parameters
    ----------
    vehicle : str
        Vehicle id.
    st : dict or None
        A ``telemetry/state`` sample (``t``, ``x`` (12), ``ref`` (4), ``u`` (4), ``mode``).
    rate_hz : float
        Received sample rate.
    last_event : dict or None
        Newest ``events`` sample, shown at the end.
    """
    if st is None:
        return f"{vehicle:<10} waiting for telemetry..."
    x = st.get("x") or [math.nan] * 12
    ref = st.get("ref") or [math.nan] * 4
    try:
        err = math.dist(x[0:3], ref[0:3])
    except (TypeError, ValueError):
        err = math.nan
    yaw_deg = math.degrees(x[5]) if isinstance(x[5], int | float) else math.nan
    line = (f"{vehicle:<10} {str(st.get('mode', '?')):<9} t={_f(st.get('t'), '8.2f')} s  "
            f"pos=({_f(x[0])},{_f(x[1])},{_f(x[2])}) m  yaw={_f(yaw_deg, '+7.1f')}°  "
            f"err={_f(err, '5.2f')} m  {rate_hz:5.1f} Hz")
    if last_event:
        line += (f"  | {last_event.get('from')}→{last_event.get('to')}: "
                 f"{last_event.get('reason')}")
    return line


def watch(vehicles: list[Vehicle], *, out: TextIO = sys.stdout, refresh_s: float = 0.2,
          duration_s: float | None = None, plain: bool | None = None,
          stop: Callable[[], bool] | None = None) -> int:
    """Show live state lines until interrupted (or ``duration_s`` elapses).

    Parameters
    ----------
    vehicles : list of Vehicle
        Open clients (one per vehicle).
    out : text stream
        Where to draw.
    refresh_s : float
        Redraw period (s).
    duration_s : float or None
        Stop after this long (s); None = until Ctrl-C.
    plain : bool or None
        One line per refresh (no ANSI); default: when ``out`` is not a terminal.
    stop : callable or None
        Polled every refresh; stop when it returns True.

    Returns
    -------
    int
        Exit status (0).
    """
    if plain is None:
        plain = not (hasattr(out, "isatty") and out.isatty())
    counts = {v.vehicle: 0 for v in vehicles}
    events: dict[str, dict | None] = {v.vehicle: None for v in vehicles}
    for v in vehicles:
        def bump(_st: dict, name: str = v.vehicle) -> None:
            counts[name] += 1
        v.subscribe_state(bump)
    t0 = time.monotonic()
    last_counts = dict(counts)
    last_t = t0
    drawn = 0
    while True:
        time.sleep(refresh_s)
        now = time.monotonic()
        lines = []
        for v in vehicles:
            v.check_alive()  # a service that went away ends the view (exit non-zero)
            for ev in v.events(timeout_s=0.0):
                events[v.vehicle] = ev
            st = v.latest_state()
            rate = (counts[v.vehicle] - last_counts[v.vehicle]) / max(now - last_t, 1e-6)
            if st is None:
                try:
                    s = v.status(timeout_s=0.5)
                    st = {"mode": s.get("mode"), "t": None, "x": None, "ref": None}
                except VehicleUnavailable:
                    st = None
            lines.append(format_state(v.vehicle, st, rate, events[v.vehicle]))
        last_counts, last_t = dict(counts), now
        if plain:
            out.write("\n".join(lines) + "\n")
        else:
            if drawn:
                out.write(f"\x1b[{drawn}F")
            out.write("".join(f"\x1b[2K{line}\n" for line in lines))
            drawn = len(lines)
        out.flush()
        if duration_s is not None and now - t0 >= duration_s:
            return 0
        if stop is not None and stop():
            return 0
