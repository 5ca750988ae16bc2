"""The docs' examples do what the docs say (issue 14: a client written from the docs alone
found examples the default geofence refuses, and sizes and defaults that were off)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from bridge.flight.commands import parse_payload
from bridge.flight.config import SafetyConfig
from bridge.flight.supervisor import build_trajectory, check_reference
from spider_link import codec as mc

DOCS = Path(__file__).resolve().parent.parent / "docs"


def _json_lines(text: str) -> list[dict]:
    out = []
    for block in re.findall(r"```json\n(.*?)```", text, re.S):
        buf = ""
        for line in block.splitlines():
            buf += line
            try:
                out.append(json.loads(buf))
                buf = ""
            except ValueError:
                continue
    return out


def test_every_trajectory_example_is_accepted_from_a_hover_at_1_m():
    examples = [d for d in _json_lines((DOCS / "zenoh-api.md").read_text()) if "kind" in d
                and "ok" not in d]
    assert {d["kind"] for d in examples} >= {"step", "figure8", "helix", "lemniscate"}
    safety = SafetyConfig()
    for d in examples:
        cmd = parse_payload("trajectory", json.dumps(d))
        traj = build_trajectory(cmd, -1.0)
        check_reference(traj, safety, cmd.spec.kind)  # raises when refused
        start = traj.sample(np.array([0.0])).pos_m[0]
        assert np.linalg.norm(start - [0.0, 0.0, -1.0]) <= safety.max_join_distance_m, d


def test_documented_sizes_and_defaults_hold():
    text = (DOCS / "zenoh-api.md").read_text()
    # takeoff {} is 1 m, as documented
    assert parse_payload("takeoff", b"{}").altitude_m == 1.0 and "`{}` takes off to 1 m" in text
    # the documented state sample size range covers real samples
    lo, hi = (int(v) for v in re.search(r"JSON, (\d+)–(\d+) bytes", text).groups())
    # (measured in flight: 215–487 bytes; on the ground an all-zero state is the smallest)
    small = {"t": 0.0, "x": [0.0] * 12, "ref": [0.0] * 4, "u": [0.0] * 4, "mode": "HOLD",
             "seq": 4}
    big = {"t": 123456.789012, "x": [-1.2345678901234567e-05] * 12,
           "ref": [-1.2345678901234567] * 4, "u": [3533632.345678901] * 4,
           "mode": "TRACKING", "seq": 123456789}  # the longest numbers JSON gets
    from bridge.wire import to_json_bytes

    assert lo <= len(to_json_bytes(small)) <= lo + 10
    assert hi - 40 <= len(to_json_bytes(big)) <= hi
    assert "tick number" in text and "wall** time" in text


def test_heartbeat_does_not_claim_a_custom_mode():
    hb = mc.heartbeat(armed=True)
    assert hb.base_mode == mc.ARMED_FLAG  # no MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert mc.heartbeat(custom_mode=2).base_mode & mc.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


@pytest.mark.parametrize("signed", [False, True])
def test_mavlink1_frames_as_documented(signed):
    from pymavlink.dialects.v10 import common as m1

    buf = m1.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3).pack(m1.MAVLink(None, 1, 1))
    assert buf[0] == 0xFE
    c = mc.MavCodec(255, 190, bytes(32) if signed else None)
    got = c.decode(buf)
    if signed:
        assert got == [] and c.stats.unsigned_dropped == 1
    else:
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
    assert "0xFE" in (DOCS / "protocol.md").read_text()
