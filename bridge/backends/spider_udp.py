"""``spider+udp://HOST:PORT`` — the real Rolling Spider's sensor-level link (or the plant's
``sensors`` profile, which speaks the same messages).

Inbound (MAVLink 2, common dialect, signed): ``HIGHRES_IMU`` every 5 ms (the clock of the
link), ``DISTANCE_SENSOR``, ``OPTICAL_FLOW_RAD`` (60 Hz), ``HEARTBEAT``; from the onboard
relay also ``SYS_STATUS`` (battery), ``SERVO_OUTPUT_RAW`` (the motor command as applied,
relay mode in ``port``) and ``TIMESYNC`` answers; optionally ``ATT_POS_MOCAP`` and, from the
plant with ``--emit-truth``, truth ``ODOMETRY`` (component 25, evaluation only). Outbound:
``HIL_ACTUATOR_CONTROLS`` (``controls[0..3] = ω²/ω_max²``, armed bit 128), ``HEARTBEAT``
(1 Hz) and ``TIMESYNC`` requests (round-trip time and clock offset).

The estimator (:meth:`SpiderUdpBackend.make_estimator`) is
:class:`spider_hil.estimation.SensorEstimator` behind :class:`SpiderEstimator`; an
observation carries the new sensor samples in ``sensors`` (a
:class:`spider_hil.samples.SensorFrame`, the estimator's input) and ``x = None``.

Link quality is measured all the time (:meth:`SpiderUdpBackend.link_stats`): RTT from
``TIMESYNC`` (median and p95 of the last 50; lockstep: command → next sample), loss from
gaps in the IMU sample times over the last second, stale (duplicate or out-of-order)
samples, bad signatures per second. :meth:`SpiderUdpBackend.arm_allowed` refuses to arm
when any of them is worse than its limit, when the vehicle is not level, when the
estimator is unhealthy or when the relay reports a cut.

Defined failsafes. The service's supervisor goes to FAILSAFE when the newest observation
is older than its link timeout; the backend uses that one path for every link failure.
While the link is distrusted — an unhealthy estimator for longer than
``estimator_grace_ms`` (sensor dropout), or a relay that reports a cut — samples still
reach the estimator (the landing flies on the best estimate) but carry
``Observation.link_trusted = False``, which the loop counts as no observation, so the
supervisor's FAILSAFE (land, then disarm) follows within its link timeout. A silent link
simply stops the observations. The onboard relay adds its own: no valid signed command for
50 ms → motors cut. Packets with a bad signature never act and never distrust the link
(only the loss of authentic data may start a failsafe): they are counted
(``health().bad_signatures``, ``link_stats()["bad_sig_per_s"]``), the first of a run is an
event, and more than ``max_bad_sig_per_s`` refuses *arming*.

Hostile input. Only datagrams from the vehicle's host:port reach the backend (connected
socket), none longer than a legal datagram is decoded, a drain reads at most
:data:`~bridge.backends.mavlink_udp.RECV_BATCH`; decoded values go through
:mod:`spider_link.validate` (finite, in the sensors' ranges, unit quaternions) and what
fails is dropped and counted per message type (``rejected``), never handed on.

Vehicle restarts (a battery swap). A new boot nonce in the relay's session challenge, or
sensor time going backwards — after a silence of 0.5 s, or for 5 increasing samples all
≥ 0.5 s older than the newest — starts a new run: time checks, link statistics and pending
samples of the old run are dropped, ``run_id`` increments (the loop then resets the
estimator and controller) and a notice becomes an event. ``health().connected`` is False
while nothing arrived for 0.5 s.

Query parameters (all optional except signing):

``sign=KEYFILE``        signing key (64 hex characters); signing is on by default
``unsigned=1``          allow an unsigned link (refused without it)
``lockstep=0|1``        the plant's lockstep mode (sensors profile); the drone is real time
``retransmit_ms``       lockstep re-send interval (20)
``sensor_delay_ms``     age of a sample at its stamp (5: the one-sample delay, docs/drone.md)
``max_rtt_ms``          arming limit on the RTT p95 of the last 50 answers, judged from 20 on (30)
``max_loss_pct``        arming limit on IMU loss over 1 s (5)
``max_age_ms``          arming limit on the age of the newest sample (100)
``max_bad_sig_per_s``   bad signatures per second above which arming is refused (20)
``estimator_grace_ms``  unhealthy estimator for this long distrusts the link (200)
``require_rtt=0|1``     refuse to arm until 20 RTT answers are in (1)
``mocap=none|truth``    ``truth``: emulate motion capture from the plant's truth (sim only)
``mocap_hz``            emulated mocap rate (100); ``mocap_noise_m`` (0.001); ``seed`` (0)
``truth=0|1``           put the plant's truth state into ``sensors.truth`` (evaluation)
``timesync_hz``         TIMESYNC request rate (2; 100 until 50 answers after the loop starts)
``watchdog_ms``         the vehicle's command watchdog, as the relay is built or started
                        (``--cmd-timeout-ms``; 100): a stall of the service's loop longer
                        than this means the vehicle has cut its motors
"""

from __future__ import annotations

import collections
import math
import time
import urllib.parse
import weakref

import numpy as np

from spider_hil.airframe import ROLLING_SPIDER, Airframe
from spider_hil.conventions import SAMPLE_TIME_S, euler_to_q_wxyz
from spider_hil.metrics import nearest_rank
from spider_hil.samples import FlowSample, ImuSample, MocapPose, SensorFrame, SonarSample
from spider_link import validate
from spider_link.udp import is_loopback

from .base import (
    BackendError,
    LinkHealth,
    Observation,
    parse_query,
    query_flag,
    query_number,
    register_backend,
)
from .mavlink_udp import CONNECTED_TIMEOUT_S, MavlinkUdpBackend, RestartDetector

__all__ = ["SpiderUdpBackend", "SpiderEstimator", "RELAY_MODES", "RELAY_CUT_REASONS"]

#: SERVO_OUTPUT_RAW.port & 3 / HEARTBEAT custom_mode & 3 of the onboard relay; bit 6 of
#: either: the relay is locked (no session yet, docs/relay-session.md).
RELAY_STATUS_LOCKED = 0x40
RELAY_MODES = {0: "DISARMED", 1: "ARMED", 2: "CUT"}
#: Relay cut-reason bits (``port >> 2``, ``custom_mode >> 8``), firmware/src/relay.h.
RELAY_CUT_REASONS = {1: "link timeout", 2: "not level at arming", 4: "max flight time",
                     8: "horizontal acceleration"}
#: Arming judges the RTT p95 only over at least this many answers: a 95th percentile of
#: fewer samples is their largest, so one slow answer (a host busy when the loop starts)
#: would refuse arming until it ages out of the window. With 20, the nearest-rank p95 is
#: the second largest and one outlier in twenty does not set it.
RTT_MIN_SAMPLES = 20
#: Answers the RTT window holds (its p95 is judged over what it holds).
RTT_WINDOW = 50
#: TIMESYNC rate while the window fills after the loop starts (the whole window, 50
#: answers, in 0.5 s: arming is judged from 20 on, and two slow answers of a host busy at
#: the start set a p95 of twenty but not of forty), and how long that burst may last when
#: the vehicle does not answer.
RTT_BURST_HZ = 100.0
RTT_BURST_S = 2.0

_NUM = {  # name: (default, lo, hi)
    "retransmit_ms": (20.0, 0.5, 1000.0),
    "sensor_delay_ms": (5.0, 0.0, 100.0),
    "max_rtt_ms": (30.0, 0.1, 10000.0),
    "max_loss_pct": (5.0, 0.0, 100.0),
    "max_age_ms": (100.0, 1.0, 10000.0),
    "max_bad_sig_per_s": (20.0, 0.0, 1e6),
    "estimator_grace_ms": (200.0, 0.0, 60000.0),
    "mocap_hz": (100.0, 1.0, 200.0),
    "mocap_noise_m": (0.001, 0.0, 1.0),
    "timesync_hz": (2.0, 0.0, 50.0),
    "seed": (0.0, 0.0, 2**31),
    "max_tilt_arm_deg": (10.0, 0.0, 90.0),
    "watchdog_ms": (100.0, 10.0, 10000.0),
}

_FLAGS = {"unsigned": False, "lockstep": False, "require_rtt": True, "truth": False}
_KNOWN = set(_NUM) | set(_FLAGS) | {"sign", "mocap"}


class SpiderEstimator:
    """The backend's estimator: :class:`~spider_hil.estimation.SensorEstimator` adapted to
    the ``Estimator`` protocol of :mod:`bridge.backends.base` (reads ``obs.sensors``)."""

    def __init__(self, params=None, af=ROLLING_SPIDER, period_s: float = SAMPLE_TIME_S):
        from spider_hil.estimation import SensorEstimator

        self.inner = SensorEstimator(params, af, period_s)

    def reset(self, x0: np.ndarray | None = None) -> None:
        self.inner.reset(x0)

    def update(self, obs: Observation, u_prev: np.ndarray) -> np.ndarray:
        return self.inner.update_sensors(obs.t_s, obs.sensors, u_prev)

    def health(self) -> dict:
        return self.inner.health()


class SpiderUdpBackend(MavlinkUdpBackend):
    """Sensor-level MAVLink/UDP link to the Rolling Spider's onboard relay (or the plant's
    ``sensors`` profile). See the module docstring for the URI and the failsafes.

    Raises
    ------
    BackendError
        Malformed URI, unknown parameters, or signing neither configured nor waived.
    """

    #: motion capture: the Zenoh ``mocap`` stream (:meth:`feed_mocap`) or ``mocap=truth``
    mocap_input = True

    def __init__(self, parts: urllib.parse.SplitResult, uri: str,
                 omega_sq_max: float = ROLLING_SPIDER.omega_sq_max):
        self.run_id = 0
        self.vehicle_nonce: int | None = None
        self.uri = uri
        self.host = parts.hostname or "127.0.0.1"
        self.port = int(parts.port or 0)
        self.period_s = SAMPLE_TIME_S
        q = parse_query(parts, uri, _KNOWN)
        self.opts: dict[str, float] = {
            name: query_number(q, name, default, lo, hi, uri)
            for name, (default, lo, hi) in _NUM.items()}
        flags = {k: query_flag(q, k, d, uri) for k, d in _FLAGS.items()}
        self.lockstep = flags["lockstep"]
        self.require_rtt = flags["require_rtt"]
        self.pass_truth = flags["truth"]
        self.key_path = q.get("sign")
        if self.key_path == "":
            raise BackendError(f"backend URI {uri!r}: sign= needs a key file path")
        if self.key_path is None and not flags["unsigned"]:
            raise BackendError(f"backend URI {uri!r}: signing is required: add "
                               "?sign=KEYFILE (or ?unsigned=1 to fly an unsigned link, "
                               "never on the real drone)")
        if self.key_path is not None and flags["unsigned"]:
            raise BackendError(f"backend URI {uri!r}: sign= and unsigned=1 exclude each other")
        self.mocap_source = q.get("mocap", "none")
        if self.mocap_source not in ("none", "truth"):
            raise BackendError(f"backend URI {uri!r}: mocap must be none or truth")
        if self.mocap_source == "truth" and not is_loopback(self.host):
            raise BackendError(f"backend URI {uri!r}: mocap=truth emulates motion capture "
                               "from the software plant's truth; loopback only")
        self.retransmit_s = self.opts["retransmit_ms"] * 1e-3
        self.watchdog_s = self.opts["watchdog_ms"] * 1e-3
        self._delay_s = self.opts["sensor_delay_ms"] * 1e-3
        self._omega_sq_max = float(omega_sq_max)
        self._link = None
        self._codec = None
        self._u_norm = np.zeros(4)
        self._rng = np.random.default_rng(int(self.opts["seed"]))
        self._mocap_every_us = int(round(1e6 / self.opts["mocap_hz"]))
        self._estimator_ref = None
        self._clear_session()
        self._clear()

    def _clear(self) -> None:
        self._pending = SensorFrame()
        self._ext_mocap: MocapPose | None = None
        self._pending_t_usec: int | None = None
        self._pending_recv_ns = 0
        self._newest_imu_usec = -1
        self._imu_times: collections.deque = collections.deque(maxlen=400)
        self._rtts_ms: collections.deque = collections.deque(maxlen=RTT_WINDOW)
        self._bad_sig_marks: collections.deque = collections.deque(maxlen=64)
        self._clock_offset_ms: float | None = None
        self._last_rx_ns = 0
        self._last_hb_ns = 0
        self._next_ts_ns = 0
        self._send_ns = 0
        self._last_cmd = None
        self._last_mocap_us = -10**12
        self._unhealthy_since_ns: int | None = None
        self._last_acc: np.ndarray | None = None
        self.truth: np.ndarray | None = None
        self.relay_mode: str | None = None
        self.relay_locked = False
        self.relay_cut: list[str] = []
        self.relay_motors: tuple | None = None
        self.rx_imu = 0
        self.stale = 0
        self.retransmits = 0
        self.acks: list[tuple[int, int]] = []
        self.distrust_reason = ""
        self._restart = RestartDetector()
        self._burst_until_ns = 0
        self._rtt_floor_ns = 0
        self._nonce_of_new_run = False

    def _clear_session(self) -> None:
        """What outlives a vehicle restart: the edge's counts, the codec's bad-signature
        count seen, and our TIMESYNC requests (their answers stay ours across runs)."""
        self._init_edge_counts()
        self._init_vehicle_status()
        self._last_bad = 0
        self._bad_sig_noted = False
        self.challenges_answered = 0
        self._ts_sent: collections.deque = collections.deque(maxlen=256)

    # -- lifecycle -------------------------------------------------------------------------
    def open(self, timeout_s: float = 5.0) -> None:
        """Bind, greet the vehicle (HEARTBEAT, TIMESYNC), wait for its first IMU sample.

        Raises
        ------
        BackendError
            Bad key file, socket error, or no vehicle answering in time.
        """
        if self._link is not None:
            return
        self._open_link()
        self._clear_session()  # a new codec: its counts start at 0
        self._clear()
        deadline = time.monotonic() + max(0.0, timeout_s)
        next_hb = 0.0
        while True:
            now = time.monotonic()
            if now >= next_hb:
                self._send_heartbeat(False)
                self._send_timesync()
                next_hb = now + 0.2
            self._drain(self._link.recv(min(0.05, max(0.0, deadline - now))))
            if self._pending_t_usec is not None or not self.in_control:
                return  # its first sample; or it is there, owned by another controller
            if time.monotonic() >= deadline:
                self.close()
                raise BackendError(
                    f"no vehicle answering at {self.host}:{self.port} within {timeout_s:g} s "
                    "(relay running / `spider-hil plant --profile sensors` running"
                    + (", same signing key" if self.key_path else "") + "?)")

    # -- receive ---------------------------------------------------------------------------
    def _drain(self, datagrams) -> None:
        for data, addr in datagrams:
            if addr[1] != self.port:
                continue
            now = time.monotonic_ns()
            for m in self._codec.decode(data):
                try:
                    self._on_message(m, now)
                except (ValueError, TypeError, OverflowError) as exc:
                    # values that fail the edge checks (validate.py): never reach the
                    # estimator; the message is dropped and counted
                    self._reject(m.get_type(), str(exc))
        bad = self._codec.stats.bad_signature
        if bad != self._last_bad:
            self._bad_sig_marks.append((time.monotonic_ns(), bad - self._last_bad))
            if self._last_bad == 0 or not self._bad_sig_noted:
                self._bad_sig_noted = True
                self._notices.append(f"link: {bad - self._last_bad} packet(s) with a bad "
                                     "signature dropped (counted in "
                                     "status.link.bad_signatures; they never act)")
            self._last_bad = bad

    def _on_message(self, m, now: int) -> None:
        mav = self._mav
        if m.get_srcSystem() == self._own_sys and m.get_srcComponent() == self._own_comp:
            # our own identity reflected back (the key is the same both ways): never act
            raise ValueError("packet carries the service's own identity (reflected)")
        mid = m.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_HIGHRES_IMU:
            self._on_imu(m, now)
        elif mid == mav.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            ok = m.signal_quality != 1 and m.min_distance <= m.current_distance \
                <= m.max_distance
            self._pending.sonar = SonarSample(
                t_s=m.time_boot_ms * 1e-3 - self._delay_s,
                distance_m=m.current_distance * 0.01 if ok else -1.0,
                min_m=m.min_distance * 0.01, max_m=m.max_distance * 0.01)
        elif mid == mav.MAVLINK_MSG_ID_OPTICAL_FLOW_RAD:
            validate.check_flow(m.integration_time_us,
                                (m.integrated_x, m.integrated_y),
                                (m.integrated_xgyro, m.integrated_ygyro))
            self._pending.flow = FlowSample(
                t_s=m.time_usec * 1e-6 - self._delay_s,
                integration_s=m.integration_time_us * 1e-6,
                flow_xy_rad=(m.integrated_x, m.integrated_y),
                gyro_xy_rad=(m.integrated_xgyro, m.integrated_ygyro),
                quality=m.quality)
        elif mid == mav.MAVLINK_MSG_ID_ATT_POS_MOCAP:
            pos, q = validate.check_pose((m.x, m.y, m.z), m.q)
            self._pending.mocap = MocapPose(m.time_usec * 1e-6, pos, q)
        elif mid == mav.MAVLINK_MSG_ID_ODOMETRY and \
                m.get_srcComponent() == self._mc.TRUTH_COMPONENT_ID:
            self._on_truth(m)
        elif mid == mav.MAVLINK_MSG_ID_TIMESYNC:
            ours = m.ts1 in self._ts_sent  # an answer to us (the plant's tc1 is 0 at t = 0)
            if m.tc1 == 0 and m.ts1 > 0 and not ours:
                # the vehicle's request: the relay's per-boot session challenge (ts1 = its
                # boot nonce, docs/relay-session.md). Answer as the timesync protocol says
                # (tc1 = our clock, ts1 echoed), signed: that unlocks the relay.
                self._link.send(self._codec.encode(
                    mav.MAVLink_timesync_message(max(1, now), int(m.ts1))))
                self.challenges_answered += 1
                nonce = int(m.ts1)
                if self._nonce_of_new_run:
                    # the first nonce after a restart detected another way (time going
                    # back) belongs to that same new run: not a second restart
                    self._nonce_of_new_run = False
                elif self.vehicle_nonce is not None and nonce != self.vehicle_nonce:
                    self.vehicle_nonce = nonce
                    self._new_run("new boot nonce from the relay")
                    self._nonce_of_new_run = False
                self.vehicle_nonce = nonce
            elif ours and m.ts1 >= self._rtt_floor_ns:
                rtt_ns = now - m.ts1
                if 0 <= rtt_ns < 10_000_000_000:
                    self._rtts_ms.append(rtt_ns * 1e-6)
                    self._clock_offset_ms = (m.tc1 - (m.ts1 + now) / 2) * 1e-6
        elif self._vehicle_message(m, mid, now):
            if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
                self._last_rx_ns = now
        elif mid == mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            self.relay_mode = RELAY_MODES.get(m.port & 3, "?")
            bits = (m.port >> 2) & 0x0F
            self.relay_cut = [v for b, v in RELAY_CUT_REASONS.items() if bits & b]
            self.relay_locked = bool(m.port & RELAY_STATUS_LOCKED)
            self.relay_motors = (m.servo1_raw, m.servo2_raw, m.servo3_raw,
                                 m.servo4_raw)

    def _on_imu(self, m, now: int) -> None:
        t = int(m.time_usec)
        acc, gyro, alt = validate.check_imu(
            (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro),
            m.pressure_alt if m.fields_updated & 0x0800 else None)
        if t <= self._newest_imu_usec:
            if self._restarted(t, now):
                self._new_run(f"sensor time went back from {self._newest_imu_usec * 1e-6:.3f}"
                              f" s to {t * 1e-6:.3f} s")
            else:
                self.stale += 1  # duplicate or out of order: never used
                return
        self._newest_imu_usec = t
        self.rx_imu += 1
        self._imu_times.append(t)
        self._last_rx_ns = now
        self._last_acc = np.array(acc)
        self._pending.imu = ImuSample(t * 1e-6 - self._delay_s, acc, gyro, alt)
        self._pending_t_usec = t
        self._pending_recv_ns = now
        if self._send_ns and self.lockstep:
            self._rtts_ms.append((now - self._send_ns) * 1e-6)
            self._send_ns = 0

    def _restarted(self, t_usec: int, now_ns: int) -> bool:
        return self._restart.restarted(t_usec, self._newest_imu_usec, self._last_rx_ns, now_ns)

    def _new_run(self, why: str) -> None:
        """The vehicle restarted (battery swap): forget everything of the old run."""
        self._clear()  # per-run state only (_clear_session's outlives it)
        self._start_rtt_burst(time.monotonic_ns())  # the RTT window is empty again
        # the notice first: a loop that sees the new run id finds it queued
        self._notices.append(f"vehicle restarted ({why}): new run {self.run_id + 1}; time "
                             "checks, link statistics and the estimator start afresh")
        self.run_id += 1
        self._nonce_of_new_run = True

    def _on_truth(self, m) -> None:
        try:
            x = self._mc.odometry_to_x(m)
        except ValueError:
            return
        t_us = int(m.time_usec)
        self.truth = x
        if self.pass_truth:
            self._pending.truth = x
        if self.mocap_source == "truth" and t_us - self._last_mocap_us >= \
                self._mocap_every_us - 100:
            self._last_mocap_us = t_us
            n = self.opts["mocap_noise_m"]
            pos = x[0:3] + (self._rng.normal(0.0, n, 3) if n > 0 else 0.0)
            self._pending.mocap = MocapPose(t_us * 1e-6, pos, euler_to_q_wxyz(x[3], x[4], x[5]))

    def feed_mocap(self, t_s: float, pos_ned_m, q_wxyz) -> None:
        """Hand an external motion-capture pose (e.g. from Zenoh ``spider/<v>/mocap``) to the
        next observation: vehicle time ``t_s`` (s), NED position (m), ``q = [w, x, y, z]``.

        Safe to call from another thread (a subscriber callback): the newest pose is kept
        in one attribute that the loop thread picks up (one assignment, atomic).

        Raises
        ------
        ValueError
            Non-finite values, a position beyond ±1000 m or a non-unit quaternion
            (:mod:`spider_link.validate`); nothing is kept.
        """
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError("mocap t_s must be finite")
        pos, q = validate.check_pose(pos_ned_m, q_wxyz)
        self._ext_mocap = MocapPose(t, pos, q)

    def _take(self) -> Observation | None:
        t = self._pending_t_usec
        if t is None:
            return None
        sensors = self._pending
        self._pending = SensorFrame()
        self._pending_t_usec = None
        ext, self._ext_mocap = self._ext_mocap, None
        if ext is not None:
            sensors.mocap = ext
        recv = self._pending_recv_ns
        reason = self._distrust(recv)
        self.distrust_reason = reason
        return Observation(t_s=t * 1e-6, recv_ns=recv, x=None, sensors=sensors,
                           link_trusted=not reason)

    def _distrust(self, now_ns: int) -> str:
        """Why the link is not trusted now ('' when it is)."""
        # Bad signatures are not a reason: forged packets never act, and only the loss of
        # authentic data may start a failsafe (a forger must not be able to land us).
        if self.relay_mode == "CUT":
            return "relay cut the motors: " + (", ".join(self.relay_cut) or "?")
        est = self._estimator_ref() if self._estimator_ref is not None else None
        if est is not None and self.rx_imu % 10 == 0:
            h = est.health()
            if h.get("ok", True):
                self._unhealthy_since_ns = None
            elif self._unhealthy_since_ns is None:
                self._unhealthy_since_ns = now_ns
        if self._unhealthy_since_ns is not None and \
                now_ns - self._unhealthy_since_ns > self.opts["estimator_grace_ms"] * 1e6:
            h = est.health() if est is not None else {}
            return f"estimator unhealthy: {h.get('reason', '?')}"
        return ""

    def poll(self) -> Observation | None:
        """The newest sensor sample (with everything new since the last call), or None."""
        link = self._require()
        self._drain(link.recv_all())
        self._periodic()
        return self._take()

    def wait(self, timeout_s: float) -> Observation | None:
        """Lockstep: block up to ``timeout_s`` for the next sample, re-sending the last
        command every ``retransmit_s``; real time: the same, without re-sends."""
        link = self._require()
        deadline = time.monotonic_ns() + int(max(0.0, timeout_s) * 1e9)
        next_tx = time.monotonic_ns() + int(self.retransmit_s * 1e9)
        while True:
            self._drain(link.recv_all())
            obs = self._take()
            if obs is not None:
                return obs
            now = time.monotonic_ns()
            if now >= deadline:
                return None
            if now >= next_tx and self.lockstep:
                if not self.in_control:
                    self._observe(link)
                elif self._last_cmd is not None:
                    link.send(self._codec.encode(self._last_cmd))
                    self.retransmits += 1
                else:
                    self._send_heartbeat(False)
                next_tx = now + int(self.retransmit_s * 1e9)
            elif now >= next_tx:
                next_tx = now + int(self.retransmit_s * 1e9)
            self._drain(link.recv((min(deadline, next_tx) - now) * 1e-9))
            obs = self._take()
            if obs is not None:
                return obs

    # -- send ------------------------------------------------------------------------------
    def _send_heartbeat(self, armed: bool) -> None:
        mav = self._mav
        hb = self._mc.heartbeat(mav.MAV_TYPE_GCS, armed=armed,
                                autopilot=mav.MAV_AUTOPILOT_INVALID)
        self._link.send(self._codec.encode(hb))
        self._last_hb_ns = time.monotonic_ns()

    def _send_timesync(self) -> None:
        now = time.monotonic_ns()
        self._link.send(self._codec.encode(self._mav.MAVLink_timesync_message(0, now)))
        self._ts_sent.append(now)

    def _start_rtt_burst(self, now_ns: int) -> None:
        """Ask for TIMESYNC at ``RTT_BURST_HZ`` from ``now_ns`` until the (emptied) RTT
        window is full (``RTT_WINDOW`` answers), for at most ``RTT_BURST_S``."""
        self._burst_until_ns = now_ns + int(RTT_BURST_S * 1e9)

    def _periodic(self) -> None:
        hz = self.opts["timesync_hz"]
        now = time.monotonic_ns()
        if hz > 0 and now < self._burst_until_ns and len(self._rtts_ms) < RTT_WINDOW:
            hz = max(hz, RTT_BURST_HZ)
        if hz > 0 and now >= self._next_ts_ns:
            self._send_timesync()
            self._next_ts_ns = now + int(1e9 / hz)

    def send(self, t_s: float, u_omega_sq: np.ndarray, armed: bool) -> None:
        """Send ``HIL_ACTUATOR_CONTROLS`` (ω² / ω_max², clipped to [0, 1]) for sample time
        ``t_s``; ``armed`` False cuts the motors. Adds a HEARTBEAT once a second."""
        link = self._require()
        if not self.in_control:
            self._observe(link)  # another controller owns the vehicle: no command at all
            self._periodic()
            return
        un = self._u_norm
        np.divide(u_omega_sq, self._omega_sq_max, out=un)
        np.clip(un, 0.0, 1.0, out=un)
        finite = bool(np.all(np.isfinite(un)))
        if not armed or not finite:
            un[:] = 0.0
            armed = armed and finite
        msg = self._mc.hil_actuator_controls(int(round(t_s * 1e6)), un, armed, self.lockstep)
        data = self._codec.encode(msg)
        now = time.monotonic_ns()
        if now - self._last_hb_ns > 1_000_000_000:
            mav = self._mav
            data += self._codec.encode(self._mc.heartbeat(
                mav.MAV_TYPE_GCS, armed=armed, autopilot=mav.MAV_AUTOPILOT_INVALID))
            self._last_hb_ns = now
        self._last_cmd = msg
        self._send_ns = now
        link.send(data)
        if not self.lockstep:
            self._periodic()

    def reset(self, x0: np.ndarray | None = None, timeout_s: float = 2.0) -> None:
        """Restart the software plant's run at ``x0``'s pose (plant only: the real drone
        has no reset and answers nothing, which raises).

        Raises
        ------
        BackendError
            No (or a refusing) acknowledgement within ``timeout_s``.
        """
        self._send_reset(x0, timeout_s, "vehicle", " (the real drone has no reset)")
        self._last_cmd = None
        self._newest_imu_usec = -1
        self._imu_times.clear()

    # -- estimator, link quality, arming -----------------------------------------------
    def loop_started(self) -> None:
        """The control loop runs from now: measure the link afresh.

        What was measured before (during the service's start-up, while nobody drained the
        socket) is not the link's quality: the RTT window is emptied and TIMESYNC goes out
        at ``RTT_BURST_HZ`` until the window is full (for at most ``RTT_BURST_S``), so
        arming is judged from ``RTT_MIN_SAMPLES`` answers, about 0.3 s after the loop
        starts, and a p95 set by two slow first answers is outvoted by 0.5 s.
        """
        self._rtts_ms.clear()
        now = time.monotonic_ns()
        # answers to requests sent before (start-up) or in the loop's first 100 ms (its
        # warm-up ticks) are not the link's round trip
        self._rtt_floor_ns = now + 100_000_000
        self._start_rtt_burst(now)
        self._next_ts_ns = now + 100_000_000

    def pop_notices(self) -> list[str]:
        """Link notices since the last call (first bad signature / rejected message of a
        run, vehicle restarts), for the service's event stream."""
        if self._bad_sig_marks and \
                time.monotonic_ns() - self._bad_sig_marks[-1][0] > 1_000_000_000:
            self._bad_sig_noted = False  # the next one starts a new run of them
        return super().pop_notices()

    def make_estimator(self, airframe: Airframe = ROLLING_SPIDER) -> SpiderEstimator:
        """A fresh sensor-level estimator of ``airframe`` (the gain table's: thrust per ω²
        over mass, the torques and inertia of its motion model); the backend watches its
        health (failsafes)."""
        est = SpiderEstimator(af=airframe, period_s=self.period_s)
        self._estimator_ref = weakref.ref(est)
        return est

    def link_stats(self) -> dict:
        """Measured link quality.

        Returns
        -------
        dict
            ``rtt_ms`` (median), ``rtt_p95_ms`` (nearest rank), ``rtt_max_ms``,
            ``rtt_samples`` (of the last 50 answers), ``clock_offset_ms``
            (vehicle − host, TIMESYNC), ``loss_pct`` (IMU over the last second),
            ``last_rx_age_s``, ``stale`` (duplicate/out-of-order samples), ``bad_sig_per_s``,
            ``rx_imu``, ``battery_v``, ``relay_mode``, ``relay_locked``, ``challenges_answered``
            (session challenges of the relay answered), ``relay_cut``, ``distrust``.
        """
        now = time.monotonic_ns()
        r = sorted(self._rtts_ms)
        loss = None
        ts = [t for t in self._imu_times if t > self._newest_imu_usec - 1_000_000]
        if len(ts) >= 10:
            expected = (ts[-1] - ts[0]) / (self.period_s * 1e6) + 1
            loss = max(0.0, 100.0 * (1.0 - len(ts) / expected))
        bad = sum(n for t, n in self._bad_sig_marks if now - t < 1_000_000_000)
        return {
            "rtt_ms": r[len(r) // 2] if r else None,
            "rtt_p95_ms": nearest_rank(r, 0.95),
            "rtt_max_ms": r[-1] if r else None,
            "rtt_samples": len(r),
            "clock_offset_ms": self._clock_offset_ms,
            "loss_pct": loss,
            "last_rx_age_s": (now - self._last_rx_ns) * 1e-9 if self._last_rx_ns else None,
            "stale": self.stale, "bad_sig_per_s": bad, "rx_imu": self.rx_imu,
            "battery_v": self.vehicle.battery_v, "relay_mode": self.relay_mode,
            "relay_locked": self.relay_locked, "challenges_answered": self.challenges_answered,
            "relay_cut": list(self.relay_cut), "distrust": self.distrust_reason,
        }

    def vehicle_cut(self) -> str | None:
        """The relay (or the plant) reports its motors cut: why, or None."""
        if self.relay_mode == "CUT":
            return ", ".join(self.relay_cut) or "reason not reported"
        return super().vehicle_cut()

    def arm_allowed(self) -> tuple[bool, str]:
        """May the vehicle arm now? ``(True, "")`` or ``(False, reason)``."""
        if self._link is None:
            return False, "link not open"
        why = self.control_refusal()
        if why:
            return False, why
        s = self.link_stats()
        o = self.opts
        if s["last_rx_age_s"] is None or s["last_rx_age_s"] * 1e3 > o["max_age_ms"]:
            return False, f"no sensor data for {o['max_age_ms']:g} ms"
        if s["loss_pct"] is None:
            return False, "loss not measured yet (fewer than 10 samples in the last second)"
        if s["loss_pct"] > o["max_loss_pct"]:
            return False, f"loss {s['loss_pct']:.1f} % > {o['max_loss_pct']:g} %"
        # the vehicle's own state first: it says more than a measurement in progress
        if self.relay_mode == "CUT":
            return False, ("relay cut the motors (" + ", ".join(self.relay_cut)
                           + "): send a disarmed command to clear")
        if self.relay_locked:
            return False, ("relay locked: no session yet (its signed TIMESYNC challenge not "
                           "answered; docs/relay-session.md)")
        if s["rtt_p95_ms"] is None:
            if self.require_rtt:
                return False, ("RTT not measured (the vehicle does not answer TIMESYNC; "
                               "require_rtt=0 to waive on the software plant)")
        elif s["rtt_samples"] < RTT_MIN_SAMPLES:
            if self.require_rtt:
                return False, (f"RTT being measured ({s['rtt_samples']} of "
                               f"{RTT_MIN_SAMPLES} answers)")
        elif s["rtt_p95_ms"] > o["max_rtt_ms"]:
            return False, f"RTT p95 {s['rtt_p95_ms']:.1f} ms > {o['max_rtt_ms']:g} ms"
        if s["bad_sig_per_s"] > o["max_bad_sig_per_s"]:
            return False, f"bad-signature flood ({s['bad_sig_per_s']}/s)"
        if self._last_acc is not None:
            a = self._last_acc
            n = float(np.linalg.norm(a))
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, -a[2] / n)))) if n > 0 else 180
            if tilt > o["max_tilt_arm_deg"] * 1.5:  # noisy single sample: generous
                return False, f"not level ({tilt:.0f}° > {o['max_tilt_arm_deg']:g}°)"
        est = self._estimator_ref() if self._estimator_ref is not None else None
        if est is not None:
            h = est.health()
            if not h.get("ok", True):
                return False, f"estimator unhealthy: {h.get('reason')}"
        return True, ""

    def health(self) -> LinkHealth:
        """Link counters, age of the newest sample, RTT and loss."""
        st = self._codec.stats if self._codec is not None else None
        s = self.link_stats() if self._codec is not None else {}
        age = s.get("last_rx_age_s")
        return LinkHealth(
            connected=self._link is not None and not self.distrust_reason and age is not None
            and age <= CONNECTED_TIMEOUT_S,
            rx_packets=st.rx_packets if st else 0,
            tx_packets=st.tx_packets if st else 0,
            rx_dropped=st.dropped if st else 0,
            bad_signatures=st.bad_signature if st else 0,
            last_rx_age_s=math.inf if age is None else age,
            rtt_ms=s.get("rtt_ms"),
            loss_pct=s.get("loss_pct"),
        )



@register_backend("spider+udp")
def _factory(parts: urllib.parse.SplitResult, uri: str) -> SpiderUdpBackend:
    return SpiderUdpBackend(parts, uri)
