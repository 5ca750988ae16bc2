"""Run every benchmark (``python -m bench [NAME ...]``); results to ``out/bench/*.json``.

Each module ``bench/bench_<name>.py`` defines ``main(argv: list[str]) -> dict`` that runs
the benchmark, prints a human summary and returns the figures recorded in
``docs/BENCHMARKS.md``. Timing goals live here, never in the test suite.
"""

from __future__ import annotations

import importlib
import json
import pathlib
import platform
import sys
import time

from bench.host import cpu_ref_us, cpu_times, steal_share


def main(argv: list[str]) -> int:
    here = pathlib.Path(__file__).resolve().parent
    names = [p.stem[len("bench_"):] for p in sorted(here.glob("bench_*.py"))]
    wanted = [a for a in argv if not a.startswith("-")] or names
    unknown = sorted(set(wanted) - set(names))
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)}; known: {', '.join(names)}")
        return 2
    out = pathlib.Path("out/bench")
    out.mkdir(parents=True, exist_ok=True)
    machine = {"python": platform.python_version(), "machine": platform.machine(),
               "processor": platform.processor(), "cpus": __import__("os").cpu_count(),
               "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    for name in wanted:
        print(f"== bench {name}", flush=True)
        mod = importlib.import_module(f"bench.bench_{name}")
        ref0, t0 = cpu_ref_us(), cpu_times()
        res = mod.main([a for a in argv if a.startswith("-")])
        steal = steal_share(t0, cpu_times())
        ref1 = cpu_ref_us()
        print(f"-- host during bench {name}: cpu_ref {ref0:.1f} → {ref1:.1f} µs (≈ 10 when the "
              "host is idle)" + ("" if steal is None else
                                 f", steal {steal * 100:.1f} % of CPU time"))
        (out / f"{name}.json").write_text(json.dumps(
            {"machine": machine, "steal_share": steal, "cpu_ref_us": [ref0, ref1],
             "result": res}, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
