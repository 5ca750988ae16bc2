"""``make demo``: the main job on embedded defaults.

Starts the software plant and the flight service as child processes on loopback (Zenoh
peer, no router), flies take-off → figure-8 → landing through the Zenoh client (lockstep
by default, so it takes seconds; ``--realtime`` for the wall clock), then writes a report —
summary table and thesis-style plots — to ``out/demo/`` and says where it is. Every process
it started is stopped, also on Ctrl-C or failure.

Run it as ``python -m bridge.tools.demo [--realtime] [--out DIR] [--loops N] [--fleet N]``.
``--fleet N`` (``FLEET=N make demo``) flies N vehicles at once: one plant process hosting
them, one service process serving them all with one loop thread (``loop.scheduler =
"shared"``, docs/fleet.md), every vehicle flying the
figure-8 in its own plant; the report has a row and a report of its own per vehicle
and one figure with every track.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from bridge.api.client import ClientError, Vehicle
from bridge.flight.config import DEFAULT_GAINS
from bridge.flight.recorder import Flight, read_flight
from bridge.tools.log import plot_data, plot_flight, summarize
from spider_hil.cli import UserError
from spider_link.udp import free_port

__all__ = ["main", "ChildProcesses", "flight_report"]

VEHICLE = "demo"


def _tcp_listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


class ChildProcesses:
    """Start child processes and make sure every one of them is stopped.

    Each child's output goes to ``<log_dir>/<name>.log``. On exit (normal, exception or
    Ctrl-C) children get SIGTERM, then SIGKILL after ``grace_s``.
    """

    def __init__(self, log_dir: Path, grace_s: float = 10.0):
        self.log_dir = log_dir
        self.grace_s = grace_s
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list = []

    def start(self, name: str, argv: list[str], env: dict | None = None) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 (closed in stop_all)
        self._logs.append(log)
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                                stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def check_alive(self) -> None:
        """Raise if a child has exited, quoting the end of its log."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                tail = (self.log_dir / f"{name}.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"{name} exited with status {p.returncode}:\n{tail}")

    def stop(self, name: str) -> int | None:
        p = self.procs.get(name)
        if p is None or p.poll() is not None:
            return None if p is None else p.returncode
        p.send_signal(signal.SIGTERM)
        try:
            return p.wait(timeout=self.grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)
        for log in self._logs:
            log.close()

    def __enter__(self) -> ChildProcesses:
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()


#: Set by the demo's SIGINT handler. A KeyboardInterrupt raised while the main thread is
#: inside a Zenoh call can come back out of it as a query error (a ClientError, which the
#: waits below retry), so the interrupt would be lost and the demo fly on; the waits check
#: this flag and raise it again.
_INTERRUPTED = threading.Event()


def _on_sigint(signum, frame) -> None:
    _INTERRUPTED.set()
    raise KeyboardInterrupt


def _wait_until(pred, timeout_s: float, what: str, children: ChildProcesses,
                poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    last_exc: Exception | None = None
    while time.monotonic() < deadline:
        if _INTERRUPTED.is_set():
            raise KeyboardInterrupt
        children.check_alive()
        try:
            out = pred()
        except ClientError as exc:
            last_exc = exc
            out = None
        if out:
            return out
        time.sleep(poll_s)  # polling a condition with a deadline
    raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}"
                       + (f" (last error: {last_exc})" if last_exc else ""))


def wait_mode(v: Vehicle, mode: str, timeout_s: float, children: ChildProcesses) -> dict:
    """Wait until the service's ``status`` (not a possibly stale telemetry sample) says
    ``mode``."""
    return _wait_until(lambda: (st := v.status(timeout_s=2.0)).get("mode") == mode and st,
                       timeout_s, f"mode {mode}", children, poll_s=0.02)


def fly(v: Vehicle, children: ChildProcesses, altitude_m: float, loops: int,
        period_s: float, amplitude_m: float, timeout_s: float) -> dict:
    """Arm, take off, fly ``loops`` figure-8 loops, land; return the trajectory's reply."""
    _wait_until(lambda: v.status(timeout_s=1.0).get("running"), 60.0,
                "the service's loop to run", children)
    v.arm()
    v.takeoff(altitude_m=altitude_m)
    wait_mode(v, "HOLD", timeout_s, children)
    duration_s = loops * 2.0 * math.pi * period_s
    reply = v.trajectory(kind="figure8", ax_m=amplitude_m, ay_m=amplitude_m,
                         period_s=period_s, z_m=-altitude_m, duration_s=duration_s)
    wait_mode(v, "HOLD", timeout_s + duration_s * 2.0, children)
    v.land()
    wait_mode(v, "DISARMED", timeout_s, children)
    return reply


def flight_report(flight: Flight, out: Path, *, plots: bool = True) -> dict:
    """Summary table and thesis-style plots of a recorded flight.

    The metrics are :func:`bridge.tools.log.summarize`'s (``spider-hil log summary``) and the
    figures :func:`bridge.tools.log.plot_flight`'s (``spider-hil log plot``), plus a histogram
    of the loop's timing.

    Parameters
    ----------
    flight : Flight
        A flight read with :func:`bridge.flight.recorder.read_flight`.
    out : Path
        Directory for ``report.md``, ``summary.json`` and the PNG figures.
    plots : bool
        Draw figures (needs matplotlib, the ``plot`` extra); skipped with a note if missing.

    Returns
    -------
    dict
        The summary (also written to ``summary.json``).
    """
    s = summarize(flight)
    tr = s["tracking"] or {}
    timing = s["timing"] or {"compute_ms": {}, "period_error_ms": {}}

    def us(d: dict, k: str) -> float | None:
        return None if d.get(k) is None else d[k] * 1e3

    summary: dict = {"ticks": s["rows"], "flight_s": s["duration_s"],
                     "modes": sorted(s["modes"]), "tracking_s": s["modes"].get("TRACKING", 0.0)}
    summary.update({k: tr[k] for k in ("rms_xy_m", "max_xy_m", "rms_z_m", "rms_yaw_rad",
                                       "max_tilt_rad", "omega_min_radps", "omega_max_radps")
                    if k in tr})
    summary.update({"compute_us_p50": us(timing["compute_ms"], "p50"),
                    "compute_us_p99": us(timing["compute_ms"], "p99"),
                    "period_err_us_p99": us(timing["period_error_ms"], "p99"),
                    "period_err_us_max": us(timing["period_error_ms"], "max")})
    figures: list[str] = []
    if plots:
        try:
            figures = [p.name for p in plot_flight(flight, out, prefix="")]
            figures.append(_timing_plot(flight, out))
        except UserError as exc:
            summary["plots"] = f"skipped: {exc}"
    summary["figures"] = figures
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    lines = ["# spider-hil demo flight", "",
             f"Flight file: `{flight.path}`", "",
             "| metric | value |", "|---|---|"]
    for k, val in summary.items():
        if k in ("figures",):
            continue
        lines.append(f"| {k} | {val:.4g} |" if isinstance(val, float) else f"| {k} | {val} |")
    lines += [""] + [f"![{f}]({f})" for f in figures]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return summary


def _timing_plot(flight: Flight, out: Path) -> str:
    """Histograms of the tick compute time and the period error; returns the file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = flight.rows
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    axes[0].hist(rows["compute_us"], bins=60, color="C2")
    axes[0].set_xlabel("tick compute time (µs)")
    axes[0].set_yscale("log")
    axes[1].hist(rows["period_err_us"], bins=60, color="C3")
    axes[1].set_xlabel("period error (µs; 0 in lockstep)")
    axes[1].set_yscale("log")
    fig.tight_layout()
    fig.savefig(out / "timing.png", dpi=110)
    plt.close(fig)
    return "timing.png"


def _with_children(out: Path, flight) -> int | None:
    """Run ``flight(children)`` with the demo's child processes, then stop the service (a
    non-zero exit is a warning); every child is stopped whatever happens. Returns None when
    it flew, 130 after Ctrl-C, 1 after a failure (said on stderr)."""
    try:
        with ChildProcesses(out) as children:
            flight(children)
            rc = children.stop("service")
            if rc not in (0, None):
                print(f"demo: warning: service exited with status {rc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("demo: interrupted; every process it started has been stopped", file=sys.stderr)
        return 130
    except (ClientError, RuntimeError, TimeoutError) as exc:
        print(f"demo: failed: {exc}\n(logs in {out}/plant.log and {out}/service.log)",
              file=sys.stderr)
        return 1
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridge.tools.demo",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--realtime", action="store_true",
                    help="fly on the wall clock (default: lockstep, faster than real time)")
    ap.add_argument("--out", type=Path, default=Path("out/demo"), help="report directory")
    ap.add_argument("--gains", type=Path, default=DEFAULT_GAINS, help="gain table")
    ap.add_argument("--loops", type=int, default=1, help="figure-8 loops (62.8 s each)")
    ap.add_argument("--altitude", type=float, default=2.0, help="flight altitude (m)")
    ap.add_argument("--no-plots", action="store_true", help="summary only")
    ap.add_argument("--fleet", type=int, default=1, metavar="N",
                    help="fly N vehicles at once, served by one service process")
    args = ap.parse_args(argv)
    if not 1 <= args.fleet <= 50:
        ap.error("--fleet: between 1 and 50 vehicles")
    # SIGUSR1 prints every thread's stack to stderr: how to see where a demo that will not
    # stop is stuck (tests/test_examples.py asks for it when the demo outlives its Ctrl-C)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    signal.signal(signal.SIGINT, _on_sigint)

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    flights = out / "flights"
    for old in flights.glob("*.flight"):
        old.unlink()
    udp, tcp = free_port("udp"), free_port("tcp")
    endpoint = f"tcp/127.0.0.1:{tcp}"
    lockstep = not args.realtime
    exe = [sys.executable, "-m", "spider_hil"]
    env = dict(os.environ, SPIDER_HIL_RECORDER__DIRECTORY=str(flights.resolve()))
    mode = "lockstep" if lockstep else "real time"
    print(f"demo: plant on udp 127.0.0.1:{udp} ({mode}), service on {endpoint}", flush=True)
    if args.fleet > 1:
        return _fleet_demo(args, out, flights, endpoint, tcp, lockstep, exe, env)
    t0 = time.monotonic()

    def flight(children: ChildProcesses) -> None:
        children.start("plant", exe + ["plant", "--bind", f"127.0.0.1:{udp}"]
                       + (["--lockstep"] if lockstep else []), env)
        backend = f"sim+udp://127.0.0.1:{udp}" + ("?lockstep=1" if lockstep else "")
        children.start("service", exe + ["serve", "--vehicle", VEHICLE, "--backend", backend,
                                         "--listen", endpoint, "--gains", str(args.gains)],
                       env)
        _wait_until(lambda: _tcp_listening(tcp), 60.0, f"the service to listen on {endpoint}",
                    children)
        with Vehicle(VEHICLE, connect=endpoint, timeout_s=5.0) as v:
            _wait_until(lambda: v.alive(timeout_s=1.0), 60.0, "the service to come up",
                        children)
            print("demo: arm → take off → figure-8 → land", flush=True)
            fly(v, children, args.altitude, args.loops, 10.0, 2.0, timeout_s=120.0)

    failed = _with_children(out, flight)
    if failed is not None:
        return failed
    wall_s = time.monotonic() - t0
    files = sorted(flights.glob("*.flight"), key=lambda p: p.stat().st_mtime)
    if not files:
        print(f"demo: failed: the service wrote no flight file in {flights}", file=sys.stderr)
        return 1
    flight = read_flight(files[-1])
    summary = flight_report(flight, out, plots=not args.no_plots)
    summary["wall_s"] = wall_s
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"demo: flew {summary['flight_s']:.1f} s of flight in {wall_s:.1f} s wall "
          f"({mode}); xy RMS while tracking {summary.get('rms_xy_m', float('nan')) * 100:.2f} cm, "
          f"max {summary.get('max_xy_m', float('nan')) * 100:.2f} cm")
    print(f"demo: report written to {(out / 'report.md').resolve()}")
    return 0


def _plant_ports(children: ChildProcesses, n: int) -> list[int] | None:
    """The UDP ports of the plant's ``n`` vehicles, from its first log line."""
    text = (children.log_dir / "plant.log").read_text(errors="replace").split("\n")[0]
    found = [int(p) for p in re.findall(r"127\.0\.0\.1:(\d+)", text)]
    return found if len(found) == n else None


def _fleet_demo(args, out: Path, flights: Path, endpoint: str, tcp: int, lockstep: bool,
                exe: list[str], env: dict) -> int:
    """``--fleet N``: N vehicles, one plant process, one service process, flying at once."""
    n = args.fleet
    names = [f"{VEHICLE}{i + 1}" for i in range(n)]
    mode = "lockstep" if lockstep else "real time"
    t0 = time.monotonic()

    def flight(children: ChildProcesses) -> None:
        children.start("plant", exe + ["plant", "--bind", "127.0.0.1:0", "--vehicles",
                                       str(n)] + (["--lockstep"] if lockstep else []), env)
        ports = _wait_until(lambda: _plant_ports(children, n), 60.0,
                            f"the plant's {n} vehicles to listen", children)
        q = "?lockstep=1" if lockstep else ""
        cfg = out / "fleet.toml"
        # one loop thread ticks them all (docs/fleet.md: faster in lockstep, steadier in
        # real time than a thread per vehicle)
        cfg.write_text(f'gains = "{Path(args.gains).resolve()}"\n[loop]\n'
                       f'scheduler = "shared"\n[zenoh]\nlisten = ["{endpoint}"]\n' + "".join(
                           f'\n[[vehicles]]\nvehicle = "{nm}"\n'
                           f'backend = "sim+udp://127.0.0.1:{p}{q}"\n'
                           for nm, p in zip(names, ports, strict=True)))
        children.start("service", exe + ["serve", "--config", str(cfg)], env)
        _wait_until(lambda: _tcp_listening(tcp), 60.0, f"the service to listen on {endpoint}",
                    children)
        with Vehicle(names[0], connect=endpoint, timeout_s=5.0) as first:
            vs = [first] + [Vehicle(nm, session=first.session, timeout_s=5.0)
                            for nm in names[1:]]
            for v in vs:
                _wait_until(lambda v=v: v.alive(timeout_s=1.0), 60.0,
                            f"{v.vehicle}'s service to come up", children)
            print(f"demo: {n} vehicles: arm → take off → figure-8 → land", flush=True)
            errors: list[str] = []

            def one(v: Vehicle) -> None:
                try:
                    fly(v, children, args.altitude, args.loops, 10.0, 2.0, timeout_s=120.0)
                except Exception as exc:  # noqa: BLE001 - reported below, per vehicle
                    errors.append(f"{v.vehicle}: {exc}")

            threads = [threading.Thread(target=one, args=(v,), daemon=True) for v in vs]
            for t in threads:
                t.start()
            for t in threads:
                while t.is_alive():
                    t.join(0.2)
                    if _INTERRUPTED.is_set():
                        raise KeyboardInterrupt
            for v in reversed(vs[1:]):
                v.close()
            if errors:
                raise RuntimeError("; ".join(errors))

    failed = _with_children(out, flight)
    if failed is not None:
        return failed
    wall_s = time.monotonic() - t0
    return _fleet_report(names, flights, out, wall_s, mode, plots=not args.no_plots)


def _fleet_report(names: list[str], flights: Path, out: Path, wall_s: float, mode: str,
                  plots: bool) -> int:
    """One report per vehicle (``out/<vehicle>/``), a table of them and every track in one
    plot (``out/report.md``, ``out/tracks.png``)."""
    rows, tracks = [], []
    for nm in names:
        files = sorted(flights.glob(f"{nm}-*.flight"), key=lambda p: p.stat().st_mtime)
        if not files:
            print(f"demo: failed: no flight file of {nm} in {flights}", file=sys.stderr)
            return 1
        flight = read_flight(files[-1])
        sub = out / nm
        sub.mkdir(exist_ok=True)
        s = flight_report(flight, sub, plots=plots)
        rows.append((nm, s))
        tracks.append((nm, flight))
    lines = ["# spider-hil demo: a fleet", "",
             f"{len(names)} vehicles, one plant process, one service process ({mode}); "
             f"{wall_s:.1f} s wall.", "",
             "| vehicle | flight (s) | xy RMS tracking (cm) | xy max (cm) | compute p50 (µs) "
             "| report |", "|---|---|---|---|---|---|"]
    for nm, s in rows:
        lines.append(f"| {nm} | {s['flight_s']:.1f} | {s.get('rms_xy_m', math.nan) * 100:.2f} "
                     f"| {s.get('max_xy_m', math.nan) * 100:.2f} | "
                     f"{s.get('compute_us_p50') or math.nan:.0f} | [{nm}]({nm}/report.md) |")
    if plots:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            cols = math.ceil(math.sqrt(len(tracks)))
            rows_n = math.ceil(len(tracks) / cols)
            fig, axes = plt.subplots(rows_n, cols, figsize=(2.6 * cols, 2.6 * rows_n),
                                     squeeze=False, sharex=True, sharey=True)
            for ax, (nm, flight) in zip(axes.flat, tracks, strict=False):
                d = plot_data(flight)
                ax.plot(d["ref"][:, 1], d["ref"][:, 0], lw=0.8, color="0.6", label="reference")
                ax.plot(d["x"][:, 1], d["x"][:, 0], lw=0.8, color="C0", label="flown")
                ax.set_title(nm, fontsize=8)
                ax.set_aspect("equal")
            for ax in axes.flat[len(tracks):]:
                ax.set_visible(False)
            axes[-1][0].set_xlabel("east (m)")
            axes[-1][0].set_ylabel("north (m)")
            axes.flat[0].legend(fontsize=6)
            fig.tight_layout()
            fig.savefig(out / "tracks.png", dpi=110)
            plt.close(fig)
            lines += ["", "![every track](tracks.png)"]
        except ImportError:
            lines += ["", "(plots skipped: matplotlib is not installed)"]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    worst = max(s.get("rms_xy_m", math.nan) for _, s in rows)
    (out / "summary.json").write_text(json.dumps(
        {"wall_s": wall_s, "vehicles": {nm: s for nm, s in rows}}, indent=2))
    print(f"demo: {len(names)} vehicles flew in {wall_s:.1f} s wall ({mode}); worst xy RMS "
          f"while tracking {worst * 100:.2f} cm")
    print(f"demo: report written to {(out / 'report.md').resolve()}")
    return 0


if __name__ == "__main__":
    with contextlib.suppress(BrokenPipeError):
        sys.exit(main())
