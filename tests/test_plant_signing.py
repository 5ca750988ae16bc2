"""The plant with MAVLink 2 signing (subprocess): unsigned, wrongly signed and forged
future-timestamp packets are dropped and counted; the legitimate peer is never locked out."""

from __future__ import annotations

import signal
import struct

import numpy as np
import pytest

from sim_backend.driver import DriverTimeout, LockstepDriver
from sim_backend.testing import PlantProcess
from spider_hil.airframe import ROLLING_SPIDER as AF
from spider_link import codec as C
from spider_link.codec import MavCodec
from spider_link.keys import write_key

pytestmark = pytest.mark.timeout(120)
HOVER = AF.hover_omega_sq / AF.omega_sq_max


def test_signing_end_to_end(tmp_path):
    keyfile = tmp_path / "link.key"
    key = write_key(keyfile)
    with PlantProcess(["--lockstep", "--sign", str(keyfile)]) as p:
        addr = p.addresses[0]
        # unsigned peer: no answer at all
        with LockstepDriver(addr) as d:
            with pytest.raises(DriverTimeout):
                d.handshake(timeout_s=0.3)
        # wrong key: no answer
        with LockstepDriver(addr, signing_key=bytes(range(32))) as d:
            with pytest.raises(DriverTimeout):
                d.handshake(timeout_s=0.3)
        with LockstepDriver(addr, signing_key=key) as good:
            assert good.handshake() == 0
            assert all(m.get_signed() for m in good.msgs)  # the plant signs its replies
            good.step([HOVER] * 4)
            # an attacker (no key) sends a command with a far-future signing timestamp
            forger = MavCodec(C.SERVICE_SYSTEM_ID, C.SERVICE_COMPONENT_ID, bytes(32 * [9]))
            pkt = bytearray(forger.encode(C.hil_actuator_controls(good.t_usec, [1.0] * 4,
                                                                  True, True)))
            pkt[-12:-6] = struct.pack("<IH", 0xFFFFFFFF, 0xFFFF)
            good.link.send(bytes(pkt))
            # ... and replays a genuine old packet of ours
            replay = good.codec.encode(C.heartbeat())
            good.link.send(replay)
            good.link.send(replay)
            x_before = good.x.copy()
            t_before = good.t_usec
            # the legitimate peer carries on; the forged full-thrust command did nothing
            for _ in range(20):
                good.step([HOVER] * 4)
            assert good.t_usec == t_before + 20 * 5000
            np.testing.assert_allclose(good.x[:3], x_before[:3], atol=1e-6)
        stats = p.stop(signal.SIGINT)  # Ctrl-C: a clean exit with final stats
    assert stats["returncode"] == 0
    assert stats["unsigned"] >= 1
    assert stats["badsig"] >= 2  # wrong key + forged
    assert stats["replayed"] >= 1
    assert stats["steps"] == 21
