"""``spider-hil netem`` as a real proxy process between a driver and the plant."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from sim_backend.driver import LockstepDriver
from sim_backend.testing import PlantProcess
from spider_hil.airframe import ROLLING_SPIDER as AF
from spider_hil.model import plant_step

pytestmark = pytest.mark.timeout(120)
HOVER = AF.hover_omega_sq / AF.omega_sq_max


def test_netem_proxy_lockstep_survives_loss_and_duplication():
    with PlantProcess(["--lockstep", "--resend-timeout-ms", "10"]) as plant:
        h, port = plant.addresses[0]
        proc = subprocess.Popen(
            [sys.executable, "-m", "spider_hil", "netem", "--listen", "127.0.0.1:0",
             "--target", f"{h}:{port}", "--drop", "5", "--dup", "5", "--jitter-ms", "0.5",
             "--spec", "down.corrupt=3", "--seed", "2"],
            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        lines: list[str] = []
        got = threading.Event()

        def reader():
            for ln in proc.stderr:
                lines.append(ln)
                if "netem listening" in ln:
                    got.set()
            got.set()

        th = threading.Thread(target=reader, daemon=True)
        th.start()
        try:
            assert got.wait(30), lines
            m = re.search(r"netem listening ([\d.]+):(\d+)", "".join(lines))
            assert m, lines
            with LockstepDriver((m.group(1), int(m.group(2))), retry_s=0.01) as d:
                d.handshake()
                u = (HOVER * 1.05 * np.ones(4)).astype(np.float32)
                x = np.zeros(12)
                for k in range(200):
                    assert d.step(u) == (k + 1) * 5000
                    x, _ = plant_step(x, u.astype(float) * AF.omega_sq_max, 0.005, AF)
                # float32 wire: 2e-6 absolute (state tolerance)
                np.testing.assert_allclose(d.x, x, atol=2e-6, rtol=1e-6)
                assert d.retries > 0
        finally:
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(20)
            th.join(10)
        assert rc == 0
        final = [ln for ln in lines if "netem final" in ln]
        assert final and "'dropped': 0," not in final[-1].split("'down'")[0]
        stats = plant.stop()
    assert stats["steps"] == 200
