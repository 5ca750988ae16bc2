"""A fleet on one machine: N vehicles flying at once, one service process against one
process per vehicle.

For each fleet size N and each layout, one software plant process hosts the N vehicles
(``spider-hil plant --vehicles N``) and either one ``spider-hil serve`` serves all N (a
config with ``[[vehicles]]``, one Zenoh session: docs/fleet.md) — layout ``shared``: one
loop thread ticks them all (``loop.scheduler = "shared"``), ``one``: a loop thread per
vehicle — or N ``serve`` processes serve one each (``each``: the layout real drones use,
one per host), or ``sharedK``: K ``serve`` processes, one per CPU, each a shared loop
holding its share of the vehicles, or ``splitK``: one ``serve`` of a config with
``loop.processes = K`` (``split``: ``"auto"``), which starts those K itself. Every vehicle
flies take-off → figure-8 → landing at the same time; per vehicle the bench reports the
share of ticks that overran (during the flight, from ``status.loop``), the
sensor-to-command latency (``latency_ms``), the compute per tick and the tracking RMS (its
flight file, as ``spider-hil log summary`` computes it); per run the CPU the services and
the plant used (``/proc/<pid>/stat``, % of one core over the flight), and where the worst
vehicle's overruns went: how many were computing-bound, and their time computing, on a run
queue and elsewhere (``status.loop``: bridge/flight/cputime.py).

``python -m bench fleet [--sizes=1,5,10,20] [--layouts=shared,one,each] [--runs=3]
[--period=S] [--lockstep] [--loop-set=K=V,…] [--physics=fast|compiled] [--pin]
[--plant-spin-us=US] [--rt-priority=auto|0|P] [--plant-rt-priority=auto|0|P] [--plot=PNG]`` —
runs alternate layouts at each size so both see the same
host load; every loop thread runs at ``loop.realtime_priority = "auto"`` (SCHED_FIFO 10 in
real time, normal in lockstep: the shipped container configs) unless ``--rt-priority``
says otherwise (0: normal scheduling, as before 2026-12-21), and the plant at its own
``--rt-priority auto`` (the same) unless ``--plant-rt-priority`` says otherwise;
``--lockstep`` flies the same flights with lockstep plants (no overrun figure: the loop
waits for the plant) and reports vehicle seconds per wall second.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench.host import wait_for
from bridge.api.client import CommandRejected, Vehicle, VehicleUnavailable
from bridge.flight.recorder import read_flight
from bridge.tools.log import summarize
from sim_backend.testing import PlantProcess
from spider_link.udp import free_port

REPO = Path(__file__).resolve().parents[1]
GAINS = REPO / "gains" / "sched-1deg-vel.npz"
EXE = [sys.executable, "-m", "spider_hil"]
_TICK = os.sysconf("SC_CLK_TCK")
QUOTE = '"'


def _cpu_s(pid: int) -> float:
    """User + system CPU of a process so far (s)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


def _fleet_toml(backends: list[str], zport: int, rec: Path, lockstep: bool,
                scheduler: str = "own", loop_set: str = "", first: int = 0,
                rt_priority: str = "0") -> str:
    """A fleet file: ``rt_priority`` is ``loop.realtime_priority`` (``"auto"``, or an
    integer as text)."""
    q = "?lockstep=1" if lockstep else ""
    tables = "".join(f'\n[[vehicles]]\nvehicle = "f{first + i:02d}"\nbackend = "{b}{q}"\n'
                     for i, b in enumerate(backends))
    prio = '"auto"' if rt_priority == "auto" else str(int(rt_priority))
    return (f'gains = "{GAINS}"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{zport}"]\n'
            f'[recorder]\ndirectory = "{rec}"\n[safety]\nmax_flight_time_s = 600\n'
            f'[loop]\nscheduler = "{scheduler}"\nrealtime_priority = {prio}\n'
            f'{_loop_lines(loop_set)}{tables}')


def _loop_lines(loop_set: str) -> str:
    """``switch_interval_us=100,spin_us=300`` → TOML lines of ``[loop]`` (integers, or a
    TOML string as given: ``processes="auto"``)."""
    pairs = (kv.split("=", 1) for kv in loop_set.split(",") if kv.strip())
    return "".join(f"{k.strip()} = {v.strip() if v.strip().startswith(QUOTE) else int(v)}\n"
                   for k, v in pairs)


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants now (a ``splitK`` service's children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _processes(layout: str, n: int) -> int:
    """``serve`` commands of a layout: ``each`` one per vehicle, ``one``, ``shared`` and
    ``splitK`` one, ``sharedK`` K (each a shared loop holding its share of the
    vehicles)."""
    if layout == "each":
        return n
    if layout in ("one", "shared") or _split(layout):
        return 1
    if layout.startswith("shared") and layout[6:].isdigit():
        return max(1, min(n, int(layout[6:])))
    raise ValueError(f"unknown layout {layout!r} (shared, sharedK, splitK, split, one, each)")


def _split(layout: str) -> str | None:
    """``loop.processes`` of a ``splitK`` layout as TOML (``split``: ``"auto"``), else
    None."""
    if layout == "split":
        return '"auto"'
    if layout.startswith("split") and layout[5:].isdigit():
        return layout[5:]
    return None


def _start_services(layout: str, backends: list[str], tmp: Path, lockstep: bool,
                    loop_set: str = "", rt_priority: str = "auto"
                    ) -> tuple[list[subprocess.Popen], list[str]]:
    rec = tmp / "flights"
    rec.mkdir()
    procs, eps = [], []
    k = _processes(layout, len(backends))
    size = -(-len(backends) // k)  # vehicles per process: the first ones take one more
    groups = [backends[i:i + size] for i in range(0, len(backends), size)]
    split = _split(layout)
    loop_set = ",".join(x for x in (loop_set, split and f"processes={split}") if x)
    for g, group in enumerate(groups):
        zport = free_port("tcp")
        text = _fleet_toml(group, zport, rec, lockstep,
                           "shared" if layout.startswith(("shared", "split")) else "own",
                           loop_set,
                           rt_priority=rt_priority,
                           first=g * size)
        cfg = tmp / f"service-{g}.toml"
        cfg.write_text(text)
        procs.append(subprocess.Popen([*EXE, "serve", "--config", str(cfg)], cwd=tmp,
                                      stdout=subprocess.DEVNULL,
                                      stderr=open(tmp / f"serve-{g}.log", "w")))
        eps.append(f"tcp/127.0.0.1:{zport}")
    return procs, eps


def _fly(v: Vehicle, period_s: float, out: dict) -> None:
    """Arm, take off, one figure-8 loop, land; ``out`` gets the loop statistics of the
    flight (before/after the figure-8) or ``error``."""
    def mode() -> str:
        return v.status(timeout_s=10.0)["mode"]

    def until(m: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while (now := mode()) != m:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{v.vehicle}: still {now}, waiting for {m}")
            time.sleep(0.5)

    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                v.arm()
                break
            except CommandRejected:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        s0 = v.status(timeout_s=10.0)
        res = v.takeoff(1.0)
        if not res.get("ok"):
            raise RuntimeError(f"takeoff refused: {res}")
        until("HOLD", 120)
        v.trajectory(kind="figure8", ax_m=0.5, ay_m=0.5, period_s=period_s, z_m=-1.0)
        until("HOLD", 4 * 3.2 * period_s * 2 + 120)
        s1 = v.status(timeout_s=10.0)
        v.land()
        until("DISARMED", 120)
        out.update(before=s0["loop"], after=s1["loop"], t0=s0["t_s"], t1=s1["t_s"])
    except Exception as exc:  # noqa: BLE001 - reported per vehicle
        try:
            last = [e["reason"] for e in v.events(timeout_s=0.2)][-3:]
        except Exception:  # noqa: BLE001
            last = []
        out["error"] = f"{type(exc).__name__}: {exc} (events: {last})"


def one_run(layout: str, n: int, period_s: float, lockstep: bool, loop_set: str = "",
            physics: str = "fast", pin: bool = False, plant_spin_us: float | None = None,
            rt_priority: str = "auto", plant_rt_priority: str = "auto") -> dict:
    """One fleet flight; per-vehicle and per-run figures (``pin``: the plant on the first
    CPU, every service's loop thread on the last; ``plant_spin_us``: the lockstep plant's
    ``--lockstep-spin-us``, None for its default; ``plant_rt_priority``: its
    ``--rt-priority``)."""
    plant_args = ["--vehicles", str(n), "--quiet", f"--physics={physics}",
                  f"--rt-priority={plant_rt_priority}"] + \
        (["--lockstep"] if lockstep else []) + \
        ([f"--lockstep-spin-us={plant_spin_us:g}"] if plant_spin_us is not None else [])
    if pin:
        cpus = sorted(os.sched_getaffinity(0))
        plant_args += ["--cpu", str(cpus[0])]
        loop_set = ",".join(x for x in (loop_set, f"cpu={cpus[-1]}") if x)
    with tempfile.TemporaryDirectory() as tmp_s, PlantProcess(plant_args) as plant:
        tmp = Path(tmp_s)
        backends = [f"sim+udp://{h}:{p}" for h, p in plant.addresses]
        procs, eps = _start_services(layout, backends, tmp, lockstep, loop_set, rt_priority)
        try:
            names = [f"f{i:02d}" for i in range(n)]
            first = _open(names[0], eps, timeout_s=60)
            vs = [first] + [Vehicle(nm, session=first.session, timeout_s=10.0).open()
                            for nm in names[1:]]
            for v in vs:
                wait_for(lambda v=v: _running(v), 120, f"{v.vehicle} running")
            pids = [c for p in procs for c in _tree(p.pid)]
            c0 = sum(_cpu_s(p) for p in pids), _cpu_s(plant.proc.pid)
            w0 = time.monotonic()
            outs: list[dict] = [{} for _ in vs]
            threads = [threading.Thread(target=_fly, args=(v, period_s, o))
                       for v, o in zip(vs, outs, strict=True)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall = time.monotonic() - w0
            c1 = sum(_cpu_s(p) for p in pids), _cpu_s(plant.proc.pid)
            for v in reversed(vs):
                v.close()
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(60)
                except subprocess.TimeoutExpired:
                    p.kill()
        tracking = {}
        for f in (tmp / "flights").glob("*.flight"):
            tr = summarize(read_flight(f))["tracking"] or {}
            tracking[f.name.split("-")[0]] = tr.get("rms_xy_m")
    per = []
    for name, o in zip(names, outs, strict=True):
        if "error" in o:
            per.append({"vehicle": name, "error": o["error"]})
            continue
        b, a = o["before"], o["after"]
        ticks = a["ticks"] - b["ticks"]
        split_a, split_b = a.get("overrun_ms", {}), b.get("overrun_ms", {})
        per.append({"vehicle": name, "ticks": ticks,
                    "overrun_pct": 100.0 * (a["overruns"] - b["overruns"]) / max(1, ticks),
                    "overruns": a["overruns"] - b["overruns"],
                    # where the overruns' time went (bridge/flight/cputime.py)
                    "overruns_computing": a.get("overruns_computing", 0)
                    - b.get("overruns_computing", 0),
                    "overrun_ms": {k: round(split_a.get(k, 0.0) - split_b.get(k, 0.0), 1)
                                   for k in ("computing", "run_queue", "elsewhere")},
                    "compute_ms_p50": a["compute_ms"]["p50"],
                    "compute_ms_p99": a["compute_ms"]["p99"],
                    "latency_ms": a.get("latency_ms"),
                    "vehicle_s": o["t1"] - o["t0"],
                    "rms_xy_m": tracking.get(name)})
    return _row(layout, n, lockstep, per, wall, (c1[0] - c0[0], c1[1] - c0[1]))


def _row(layout: str, n: int, lockstep: bool, per: list[dict], wall: float | None,
         cpu_s: tuple[float, float] | None) -> dict:
    """A run's figures from its vehicles' (``per``: figures, or an ``error``), its wall
    time (s) and the services' and the plant's CPU over it (s); None when it never flew."""
    ok = [p for p in per if "error" not in p]
    worst = max(ok, key=lambda p: p["overrun_pct"], default=None)
    flew = wall is not None and cpu_s is not None
    return {"layout": layout, "n": n, "lockstep": lockstep,
            "wall_s": round(wall, 2) if flew else None,
            "service_cpu_pct": round(100 * cpu_s[0] / wall, 1) if flew else None,
            "plant_cpu_pct": round(100 * cpu_s[1] / wall, 1) if flew else None,
            "errors": [p for p in per if "error" in p],
            "worst_overrun_pct": worst["overrun_pct"] if worst else None,
            "worst_vehicle": worst["vehicle"] if worst else None,
            "worst_rms_xy_m": max((p["rms_xy_m"] or 0.0 for p in ok), default=None),
            "worst_latency_p99_ms": max((p["latency_ms"]["p99"] for p in ok
                                         if p["latency_ms"]), default=None),
            "compute_ms_p50": statistics.median(p["compute_ms_p50"] for p in ok) if ok
            else None,
            "speed_x": round(statistics.median(p["vehicle_s"] for p in ok) / wall, 2)
            if ok and flew else None,
            "vehicles": per}


def _failed_run(layout: str, n: int, lockstep: bool, error: str) -> dict:
    """A run whose fleet never flew: every vehicle's error, no figures."""
    return _row(layout, n, lockstep,
                [{"vehicle": f"f{i:02d}", "error": error[:300]} for i in range(n)], None, None)


def _open(name: str, eps: list[str], timeout_s: float) -> Vehicle:
    """A client session to every endpoint, retried while the services start listening."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            # peer mode: a client-mode session connects to one endpoint only, and the
            # one-process-per-vehicle layout has one endpoint per vehicle
            return Vehicle(name, connect=eps, timeout_s=10.0, mode="peer").open()
        except VehicleUnavailable:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _running(v: Vehicle) -> bool:
    try:
        return bool(v.status(timeout_s=2.0)["running"])
    except VehicleUnavailable:
        return False


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench fleet")
    ap.add_argument("--sizes", default="1,5,10,20")
    ap.add_argument("--layouts", default="shared,one,each")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--period", type=float, default=5.0,
                    help="figure-8 period (s); one loop is 2π periods")
    ap.add_argument("--lockstep", action="store_true")
    ap.add_argument("--loop-set", default="", metavar="K=V,…",
                    help="[loop] settings of every service (integers), e.g. "
                         "switch_interval_us=100")
    ap.add_argument("--physics", default="fast", choices=("fast", "compiled"),
                    help="the plant's physics (spider-hil plant --physics)")
    ap.add_argument("--pin", action="store_true",
                    help="the plant on the first CPU, every loop thread on the last "
                         "(spider-hil plant --cpu, loop.cpu)")
    ap.add_argument("--plant-spin-us", type=float, default=None, metavar="US",
                    help="the lockstep plant's --lockstep-spin-us (default: the plant's)")
    ap.add_argument("--rt-priority", default="auto",
                    help='every loop thread\'s loop.realtime_priority: "auto" (default, as the '
                         'shipped container configs: SCHED_FIFO 10 in real time), 0 or 1-99')
    ap.add_argument("--plant-rt-priority", default="auto",
                    help="the plant's --rt-priority (auto: SCHED_FIFO 10 in real time)")
    ap.add_argument("--plot", type=Path, default=None, metavar="PNG",
                    help="draw the curve (worst overruns and CPU against N, per layout)")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    layouts = args.layouts.split(",")
    rows: list[dict] = []
    for n in sizes:
        for _ in range(args.runs):
            for layout in layouts:
                try:
                    r = one_run(layout, n, args.period, args.lockstep, args.loop_set,
                                args.physics, args.pin, args.plant_spin_us, args.rt_priority,
                                args.plant_rt_priority)
                except (VehicleUnavailable, TimeoutError) as exc:
                    # the fleet never flew (its services did not answer the client: an
                    # overloaded machine): a failed run of the curve, not the end of it
                    r = _failed_run(layout, n, args.lockstep, f"{type(exc).__name__}: {exc}")
                rows.append(r)
                lat = r["worst_latency_p99_ms"]
                if r["errors"]:
                    print(f"{layout} N={n}: {len(r['errors'])} flights failed, first: "
                          f"{r['errors'][0]}", flush=True)
                if r["worst_overrun_pct"] is None:
                    continue
                print(f"{layout:6s} N={n:3d}: worst overruns {r['worst_overrun_pct']:.3f} % "
                      f"of ticks, worst rms xy {100 * (r['worst_rms_xy_m'] or 0):.2f} cm, "
                      f"worst latency p99 {lat} ms, compute p50 {r['compute_ms_p50']} ms, "
                      f"services {r['service_cpu_pct']} % / plant {r['plant_cpu_pct']} % "
                      f"of a core, {r['speed_x']}x real time, errors {len(r['errors'])}",
                      flush=True)
                worst = next((p for p in r["vehicles"] if p["vehicle"] == r["worst_vehicle"]),
                             None)
                if worst is not None and worst["overruns"] and not args.lockstep:
                    print(f"{'':6s}        the worst vehicle's {worst['overruns']} overruns: "
                          f"{worst['overruns_computing']} computing-bound; their ms "
                          f"{worst['overrun_ms']}", flush=True)
    summary = []
    for n in sizes:
        for layout in layouts:
            rs = [r for r in rows if r["n"] == n and r["layout"] == layout]
            med = {k: statistics.median(r[k] for r in rs if r[k] is not None)
                   for k in ("worst_overrun_pct", "worst_rms_xy_m", "service_cpu_pct",
                             "plant_cpu_pct", "speed_x", "worst_latency_p99_ms",
                             "compute_ms_p50")
                   if any(r[k] is not None for r in rs)}
            summary.append({"layout": layout, "n": n, "runs": len(rs),
                            "errors": sum(len(r["errors"]) for r in rs), **med})
            print(f"median of {len(rs)}: {layout} N={n}: {summary[-1]}", flush=True)
    if args.plot is not None:
        _plot(summary, layouts, args.plot)
    return {"runs": rows, "summary": summary}


def _plot(summary: list[dict], layouts: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    label = {"one": "one process, a thread per vehicle",
             "shared": "one process, one loop thread", "each": "one process per vehicle",
             "shared2": "two processes, one loop thread each",
             "split2": "one serve, loop.processes = 2", "split": "one serve, processes auto"}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    for layout in layouts:
        rs = [r for r in summary if r["layout"] == layout]
        ns = [r["n"] for r in rs]
        a1.plot(ns, [r.get("worst_overrun_pct", float("nan")) for r in rs], "o-",
                label=label.get(layout, layout))
        a2.plot(ns, [r.get("service_cpu_pct", float("nan")) for r in rs], "o-",
                label=label.get(layout, layout))
    a1.axhline(0.1, color="0.5", ls="--", lw=0.8)
    a1.set_xlabel("vehicles")
    a1.set_ylabel("worst vehicle's overruns (% of ticks)")
    a1.set_yscale("symlog", linthresh=0.01)
    a1.set_ylim(bottom=0)
    a2.set_xlabel("vehicles")
    a2.set_ylabel("service CPU (% of one core)")
    a1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
