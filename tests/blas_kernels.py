"""Run the numerics under several OpenBLAS kernels (docs/platform-notes.md, "OpenBLAS kernels").

OpenBLAS picks its kernel from the CPU when the process starts; ``OPENBLAS_CORETYPE``
forces one, read once per process. A solver that works with one kernel can fail with
another (issue 13: scipy's QZ reordering on preset step-1 with ``Haswell``), so the
numerics run again in subprocesses, one per kernel this CPU can execute.

Usage::

    python tests/blas_kernels.py pytest      # the numerics test files under each kernel
    python tests/blas_kernels.py worker OUT  # (internal) designs → OUT (JSON)

``make test`` runs the first; ``tests/test_blas_kernels.py`` uses the worker to compare the
designs of every kernel with each other.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: Kernels to try and the CPU flags each needs (``/proc/cpuinfo``; SSE3 is ``pni``).
KERNELS: dict[str, tuple[str, ...]] = {
    "Haswell": ("avx2", "fma"),
    "Sandybridge": ("avx",),
    "Prescott": ("pni",),
}

#: Test files that exercise the design, robustness and gain-table numerics.
NUMERICS_TESTS = ("tests/test_design.py", "tests/test_robustness.py",
                  "tests/test_gaintable.py", "tests/test_cli_design_gains.py")


def cpu_flags() -> set[str]:
    """The CPU's feature flags (empty off Linux)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def available_kernels() -> list[str]:
    """The kernels of :data:`KERNELS` this CPU can run (none off x86-64)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return []
    flags = cpu_flags()
    return [k for k, need in KERNELS.items() if all(f in flags for f in need)]


def kernel_env(kernel: str | None) -> dict[str, str]:
    """This process's environment with ``OPENBLAS_CORETYPE`` set (``None``: unchanged)."""
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    if kernel is not None:
        env["OPENBLAS_CORETYPE"] = kernel
    return env


def blas_architecture() -> str | None:
    """The kernel OpenBLAS reports for this process (threadpoolctl), or None."""
    import numpy  # noqa: F401  (loads numpy's OpenBLAS)
    import scipy.linalg  # noqa: F401  (and scipy's)
    from threadpoolctl import threadpool_info

    archs = {i.get("architecture") for i in threadpool_info()
             if i.get("internal_api") == "openblas"}
    archs.discard(None)
    return ",".join(sorted(archs)) if archs else None


def worker(out: Path) -> None:
    """Design every preset, cold designs at several yaws, one table build → JSON."""
    import numpy as np

    from spider_hil.design import design_tracking
    from spider_hil.gaintable import build_schedule, load_spec
    from spider_hil.presets import PRESETS
    from spider_hil.robustness import robustness

    res: dict = {"architecture": blas_architecture(),
                 "coretype": os.environ.get("OPENBLAS_CORETYPE"), "designs": {}}
    cases = [(name, p.yaw_rad, p) for name, p in PRESETS.items()]
    cases += [(f"{name}@{psi:g}", psi, PRESETS[name])
              for name in ("step-1", "schedule") for psi in (0.0, 1.9, math.pi, -2.5)]
    for label, psi, p in cases:
        d = design_tracking(psi, p.Q, p.R, position_ned_m=p.position_ned_m)
        rb = robustness(d)
        res["designs"][label] = {"K": d.K.tolist(), "delta1": rb.delta1,
                                 "delta2": rb.delta2, "residual": d.dare_residual,
                                 "newton_steps": d.newton_steps,
                                 "spectral_radius": rb.spectral_radius}
    sched = build_schedule(load_spec(ROOT / "gains" / "sched-pi12-vel.toml"))
    res["table"] = {"K": np.concatenate([sched.K1, sched.K2], axis=2).tolist(),
                    "delta1": np.asarray(sched.delta1).tolist(),
                    "delta2": np.asarray(sched.delta2).tolist()}
    out.write_text(json.dumps(res))


def run_pytest(extra: list[str]) -> int:
    """Run :data:`NUMERICS_TESTS` once per available kernel; first failure's code."""
    kernels = available_kernels()
    if not kernels:
        print("blas_kernels: no x86-64 OpenBLAS kernels to force on this CPU; "
              "the numerics ran once, with the default kernel")
        return 0
    for k in kernels:
        print(f"== numerics under OPENBLAS_CORETYPE={k}", flush=True)
        rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                              *NUMERICS_TESTS, *extra], cwd=ROOT, env=kernel_env(k))
        if rc != 0:
            print(f"blas_kernels: numerics FAILED under OPENBLAS_CORETYPE={k}")
            return rc
    return 0


if __name__ == "__main__":  # pragma: no cover
    if len(sys.argv) >= 2 and sys.argv[1] == "pytest":
        sys.exit(run_pytest(sys.argv[2:]))
    if len(sys.argv) == 3 and sys.argv[1] == "worker":
        worker(Path(sys.argv[2]))
        sys.exit(0)
    print(__doc__)
    sys.exit(2)
