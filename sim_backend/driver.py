"""A minimal lockstep client of the plant (tests, benchmarks, examples).

It follows the service-side rule of ``docs/protocol.md``: send the command for the newest
state's time, wait for a newer state, ignore repeats, re-send the same command on timeout.
The real client is ``bridge/backends/sim_udp.py``; this one is deliberately small.
"""

from __future__ import annotations

import time

import numpy as np

from spider_link import codec as C
from spider_link.codec import MavCodec, mavlink
from spider_link.netem import LinkImpairment
from spider_link.udp import UdpLink

__all__ = ["LockstepDriver", "DriverTimeout"]

_STATE_IDS = (mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU)


class DriverTimeout(TimeoutError):
    """The plant did not answer in time."""


class LockstepDriver:
    """Drive one plant vehicle in lockstep.

    Parameters
    ----------
    plant_addr : (host, port)
    signing_key : bytes, optional
    retry_s : float
        Re-send the last command when no newer state came for this long (s).
    impairment : LinkImpairment, optional
        Impair the driver's own link.
    lockstep : bool
        Value of the command's lockstep flag.

    Attributes
    ----------
    t_usec : int or None
        Time of the newest state.
    x : ndarray, shape (12,) or None
        Newest truth state (ODOMETRY from the vehicle's main or truth component).
    msgs : list
        All messages of the newest state datagram.
    """

    def __init__(self, plant_addr, signing_key: bytes | None = None, retry_s: float = 0.02,
                 impairment: LinkImpairment | None = None, lockstep: bool = True):
        self.link = UdpLink(("127.0.0.1", 0), remote=tuple(plant_addr), impairment=impairment)
        self.codec = MavCodec(C.SERVICE_SYSTEM_ID, C.SERVICE_COMPONENT_ID, signing_key)
        self.retry_s = float(retry_s)
        self.lockstep = lockstep
        self.t_usec: int | None = None
        self.x: np.ndarray | None = None
        self.msgs: list = []
        self.acks: list = []
        self.retries = 0
        self.repeats = 0

    def open(self) -> LockstepDriver:
        self.link.open()
        return self

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> LockstepDriver:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def _absorb(self, data: bytes) -> bool:
        """Take one datagram; True if it carried a state newer than the newest."""
        msgs = self.codec.decode(data)
        new = False
        for m in msgs:
            mid = m.get_msgId()
            if mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
                self.acks.append(m)
        states = [m for m in msgs if m.get_msgId() in _STATE_IDS]
        if states:
            t = int(states[0].time_usec)
            rc = getattr(states[0], "reset_counter", None)
            if self._force_accept and rc is not None and rc == self._stale_counter:
                # a state of the run before the reset, still in flight: not the new run's
                self.repeats += 1
                return False
            if rc is not None:
                self.reset_counter = rc
            if self.t_usec is None or t > self.t_usec or self._force_accept:
                self._force_accept = False
                self.t_usec = t
                self.msgs = msgs
                for m in msgs:
                    if m.get_msgId() == mavlink.MAVLINK_MSG_ID_ODOMETRY:
                        self.x = C.odometry_to_x(m)
                new = True
            else:
                self.repeats += 1
        return new

    _force_accept = False
    _stale_counter: int | None = None
    reset_counter: int | None = None

    def _wait_new(self, resend: bytes, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        next_retry = time.monotonic() + self.retry_s
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise DriverTimeout(f"no new state from the plant within {timeout_s} s "
                                    f"(newest t_usec={self.t_usec})")
            got = self.link.recv(max(0.0, min(next_retry, deadline) - now))
            new = False
            for data, _ in got:
                new = self._absorb(data) or new
            if new:
                return
            if time.monotonic() >= next_retry:
                self.retries += 1
                self.link.send(resend)
                next_retry = time.monotonic() + self.retry_s

    def handshake(self, timeout_s: float = 10.0) -> int:
        """Send HEARTBEATs until the plant answers with a state; return its ``t_usec``."""
        hb = self.codec.encode(C.heartbeat(mavlink.MAV_TYPE_GCS, False, mavlink.MAV_STATE_ACTIVE,
                                           mavlink.MAV_AUTOPILOT_INVALID))
        self.t_usec = None
        self._force_accept = True
        self.link.send(hb)
        self._wait_new(hb, timeout_s)
        return self.t_usec  # type: ignore[return-value]

    def step(self, u_norm4, armed: bool = True, timeout_s: float = 10.0) -> int:
        """Command the newest state's time; wait for the next state; return its ``t_usec``."""
        if self.t_usec is None:
            raise RuntimeError("call handshake() first")
        cmd = self.codec.encode(C.hil_actuator_controls(self.t_usec, u_norm4, armed,
                                                        self.lockstep))
        self.link.send(cmd)
        self._wait_new(cmd, timeout_s)
        return self.t_usec

    def reset(self, x_m=0.0, y_m=0.0, z_m=0.0, yaw_rad=0.0, timeout_s: float = 10.0) -> int:
        """Reset the plant to a pose; return the ``COMMAND_ACK`` result."""
        self.acks.clear()
        cmd = self.codec.encode(C.reset_command(x_m, y_m, z_m, yaw_rad))
        stale = self.reset_counter
        self.link.send(cmd)
        deadline = time.monotonic() + timeout_s
        next_retry = time.monotonic() + 0.2
        while not self.acks:
            if time.monotonic() >= deadline:
                raise DriverTimeout("no COMMAND_ACK for the reset")
            for data, _ in self.link.recv(0.02):
                self._absorb(data)
            if not self.acks and time.monotonic() >= next_retry:
                self.link.send(cmd)
                next_retry = time.monotonic() + 0.2
        if self.acks[-1].result == mavlink.MAV_RESULT_ACCEPTED:
            # The new run restarts at t = 0: accept its first state although its time is
            # older, but not a state of the old run still in flight (same reset_counter).
            self._force_accept, self._stale_counter = True, stale
            self._wait_new(self.codec.encode(C.heartbeat(mavlink.MAV_TYPE_GCS)), timeout_s)
        self._force_accept, self._stale_counter = False, None
        return int(self.acks[-1].result)
