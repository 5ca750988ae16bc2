"""``sim+udp://HOST:PORT[?lockstep=1&sign=KEYFILE]`` — the software plant, truth profile.

Speaks the plant's MAVLink 2 protocol (``docs/protocol.md``) through :mod:`spider_link`:
the plant sends ``ODOMETRY`` (full state, ``time_usec`` = plant time) every step and a
``HEARTBEAT`` at 1 Hz; we send ``HIL_ACTUATOR_CONTROLS`` (``controls[0..3] = ω²/ω_max²``,
``mode`` bit 128 armed, ``flags`` bit 0 lockstep, ``time_usec`` = plant time of the state the
command answers) and a ``HEARTBEAT`` at 1 Hz.

Lockstep: the plant owns the clock. A command for the newest state's time makes it step and
answer with the next state; :meth:`SimUdpBackend.wait` re-sends the last command when that
answer is late (``retransmit_s``), so a datagram lost in either direction never stalls the
run (the plant treats a repeated command as a duplicate and re-sends its newest state).

One controller per vehicle (docs/protocol.md, "Control authority"; shared with
``spider+udp`` in :class:`~bridge.backends.mavlink_udp.MavlinkUdpBackend`): while the plant
answers with control reports another controller owns it, and this backend sends no
actuator command at all, only a HEARTBEAT every 0.2 s; ``arm_allowed`` names the owner.

Query parameters: ``lockstep`` (``0``/``1``/``true``/``false``), ``sign`` (key file of 64 hex
characters; MAVLink 2 signing both ways), ``retransmit_ms`` (lockstep re-send interval,
default 20), ``spin_us`` (how long :meth:`SimUdpBackend.wait` busy-polls before sleeping in
``select``; default 1000 in lockstep, 0 otherwise). Anything else is an error.
"""

from __future__ import annotations

import math
import time
import urllib.parse

import numpy as np

from spider_hil.airframe import ROLLING_SPIDER, Airframe
from spider_hil.conventions import SAMPLE_TIME_S
from spider_link.scheduling import single_cpu

from .base import (
    BackendError,
    IdentityEstimator,
    LinkHealth,
    Observation,
    parse_query,
    query_flag,
    query_number,
    register_backend,
)
from .mavlink_udp import CONNECTED_TIMEOUT_S, MavlinkUdpBackend, RestartDetector

__all__ = ["SimUdpBackend"]


_KNOWN = {"lockstep", "sign", "retransmit_ms", "spin_us"}
_ZERO12 = (0.0,) * 12


class SimUdpBackend(MavlinkUdpBackend):
    """Link to the software plant over MAVLink/UDP (truth profile).

    Parameters
    ----------
    parts : urllib.parse.SplitResult
        The parsed URI (``sim+udp://HOST:PORT?...``).
    uri : str
        The URI text.
    omega_sq_max : float
        ω_max² (rad²/s²) for normalising commands.

    Raises
    ------
    BackendError
        Unknown or malformed query parameters (nothing is opened here).
    """

    def __init__(self, parts: urllib.parse.SplitResult, uri: str,
                 omega_sq_max: float = ROLLING_SPIDER.omega_sq_max):
        self.uri = uri
        self.host = parts.hostname or "127.0.0.1"
        self.port = int(parts.port or 0)
        self.period_s = SAMPLE_TIME_S
        self.key_path: str | None = None
        q = parse_query(parts, uri, _KNOWN)
        self.lockstep = query_flag(q, "lockstep", False, uri)
        if "sign" in q:
            if not q["sign"]:
                raise BackendError(f"backend URI {uri!r}: sign= needs a key file path")
            self.key_path = q["sign"]
        self._spin_from_uri = "spin_us" in q
        spin_us = 1000.0 if self.lockstep and not single_cpu() else 0.0
        self.spin_ns = int(query_number(q, "spin_us", spin_us, 0.0, 100_000.0, uri) * 1000)
        self.retransmit_s = query_number(q, "retransmit_ms", 20.0, 0.5, 1000.0, uri) * 1e-3
        # lockstep: read up to the first new state, not until the socket is empty. The
        # plant answers each command with one state, so emptying the socket would end
        # every read in an EAGAIN (a syscall and an exception, 5 % of a tick). Stale
        # datagrams ahead of it (re-sent states, a SYS_STATUS) are read through in the
        # same call: a backlog left for later passes grows with every lockstep re-send.
        # Real time drains the socket: a burst's newest state wins.
        self._lockstep_read = self.lockstep
        self._omega_sq_max = float(omega_sq_max)
        self._inv_omega_sq_max = 1.0 / self._omega_sq_max
        self._hac = None  # HIL_ACTUATOR_CONTROLS class, once the codec is loaded (open)
        self._lockstep_bit = 0
        self._armed_bit = 0
        self._link = None
        self._codec = None
        self._mav = None
        self._last_cmd = None  # the last HIL_ACTUATOR_CONTROLS payload values (re-sends)
        self._last_cmd_bytes = b""
        self._last_t_usec = -1  # newest observation handed out
        self._newest = None  # (t_usec, reset_counter, x, recv_ns) not yet handed out
        self._reset_counter: int | None = None
        self._last_rx_ns = 0
        self._last_hb_ns = 0
        self._send_ns = 0
        self._rtt_ema_ms: float | None = None
        self.retransmits = 0
        self.acks: list[tuple[int, int]] = []
        self.run_id = 0
        self._restart = RestartDetector()
        self._init_edge_counts()
        self._init_vehicle_status()

    # -- lifecycle -------------------------------------------------------------------------
    def open(self, timeout_s: float = 5.0) -> None:
        """Bind a UDP socket, greet the plant with a HEARTBEAT, wait for its first state.

        Raises
        ------
        BackendError
            Bad key file, socket error, or ``no plant answering at HOST:PORT within Ns``.
        """
        if self._link is not None:
            return
        self._open_link()
        mc = self._mc
        self._hac = mc.mavlink.MAVLink_hil_actuator_controls_message
        self._lockstep_bit = mc.LOCKSTEP_FLAG if self.lockstep else 0
        self._armed_bit = mc.ARMED_FLAG
        deadline = time.monotonic() + max(0.0, timeout_s)
        next_hb = 0.0
        while True:
            now = time.monotonic()
            if now >= next_hb:
                self._send_heartbeat()
                next_hb = now + 0.2
            self._drain(self._link.recv(min(0.05, max(0.0, deadline - now))))
            if self._newest is not None:
                self._check_mode(deadline)
                return
            if not self.in_control:
                return  # the plant is there, owned by another controller: observe it
            if time.monotonic() >= deadline:
                self.close()
                raise BackendError(f"no plant answering at {self.host}:{self.port} within "
                                   f"{timeout_s:g} s (is `spider-hil plant --bind "
                                   f"{self.host}:{self.port}` running"
                                   + (", with the same signing key" if self.key_path else "")
                                   + "?)")

    def _check_mode(self, deadline: float) -> None:
        """Refuse a plant whose clock mode differs from ours (its commands would all be
        rejected as ``mode_mismatch`` while its states look healthy)."""
        t_first = self._newest[0]
        seen = {t_first}
        end = min(deadline, time.monotonic() + (0.08 if self.lockstep else 0.3))
        while time.monotonic() < end:
            for data, addr in self._link.recv(0.01):
                if addr[1] != self.port:
                    continue
                for m in self._codec.decode(data):
                    if m.get_msgId() == self._mav.MAVLINK_MSG_ID_ODOMETRY:
                        seen.add(int(m.time_usec))
            if self.lockstep and max(seen) > t_first + 2 * int(self.period_s * 1e6):
                self.close()
                raise BackendError(f"the plant at {self.host}:{self.port} runs in real time "
                                   "but the URI asks for lockstep: drop ?lockstep=1 or start "
                                   "the plant with --lockstep")
            if not self.lockstep and len(seen) >= 3:
                return
        if not self.lockstep and len(seen) < 2:
            self.close()
            raise BackendError(f"the plant at {self.host}:{self.port} does not advance on its "
                               "own (lockstep plant?): add ?lockstep=1 to the backend URI")

    def readable_fd(self) -> int | None:
        """The link's socket: every state comes as a datagram on it (None while closed,
        or when the link impairs its traffic: then datagrams are held in the process)."""
        link = self._link
        if link is None or link.impairment is not None:
            return None
        return link.fileno()

    def share_cpu_with_plant(self) -> None:
        """The loop thread runs on the plant's CPU (``loop.cpu``): do not busy-poll for its
        answers, which would only take the CPU from it — unless the URI set ``spin_us``."""
        if not self._spin_from_uri:
            self.spin_ns = 0

    # -- receive ---------------------------------------------------------------------------
    def _restarted(self, t_usec: int, now_ns: int) -> bool:
        return self._restart.restarted(t_usec, self._last_t_usec, self._last_rx_ns, now_ns)

    def _odometry(self, x: np.ndarray, t: int, rc: int) -> None:
        now = time.monotonic_ns()
        restarted = 0 <= t <= self._last_t_usec and self._restarted(t, now)
        self._last_rx_ns = now
        new_run = self._reset_counter is not None and rc != self._reset_counter
        best = self._newest
        if restarted:
            # the notice first: a loop that sees the new run id finds it queued
            self._notices.append(
                f"vehicle restarted (plant time went back from {self._last_t_usec * 1e-6:.3f}"
                f" s to {t * 1e-6:.3f} s): new run {self.run_id + 1}")
            self.run_id += 1
            self._restart.reset()
            self._rtt_ema_ms = None
            self._last_cmd = None
            self._reset_counter = rc
            self._last_t_usec = -1
            self._newest = (t, rc, x, now)
        elif new_run:
            self._reset_counter = rc
            self._last_t_usec = -1
            self._newest = (t, rc, x, now)
        elif self._reset_counter is None:
            self._reset_counter = rc
            self._newest = (t, rc, x, now)
        elif t > self._last_t_usec and (best is None or t >= best[0]):
            self._newest = (t, rc, x, now)

    def _drain(self, datagrams) -> None:
        mav = self._mav
        mc = self._mc
        codec = self._codec
        odom_id = mav.MAVLINK_MSG_ID_ODOMETRY
        for data, addr in datagrams:
            if addr[1] != self.port:
                continue
            # the plant's usual datagram, one unsigned ODOMETRY: straight from its values
            v = codec.decode_values(data, odom_id)
            if v is not None:
                try:
                    x, t, rc = mc.odometry_values_to_x(v)
                except ValueError as exc:
                    self._reject("ODOMETRY", str(exc))
                    continue
                self._odometry(x, t, rc)
                continue
            now = time.monotonic_ns()
            for m in codec.decode(data):
                mid = m.get_msgId()
                if mid == odom_id:
                    try:
                        x = mc.odometry_to_x(m)
                    except ValueError as exc:
                        self._reject("ODOMETRY", str(exc))
                        continue
                    self._odometry(x, int(m.time_usec), int(m.reset_counter))
                elif self._vehicle_message(m, mid, now) and \
                        mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
                    self._last_rx_ns = now

    def loop_started(self) -> None:
        """The control loop runs from now: the RTT estimate starts afresh."""
        self._rtt_ema_ms = None

    def _take(self) -> Observation | None:
        n = self._newest
        if n is None:
            return None
        self._newest = None
        self._last_t_usec = n[0]
        if self._send_ns:
            rtt = (n[3] - self._send_ns) * 1e-6
            self._rtt_ema_ms = rtt if self._rtt_ema_ms is None else \
                0.95 * self._rtt_ema_ms + 0.05 * rtt
            self._send_ns = 0
        return Observation(t_s=n[0] * 1e-6, recv_ns=n[3], x=n[2])

    def poll(self) -> Observation | None:
        """The newest state since the last call, or None (never blocks)."""
        link = self._require()
        if self._lockstep_read:
            self._read_to_new_state(link)
        else:
            self._drain(link.recv_all())
        return self._take()

    def _read_to_new_state(self, link) -> None:
        """Lockstep: read one datagram at a time until a new state is in, the socket is
        empty, or ``recv_batch`` datagrams were read (the bound a drain has)."""
        for _ in range(link.recv_batch):
            got = link.recv_all(1)
            if not got:
                return
            self._drain(got)
            if self._newest is not None:
                return

    def wait(self, timeout_s: float) -> Observation | None:
        """Block up to ``timeout_s`` for a state newer than the last one handed out.

        Re-sends the last command (or a HEARTBEAT before the first command) every
        ``retransmit_s`` while waiting.
        """
        link = self._require()
        now = time.monotonic_ns()
        deadline = now + int(max(0.0, timeout_s) * 1e9)
        next_tx = now + int(self.retransmit_s * 1e9)
        # busy-poll first: the plant answers within a fraction of a millisecond, and sleeping
        # in select costs a (virtual) CPU wake-up each way, which dominates lockstep speed
        spin_end = min(deadline, now + self.spin_ns)
        read = self._read_to_new_state if self._lockstep_read else \
            (lambda lk: self._drain(lk.recv_all()))
        while time.monotonic_ns() < spin_end:
            read(link)
            obs = self._take()
            if obs is not None:
                return obs
        while True:
            read(link)
            obs = self._take()
            if obs is not None:
                return obs
            now = time.monotonic_ns()
            if now >= deadline:
                return None
            if now >= next_tx:
                if not self.in_control:
                    self._observe(link)
                elif self._last_cmd is not None:
                    # re-encode: a signed packet repeated byte for byte is a replay
                    link.send(self._codec.encode_payload(self._hac, self._last_cmd)
                              if self._codec.signing else self._last_cmd_bytes)
                    self.retransmits += 1
                else:
                    self._send_heartbeat()
                next_tx = now + int(self.retransmit_s * 1e9)
            self._drain(link.recv((min(deadline, next_tx) - now) * 1e-9))
            obs = self._take()
            if obs is not None:
                return obs

    # -- send ------------------------------------------------------------------------------
    def _send_heartbeat(self) -> None:
        mav = self._mav
        hb = self._mc.heartbeat(mav.MAV_TYPE_GCS, autopilot=mav.MAV_AUTOPILOT_INVALID)
        self._link.send(self._codec.encode(hb))
        self._last_hb_ns = time.monotonic_ns()

    def send(self, t_s: float, u_omega_sq: np.ndarray, armed: bool) -> None:
        """Send ``HIL_ACTUATOR_CONTROLS`` for plant time ``t_s``.

        Parameters
        ----------
        t_s : float
            Plant time (s) of the state this command answers.
        u_omega_sq : ndarray, shape (4,)
            ω² per rotor (rad²/s²); normalised by ω_max² and clipped to [0, 1].
        armed : bool
            False cuts the motors.
        """
        link = self._require()
        if not self.in_control:
            self._observe(link)  # another controller owns the vehicle: no command at all
            return
        if armed:
            inv = self._inv_omega_sq_max
            u0, u1, u2, u3 = u_omega_sq.tolist()
            u0, u1, u2, u3 = u0 * inv, u1 * inv, u2 * inv, u3 * inv
            # clip to [0, 1]; NaN → 0
            u0 = u0 if 0.0 <= u0 <= 1.0 else (1.0 if u0 > 1.0 else 0.0)
            u1 = u1 if 0.0 <= u1 <= 1.0 else (1.0 if u1 > 1.0 else 0.0)
            u2 = u2 if 0.0 <= u2 <= 1.0 else (1.0 if u2 > 1.0 else 0.0)
            u3 = u3 if 0.0 <= u3 <= 1.0 else (1.0 if u3 > 1.0 else 0.0)
        else:
            u0 = u1 = u2 = u3 = 0.0
        # HIL_ACTUATOR_CONTROLS in wire order: time_usec, flags, controls[16], mode
        vals = (int(round(t_s * 1e6)), self._lockstep_bit, u0, u1, u2, u3, *_ZERO12,
                self._armed_bit if armed else 0)
        data = self._codec.encode_payload(self._hac, vals)
        now = time.monotonic_ns()
        if now - self._last_hb_ns > 1_000_000_000:
            mav = self._mav
            hb = self._mc.heartbeat(mav.MAV_TYPE_GCS, armed=armed,
                                    autopilot=mav.MAV_AUTOPILOT_INVALID)
            data += self._codec.encode(hb)
            self._last_hb_ns = now
        self._last_cmd = vals
        self._last_cmd_bytes = data
        self._send_ns = now
        link.send(data)

    def reset(self, x0: np.ndarray | None = None, timeout_s: float = 2.0) -> None:
        """Restart the plant's run (``COMMAND_LONG`` reset) at rest at ``x0``'s pose.

        Raises
        ------
        BackendError
            The plant did not acknowledge within ``timeout_s``.
        """
        self._send_reset(x0, timeout_s, "plant")
        self._last_cmd = None

    # -- misc ------------------------------------------------------------------------------
    def arm_allowed(self) -> tuple[bool, str]:
        """May the vehicle arm now? ``(True, "")`` or ``(False, reason)``: not while another
        controller owns the plant, nor while it reports its motors cut."""
        why = self.control_refusal()
        if why:
            return False, why
        cut = self.vehicle_cut()
        if cut:
            return False, f"the plant reports its motors cut ({cut}): disarm to clear"
        return True, ""

    def make_estimator(self, airframe: Airframe = ROLLING_SPIDER) -> IdentityEstimator:
        """Truth link: the identity estimator (no model: ``airframe`` is not used)."""
        return IdentityEstimator()

    def health(self) -> LinkHealth:
        """Link counters, age of the newest datagram and an RTT estimate."""
        link = self._link
        st = self._codec.stats if self._codec is not None else None
        age = (time.monotonic_ns() - self._last_rx_ns) * 1e-9 if self._last_rx_ns else None
        return LinkHealth(
            connected=link is not None and age is not None and age <= CONNECTED_TIMEOUT_S,
            rx_packets=st.rx_packets if st else 0,
            tx_packets=st.tx_packets if st else 0,
            rx_dropped=st.dropped if st else 0,
            bad_signatures=st.bad_signature if st else 0,
            last_rx_age_s=(time.monotonic_ns() - self._last_rx_ns) * 1e-9
            if self._last_rx_ns else math.inf,
            rtt_ms=None if self._rtt_ema_ms is None else round(self._rtt_ema_ms, 4),
            loss_pct=None,
        )



@register_backend("sim+udp")
def _factory(parts: urllib.parse.SplitResult, uri: str) -> SimUdpBackend:
    return SimUdpBackend(parts, uri)
