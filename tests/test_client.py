"""Client conveniences: async twin, wait_for_mode, events, watch view, fly summary math."""

from __future__ import annotations

import asyncio
import io
import math

import pytest
from test_zenoh_server import served, wait_until  # noqa: F401  (fixture)

from bridge.cli import tracking_summary
from bridge.client import AsyncVehicle, CommandRejected, Vehicle
from bridge.watch import format_state, watch

pytestmark = pytest.mark.timeout(60)


def test_async_vehicle(served):  # noqa: F811
    svc, _server, ep = served

    async def fly() -> tuple[dict, dict]:
        async with AsyncVehicle("spider1", connect=ep, timeout_s=5.0) as v:
            st = await v.status()
            r = await v.arm()
            with pytest.raises(CommandRejected):
                await v.arm()
            return st, r

    st, r = asyncio.run(fly())
    assert st["mode"] == "DISARMED" and r["mode"] == "ARMED"
    assert svc.mode == "ARMED"


def test_wait_for_mode_times_out_with_last_mode(served):  # noqa: F811
    _svc, _server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        with pytest.raises(TimeoutError, match="HOLD not reached.*last mode DISARMED"):
            v.wait_for_mode("HOLD", timeout_s=0.6)
        assert v.wait_for_mode(("ARMED", "DISARMED"), timeout_s=5)["mode"] == "DISARMED"


def test_client_rejects_non_finite_locally(served):  # noqa: F811
    svc, _server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        with pytest.raises(ValueError, match="x_m must be finite"):
            v.goto(math.nan, 0, -1)
        with pytest.raises(ValueError):
            v.command("takeoff", {"altitude_m": math.inf})
    assert svc.submitted == []


def test_watch_plain_lines(served):  # noqa: F811
    svc, _server, ep = served
    out = io.StringIO()
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        seq = [0]

        def stop() -> bool:
            seq[0] += 1
            svc.telemetry.append({"t": 1.0 + seq[0], "x": [1.0, 2.0, -1.0] + [0.0] * 9,
                                  "ref": [1.0, 2.0, -1.5, 0.0], "u": [0.0] * 4,
                                  "mode": "HOLD", "seq": seq[0]})
            return "HOLD" in out.getvalue()

        assert watch([v], out=out, refresh_s=0.05, duration_s=20, plain=True, stop=stop) == 0
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("spider1")
    hold = [ln for ln in lines if "HOLD" in ln][0]
    assert "pos=( +1.00, +2.00, -1.00) m" in hold and "err= 0.50 m" in hold


def test_format_state_handles_missing():
    assert "waiting" in format_state("spider2", None)
    line = format_state("s", {"mode": "DISARMED", "t": None, "x": None, "ref": None},
                        last_event={"from": "ARMED", "to": "DISARMED", "reason": "disarm"})
    assert "DISARMED" in line and "n/a" in line and "ARMED→DISARMED: disarm" in line


def test_tracking_summary():
    states = [{"t": 0.1 * i, "x": [0.0, 0.0, -1.0], "ref": [0.3, 0.4, -1.0]} for i in range(11)]
    states.append({"t": 1.1, "x": None, "ref": None})  # ignored
    s = tracking_summary(states)
    assert s["samples"] == 11
    assert s["rms_error_m"] == pytest.approx(0.5)  # 3-4-5 triangle, exact to 1e-4 rounding
    assert s["rms_z_error_m"] == 0.0 and s["duration_s"] == pytest.approx(1.1)
    assert tracking_summary([]) == {"samples": 0}


def test_wait_for_mode_prefers_state_samples(served):  # noqa: F811
    svc, _server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        # no telemetry yet: the status reply answers
        assert "x" not in v.wait_for_mode("DISARMED", timeout_s=5)

        def publish():
            svc.telemetry.append({"t": 1.0, "x": [0.5] + [0.0] * 11, "ref": [0.0] * 4,
                                  "u": [0.0] * 4, "mode": "DISARMED", "seq": 1})
            return v.latest_state()

        wait_until(publish, what="telemetry")
        st = v.wait_for_mode("DISARMED", timeout_s=5)
        assert st["x"][0] == 0.5  # a state sample, so callers can read the pose
