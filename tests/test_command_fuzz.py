"""A seeded fuzz of the Zenoh edge while hovering (issue 12): every ``cmd/<verb>``, the
``setpoint`` and ``mocap`` streams, ~3,000 payloads each invalid by construction
(:mod:`bench.fuzzing`), through a real ``spider-hil serve`` (real-time plant, real Zenoh on
loopback). Nothing is accepted, every query is answered, every refused stream input is
counted, the vehicle's mode and position do not move and the loop never faults. The loop's
timing against a quiet window of the same run is a performance figure with a goal: the full
10,000+ run, ``python -m bench fuzz``.
"""

from __future__ import annotations

import json
import time

import pytest
import stack
from test_zenoh_server import free_port, wait_until

from bench.fuzzing import KINDS, VALID, hostile_payloads, new_tally, send_payload
from bridge.api.client import CommandRejected, Vehicle
from bridge.flight.commands import CommandError, parse_mocap, parse_payload
from sim_backend.testing import PlantProcess

pytestmark = pytest.mark.timeout(300)

N_PAYLOADS = 3000
SEED = 12


def test_generator_makes_only_invalid_payloads_of_every_kind():
    """The oracle is the contract: each kind breaks it. (A payload surrounded by, or made
    of, non-JSON whitespace was accepted as an empty command before.)"""
    cases = hostile_payloads(SEED, 20000)
    assert {k for _, k, _ in cases} == set(KINDS) and {t for t, _, _ in cases} == set(VALID)
    for target, _kind, raw in cases:
        with pytest.raises(CommandError):
            parse_mocap(raw, 4096) if target == "mocap" else parse_payload(target, raw)
    for ws in ("\x0b", "\x1c", "\u2003", "\ufeff"):  # the reported one: not JSON, not {}
        with pytest.raises(CommandError, match="malformed JSON"):
            parse_payload("land", ws.encode())
    assert parse_payload("land", b" \t\r\n").model_dump() == {}  # JSON's own whitespace


@pytest.mark.realtime
def test_fuzz_while_hovering_nothing_acts_everything_answered(tmp_path):
    payloads = hostile_payloads(SEED, N_PAYLOADS)
    with PlantProcess(["--quiet"]) as plant:
        h, p = plant.addresses[0]
        zport = free_port()
        serve = stack.serve(tmp_path, stack.service_config(f"sim+udp://{h}:{p}", zport))
        try:
            # a client opened before the service listens fails its handshake: retry
            with stack.client_when_listening(zport, serve, tmp_path / "serve.log") as v:
                stack.wait_running(v, serve, tmp_path / "serve.log")
                wait_until(lambda: _arm(v), timeout_s=10, what="armed")
                assert v.takeoff(1.0)["ok"]
                v.wait_for_mode("HOLD", timeout_s=30)
                time.sleep(1.0)  # settle into the hover before measuring
                st0 = v.status()
                n_events0 = st0["zenoh"]["events_published"]
                tally = new_tally()
                for target, _kind, raw in payloads:
                    send_payload(v, target, raw, tally)
                # a put is fire and forget: the service counts the last ones after they
                # arrive, and a status query can overtake them; wait for the count (a put
                # lost for good fails the equality below, 10 s later)
                n_sp = sum(1 for t, _, _ in payloads if t == "setpoint")
                n_mc = sum(1 for t, _, _ in payloads if t == "mocap")

                def counted(s: dict) -> bool:
                    z = s["zenoh"]
                    return (s["setpoints"]["malformed"] >= n_sp
                            and z["mocap_rejected"] + z["rejected_oversize"] >= n_mc)

                st = v.status()
                deadline = time.monotonic() + 10.0
                while not counted(st) and time.monotonic() < deadline:
                    time.sleep(0.05)
                    st = v.status()
        finally:
            rc = stack.stop(serve)
        assert rc == 0, (tmp_path / "serve.log").read_text()
    n_cmd = sum(1 for t, _, _ in payloads if t not in ("setpoint", "mocap"))
    print(json.dumps({"tally": tally, "loop": st["loop"]}))
    assert tally["accepted"] == 0 and tally["unanswered"] == 0, tally
    assert tally["refused"] == n_cmd
    # every refused stream input counted (puts are fire and forget: count, not a reply)
    wait = st["setpoints"]
    assert wait["malformed"] == n_sp and wait["applied"] == 0, wait
    assert st["zenoh"]["mocap_rejected"] + st["zenoh"]["rejected_oversize"] >= n_mc
    assert st["zenoh"]["mocap"] == 0 and st["zenoh"]["mocap_ignored"] == 0
    # nothing moved: same mode, same place (2 cm: the hover's own noise is < 1 mm here)
    assert st["mode"] == "HOLD" and st["loop"]["faults"] == 0
    for a, b in zip(st["position_ned_m"], st0["position_ned_m"], strict=True):
        assert abs(a - b) < 0.02, (st["position_ned_m"], st0["position_ned_m"])
    # rejections were reported, not silent (the first of each run is an event)
    assert st["zenoh"]["events_published"] > n_events0


def _arm(v: Vehicle) -> bool:
    try:
        return v.arm()["ok"]
    except CommandRejected:
        return False


def test_mocap_quaternion_tolerance_is_the_link_s():
    """One unit-quaternion tolerance, 0.01 (spider_link.validate.QUAT_NORM_TOL), for a pose
    over Zenoh as over MAVLink: a norm of 1.005 passes, 1.02 is refused at the edge (it was
    let through to the backend's own check before)."""
    from spider_link.validate import QUAT_NORM_TOL, unit_quaternion

    assert QUAT_NORM_TOL == 0.01
    pose = {"t_s": 1.0, "pos_ned_m": [0.0, 0.0, -1.0]}
    assert parse_mocap({**pose, "q_wxyz": [1.005, 0, 0, 0]}).q_wxyz[0] == 1.005
    unit_quaternion([1.005, 0, 0, 0])  # the link agrees
    with pytest.raises(CommandError, match="unit quaternion"):
        parse_mocap({**pose, "q_wxyz": [1.02, 0, 0, 0]})
    with pytest.raises(ValueError):
        unit_quaternion([1.02, 0, 0, 0])
