"""The same designs on every OpenBLAS kernel (issue 13; docs/platform-notes.md, "OpenBLAS kernels").

Each kernel runs in its own subprocess (``OPENBLAS_CORETYPE`` is read at process start):
every preset, cold designs at four more yaws and a whole table build must design, and
agree with each other — gains to 1e-8 of the gain's largest entry, δ1/δ2 to 1e-6.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import blas_kernels
import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
KERNELS = blas_kernels.available_kernels()


def _run(kernel: str | None, tmp_path: Path) -> dict:
    out = tmp_path / f"designs-{kernel or 'default'}.json"
    proc = subprocess.run([sys.executable, str(HERE / "blas_kernels.py"), "worker", str(out)],
                          env=blas_kernels.kernel_env(kernel), capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, f"kernel {kernel}: {proc.stderr[-2000:]}"
    return json.loads(out.read_text())


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(a)))


@pytest.fixture(scope="module")
def per_kernel(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kernels")
    runs = {k: _run(k, tmp) for k in KERNELS}
    runs["default"] = _run(None, tmp)
    return runs


def test_this_cpu_offers_kernels_to_compare():
    # Every x86-64 CPU runs Prescott's SSE3 kernel; the comparison needs ≥ 2 kernels.
    import platform

    if platform.machine().lower() in ("x86_64", "amd64"):
        assert "Prescott" in KERNELS and len(KERNELS) >= 2, KERNELS
    else:
        assert KERNELS == []


# What OpenBLAS reports when forced: scipy-openblas builds no separate Prescott kernel and
# runs its SSE3 request on the Katmai (SSE) code, which is still another kernel.
REPORTED = {"Haswell": {"haswell"}, "Sandybridge": {"sandybridge"},
            "Prescott": {"prescott", "katmai"}}


def test_each_subprocess_really_ran_its_kernel(per_kernel):
    archs = []
    for k in KERNELS:
        arch = per_kernel[k]["architecture"]
        assert arch is not None and arch.lower() in REPORTED[k], (k, arch)
        archs.append(arch)
    assert len(set(archs)) == len(KERNELS)  # really different kernels


def test_every_design_solves_and_agrees_across_kernels(per_kernel):
    ref = per_kernel["default"]
    for k, run in per_kernel.items():
        assert run["designs"].keys() == ref["designs"].keys()
        for label, d in run["designs"].items():
            r = ref["designs"][label]
            # Residual at roundoff and a stable loop on every kernel.
            assert d["residual"] < 1e-12, (k, label, d["residual"])
            assert d["spectral_radius"] < 1.0, (k, label)
            # Gains to 1e-8 of the gain's scale (measured ≤ 2e-12), δ to 1e-6 (≤ 3e-14).
            assert _rel(r["K"], d["K"]) < 1e-8, (k, label, _rel(r["K"], d["K"]))
            assert abs(d["delta1"] - r["delta1"]) < 1e-6, (k, label)
            assert abs(d["delta2"] - r["delta2"]) < 1e-6, (k, label)


def test_table_build_agrees_across_kernels(per_kernel):
    ref = per_kernel["default"]["table"]
    for k, run in per_kernel.items():
        t = run["table"]
        for i, (ka, kb) in enumerate(zip(ref["K"], t["K"], strict=True)):
            assert _rel(ka, kb) < 1e-8, (k, i)
        assert np.max(np.abs(np.subtract(ref["delta1"], t["delta1"]))) < 1e-6, k
        assert np.max(np.abs(np.subtract(ref["delta2"], t["delta2"]))) < 1e-6, k
