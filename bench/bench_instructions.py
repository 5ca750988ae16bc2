"""Instructions per simulated step of the core hot paths, counted by valgrind's callgrind.

``python -m bench instructions [--quick] [--only=SUBSTRING]``. Wall-clock figures on this
shared VM move by 2× with the host (``cpu_ref``, steal); an instruction count does not:
the same program, inputs and environment give the same total, whatever else the machine
is doing. So this bench is
the yardstick for *changes* to the hot paths: a change that does not lower the count did
not make the code faster, whatever one lucky timing says.

Each workload runs twice under ``valgrind --tool=callgrind`` in a child Python (imports,
table load and set-up included), for a short and a long duration; the difference divided
by the difference in control steps is the cost of one step. BLAS threads and hash
randomisation are pinned (``OPENBLAS_NUM_THREADS=1``, ``PYTHONHASHSEED=0``) so the counts
repeat. Workloads: the batched simulator with 1,000 vehicles (1° table and exact
schedule, initial offsets + constant forces, as ``bench core``; numpy and numba engines —
the compiled kernel is loaded from numba's cache in both runs, so compiling cancels out)
and the single-vehicle figure-8 (both engines).

Without valgrind on the machine the bench says so and records nothing.
"""

from __future__ import annotations

import os
import pathlib
import re
import shutil
import subprocess
import sys

_ROOT = pathlib.Path(__file__).resolve().parent.parent

WORKLOADS = {
    # name: (kind, table, short duration s, long duration s); batch kinds name the engine
    "batch-1000[sched-1deg-vel,numpy]": ("batch-numpy", "sched-1deg-vel", 0.005, 0.5),
    "batch-1000[exact-vel,numpy]": ("batch-numpy", "exact-vel", 0.005, 0.5),
    "batch-1000[sched-1deg-vel,numba]": ("batch-numba", "sched-1deg-vel", 0.005, 0.5),
    "batch-1000[exact-vel,numba]": ("batch-numba", "exact-vel", 0.005, 0.5),
    "single[sched-1deg-vel,numpy]": ("single-numpy", "sched-1deg-vel", 0.005, 5.0),
    "single[sched-1deg-vel,numba]": ("single-numba", "sched-1deg-vel", 0.005, 5.0),
}
PERIOD_S = 0.005


def _run_workload(kind: str, table: str, duration_s: float) -> None:
    """The child: one simulation (the part callgrind counts twice)."""
    from bench.bench_core import batch_case
    from spider_hil.scenarios import load_schedule
    from spider_hil.sim import simulate, simulate_batch
    from spider_hil.trajectories import Figure8

    sched = load_schedule(table)
    f8 = Figure8()
    engine = kind.split("-", 1)[1]
    if kind.startswith("single"):
        simulate(sched, f8, duration_s, engine=engine)
        return
    x0, force = batch_case(f8, 1000)
    simulate_batch(sched, f8, duration_s, x0=x0, force_ned_n=force, engine=engine)


def _count(kind: str, table: str, duration_s: float) -> int:
    """Instructions callgrind counts for one child run."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONHASHSEED="0",
               PYTHONPATH=str(_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null",
           sys.executable, "-m", "bench.bench_instructions", "--child", kind, table,
           repr(duration_s)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=_ROOT,
                          timeout=1800, check=False)
    m = re.search(r"Collected\s*:\s*(\d+)", proc.stderr)
    if proc.returncode != 0 or m is None:
        raise RuntimeError(f"callgrind run failed ({proc.returncode}): {proc.stderr[-500:]}")
    return int(m.group(1))


def main(argv: list[str]) -> dict:
    if shutil.which("valgrind") is None:
        print("valgrind not found: no instruction counts (install Debian's valgrind)")
        return {"skipped": "valgrind not found"}
    quick = "--quick" in argv
    only = [a.split("=", 1)[1] for a in argv if a.startswith("--only=")]
    out: dict = {"tool": "valgrind --tool=callgrind", "env": "OPENBLAS_NUM_THREADS=1, "
                 "PYTHONHASHSEED=0"}
    from spider_hil.kernels import available, warm_up

    if available() and any(k.endswith("-numba") and (not only or any(o in n for o in only))
                           for n, (k, *_rest) in WORKLOADS.items()):
        # numba keys its cache by CPU, and valgrind's virtual CPU is another one: load (or
        # compile) the kernel once here and once under valgrind, outside any count
        warm_up("batch")
        warm_up("scalar")
        _count("batch-numba", "exact-vel", 0.005)
        _count("single-numba", "sched-1deg-vel", 0.005)
    for name, (kind, table, short_s, long_s) in WORKLOADS.items():
        if only and not any(o in name for o in only):
            continue
        if kind.endswith("-numba") and not available():
            print(f"  {name}: numba not installed (the 'fast' extra)")
            continue
        if quick:
            long_s = short_s + (long_s - short_s) / 5
        i0, i1 = _count(kind, table, short_s), _count(kind, table, long_s)
        steps = round(long_s / PERIOD_S) - round(short_s / PERIOD_S)
        per_step = (i1 - i0) / steps
        out[f"instructions_per_step[{name}]"] = per_step
        if kind.startswith("batch"):
            out[f"instructions_per_vehicle_step[{name}]"] = per_step / 1000
        print(f"  {name:32s} {per_step / 1e3:10.1f} k instructions a control step "
              f"({steps} steps counted)", flush=True)
    return out


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:2] == ["--child"]:
        _run_workload(sys.argv[2], sys.argv[3], float(sys.argv[4]))
    else:
        main(sys.argv[1:])
