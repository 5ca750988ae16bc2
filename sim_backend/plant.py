"""The software plant: N simulated Rolling Spiders, each on its own UDP port, speaking the
spider-hil MAVLink protocol (``docs/protocol.md``) in lockstep or in real time.

- :class:`PlantConfig` — every option, SI units, frozen and validated;
- :class:`Vehicle` — physics, sensors and protocol state of one vehicle (no sockets): feed
  it datagrams with :meth:`Vehicle.handle`, step it with :meth:`Vehicle.step`;
- :class:`Plant` — the sockets and the loop (:meth:`Plant.serve_forever`), usable
  in-process (tests) and from ``spider-hil plant``.
"""

from __future__ import annotations

import array
import ctypes
import dataclasses
import math
import select
import threading
import time
from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from spider_hil.airframe import ROLLING_SPIDER, Airframe
from spider_link import codec as C
from spider_link import control as K
from spider_link.codec import MavCodec, mavlink
from spider_link.netem import LinkImpairment, parse_fault_spec
from spider_link.udp import UdpLink

from .battery import Battery
from .physics import make_physics
from .sensors import SensorModel, SensorParams

_ODOMETRY = mavlink.MAVLink_odometry_message
_HAC_ID = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_HEARTBEAT = mavlink.MAVLink_heartbeat_message
_HB_BASE = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

__all__ = ["PlantConfig", "Vehicle", "VehicleStats", "Plant"]


class PlantConfig(BaseModel):
    """Everything the plant can be told (SI units).

    Attributes
    ----------
    host : str
        Bind address.
    port : int
        UDP port of vehicle 0; vehicle *i* binds ``port + i`` (0: each picks a free port).
    vehicles : int
        Number of independent vehicles.
    lockstep : bool
        Plant-owned clock, step on command (else real time at ``1/period_s``).
    profile : {"truth", "sensors"}
        What the plant sends each step.
    emit_truth : bool
        With the sensors profile, also send the truth ODOMETRY from component 25.
    seed : int
        Seed of all noise, gusts and fault injection.
    faults : str
        Fault spec (``spider_link.netem.parse_fault_spec``, ``rx.``/``tx.`` prefixes).
    airframe : Airframe
        Physics parameters of every vehicle (motor lag: ``airframe.motor_tau_s``), unless
        ``vehicle_airframes`` gives one per vehicle.
    vehicle_airframes : tuple of Airframe
        Empty (default): every vehicle flies ``airframe``; else exactly ``vehicles`` of them,
        vehicle *i* flying the *i*-th (:meth:`airframe_of`).
    wind_ned_n : tuple of 3 float
        Constant disturbance force (N, NED).
    gust_sigma_n : float
        Std of the Gauss–Markov gust force per NED axis (N); 0 = none.
    gust_tau_s : float
        Gust correlation time (s).
    period_s : float
        Step T (s).
    substeps : int
        RK4 sub-steps per step.
    physics : {"fast", "compiled", "reference"}
        Scalar fast path, the same with its RK4 compiled (numba; a step in a few µs, for
        fleets and fast lockstep), or :func:`spider_hil.model.plant_step` itself.
    resend_timeout_s : float
        Lockstep: re-send the newest state after this long without a valid message (looked
        at every quarter of it: at most a quarter late).
    watchdog_s : float
        Real time: cut the motors (latched, ``CUT_LINK_TIMEOUT``) when the newest command
        is older than this while they run.
    battery_minutes : float
        Hover endurance of the battery from full to empty (min, plant time;
        :class:`sim_backend.battery.Battery`); 0 = an ideal battery that never runs down.
    owner_release_s : float
        Release the owner after this long without a valid packet from it (s, wall clock;
        ``spider_link.control.OWNER_RELEASE_S``), once its motors are not running; in
        lockstep its motors are cut then (``CUT_LINK_TIMEOUT``) and it is released.
    report_min_interval_s : float
        At most one control report per this interval per vehicle (s).
    heartbeat_period_s, stats_period_s : float
        Own HEARTBEAT and stats-line periods (s).
    spin_s : float
        Real time: busy-wait this long before each deadline (s).
    lockstep_spin_s : float
        Lockstep: after answering, busy-poll the sockets this long for the next command
        before sleeping in ``select`` (s), only while the peer has been answering within that
        window (a paced or silent peer costs no CPU). Two processes on two CPUs that both
        busy-poll trade a datagram in ~10 µs; one that sleeps costs a (virtual) CPU wake-up
        per datagram. Use 0 when the plant shares its CPU with the service's loop
        (``--cpu``): spinning there only takes the CPU from the peer.
    max_catchup_steps : int
        Real time: at most this many missed steps are run back to back; beyond, the clock
        re-anchors (counted ``skipped``).
    initial_pose : tuple of 4 float
        ``(x, y, z, yaw)`` at start (m NED, rad); ``z = 0`` landed.
    sensors : SensorParams
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    host: str = "127.0.0.1"
    port: int = Field(14560, ge=0, le=65535)
    vehicles: int = Field(1, ge=1, le=1000)
    lockstep: bool = False
    profile: Literal["truth", "sensors"] = "truth"
    emit_truth: bool = False
    seed: int = 0
    faults: str = ""
    airframe: Airframe = ROLLING_SPIDER
    vehicle_airframes: tuple[Airframe, ...] = ()
    wind_ned_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_sigma_n: float = Field(0.0, ge=0)
    gust_tau_s: float = Field(1.0, gt=0)
    period_s: float = Field(0.005, gt=0, le=1.0)
    substeps: int = Field(1, ge=1, le=100)
    physics: Literal["fast", "compiled", "reference"] = "fast"
    resend_timeout_s: float = Field(0.020, gt=0, le=10.0)
    watchdog_s: float = Field(0.100, gt=0, le=10.0)
    battery_minutes: float = Field(8.0, ge=0, le=1e6)
    owner_release_s: float = Field(K.OWNER_RELEASE_S, gt=0)
    report_min_interval_s: float = Field(K.REPORT_MIN_INTERVAL_S, ge=0)
    heartbeat_period_s: float = Field(1.0, gt=0)
    stats_period_s: float = Field(1.0, gt=0)
    spin_s: float = Field(0.0002, ge=0, le=0.005)
    lockstep_spin_s: float = Field(0.002, ge=0, le=0.05)
    max_catchup_steps: int = Field(20, ge=1)
    initial_pose: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    sensors: SensorParams = SensorParams()

    @field_validator("faults")
    @classmethod
    def _check_faults(cls, v: str) -> str:
        parse_fault_spec(v, ("rx", "tx"))
        return v

    @field_validator("initial_pose")
    @classmethod
    def _check_pose(cls, v):
        if v[2] > 0.0:
            raise ValueError("initial z must be <= 0 (NED: the floor is z = 0)")
        return v

    @model_validator(mode="after")
    def _check_vehicle_airframes(self):
        if self.vehicle_airframes and len(self.vehicle_airframes) != self.vehicles:
            raise ValueError(f"vehicle_airframes: {len(self.vehicle_airframes)} airframes for "
                             f"{self.vehicles} vehicles (give none or one per vehicle)")
        return self

    @property
    def period_us(self) -> int:
        return int(round(self.period_s * 1e6))

    def airframe_of(self, index: int) -> Airframe:
        """The airframe vehicle ``index`` flies."""
        return self.vehicle_airframes[index] if self.vehicle_airframes else self.airframe


@dataclasses.dataclass
class VehicleStats:
    """Protocol-level counts of one vehicle (the codec counts link-level drops).

    ``not_owner`` counts commands (``HIL_ACTUATOR_CONTROLS`` and resets) from a controller
    that is not the owner; ``reports`` the control reports sent; ``claims``/``releases``
    the changes of owner; ``kills`` the kill commands; ``cuts`` the latched motor cuts
    (watchdog, kill, battery, lockstep owner timeout); ``battery_cuts`` those at empty.
    """

    steps: int = 0
    commands: int = 0
    rejected: int = 0
    rejected_nan: int = 0
    rejected_range: int = 0
    mode_mismatch: int = 0
    future: int = 0
    stale: int = 0
    duplicates: int = 0
    resends: int = 0
    watchdog: int = 0
    resets: int = 0
    heartbeats_rx: int = 0
    timesync: int = 0
    ignored: int = 0
    tx_datagrams: int = 0
    not_owner: int = 0
    reports: int = 0
    claims: int = 0
    releases: int = 0
    kills: int = 0
    cuts: int = 0
    battery_cuts: int = 0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class Vehicle:
    """One simulated vehicle: physics, sensors, battery and the protocol, without sockets.

    Control authority (``docs/protocol.md``, "Control authority"): one owner at a time,
    identified by ``(source address, system id, component id, signing link id)``; the
    first valid ``HIL_ACTUATOR_CONTROLS`` of a free vehicle claims it. Datagrams for the
    owner (or, while free, the last valid sender) that are not answers to the datagram
    being handled — the HEARTBEAT sent at once when the mode changes — are queued in
    :attr:`outbox` for :attr:`remote`.

    Parameters
    ----------
    index : int
        Vehicle index (system id ``1 + index``).
    cfg : PlantConfig
    signing_key : bytes, optional
        32-byte MAVLink signing key.
    """

    def __init__(self, index: int, cfg: PlantConfig, signing_key: bytes | None = None):
        self.index = int(index)
        self.cfg = cfg
        self.system_id = 1 + self.index
        if self.system_id > 255:
            raise ValueError("at most 255 vehicles (MAVLink system ids)")
        self.codec = MavCodec(self.system_id, C.PLANT_COMPONENT_ID, signing_key)
        self.truth_codec = MavCodec(self.system_id, C.TRUTH_COMPONENT_ID, signing_key)
        self.af = cfg.airframe_of(self.index)
        self.physics = make_physics(cfg.physics, self.af, cfg.substeps)
        self.u_scale = self.af.omega_sq_max
        self.dt_s = cfg.period_us * 1e-6
        self.period_us = cfg.period_us
        #: lockstep: steps between two SYS_STATUS in the state datagrams (1 s plant time)
        self._status_every = max(1, round(cfg.heartbeat_period_s * 1e6 / cfg.period_us))
        self.sensors = (SensorModel(cfg.sensors, [cfg.seed, self.index, 0], self.af.g_mps2)
                        if cfg.profile == "sensors" else None)
        self.stats = VehicleStats()
        self.remote = None  # the owner's address; while free, the last valid sender's
        self.last_valid_ns = 0  # newest valid packet of the owner (while free: of anyone)
        self.owner: tuple | None = None  # (addr, system id, component id, link id)
        self.owner_id: K.ControllerId | None = None
        self.cut_reason = 0  # latched cut reasons (K.CUT_*), 0 = not cut
        self.outbox: list[bytes] = []  # datagrams for self.remote (mode changes)
        self._release_ns = int(cfg.owner_release_s * 1e9)
        self._report_ns = int(cfg.report_min_interval_s * 1e9)
        self._report_next_ns = 0
        self._hb_on = False  # (motors_on, cut_reason) last reported in a HEARTBEAT
        self._hb_cut = 0
        self.battery = Battery(endurance_s=cfg.battery_minutes * 60.0,
                               hover_omega_sq_sum=4.0 * self.af.hover_omega_sq)
        # the battery's step, inlined in step() (the hot path): I = idle + k (Σω²)^1.5
        self._bat_idle, self._bat_k = self.battery.current_coefficients
        self._bat_drains = not self.battery.ideal
        self.last_tx_ns = 0
        self.reset_counter = 0
        self._state_vals: tuple = ()
        self._state_msgs: list | None = None
        self._gust_a = math.exp(-self.dt_s / cfg.gust_tau_s)
        self._gust_b = cfg.gust_sigma_n * math.sqrt(1.0 - self._gust_a**2)
        self.reset(*cfg.initial_pose, count=False)

    # ------------------------------------------------------------------ state
    def reset(self, x_m: float = 0.0, y_m: float = 0.0, z_m: float = 0.0, yaw_rad: float = 0.0,
              count: bool = True) -> None:
        """Back to plant time 0, at rest and level at the pose, motors off, re-seeded."""
        self.k = 0
        self.x = [float(x_m), float(y_m), float(z_m), 0.0, 0.0, float(yaw_rad)] + [0.0] * 6
        self.omega = [0.0] * 4
        self.u_cmd = [0.0] * 4
        self.armed = False
        self.cmd_rx_ns = 0
        self.cmd_t_usec = -1
        self.watchdog_tripped = False
        # a new run: motors off, the latch cleared, a full battery
        self.cut_reason = 0
        bat = self.battery
        self.charge_c = bat.capacity_c
        self.current_a = bat.current_a(0.0)
        self._gust_rng = np.random.default_rng([self.cfg.seed, self.index, 1])
        g0 = self._gust_rng.standard_normal(3) * self.cfg.gust_sigma_n
        self.gust = [float(v) for v in g0]
        if count:
            self.stats.resets += 1
            self.reset_counter += 1
        if self.sensors is not None:
            self.sensors.reset(self.x)
        self._build_state()
        self._mode_changed()

    @property
    def t_usec(self) -> int:
        """Plant time of the newest state (µs)."""
        return self.k * self.period_us

    def force_ned_n(self) -> tuple[float, float, float]:
        w = self.cfg.wind_ned_n
        g = self.gust
        return (w[0] + g[0], w[1] + g[1], w[2] + g[2])

    @property
    def motors_on(self) -> bool:
        """The motors run: the held command is armed and no cut is latched."""
        return self.armed and not self.cut_reason

    def step(self, u_omega_sq, armed: bool) -> None:
        """Integrate one period with ``u`` (ω², rad²/s²; zero when disarmed), and the
        battery with it (an empty battery cuts the motors: ``CUT_BATTERY``)."""
        if armed and self.charge_c <= 0.0:
            self.stats.battery_cuts += 1
            self.cut(K.CUT_BATTERY)
            armed = False
        u = u_omega_sq if armed else (0.0, 0.0, 0.0, 0.0)
        self.x, self.omega = self.physics.step(self.x, u, self.dt_s, self.force_ned_n(),
                                               self.omega)
        # the battery (Battery.current_a and Battery.discharge, inlined)
        w0, w1, w2, w3 = self.omega
        s = w0 * w0 + w1 * w1 + w2 * w2 + w3 * w3
        self.current_a = i = self._bat_idle + self._bat_k * s * math.sqrt(s)
        if self._bat_drains:
            q = self.charge_c - i * self.dt_s
            self.charge_c = q if q > 0.0 else 0.0
        if self._gust_b:
            n = self._gust_rng.standard_normal(3)
            a, b = self._gust_a, self._gust_b
            self.gust = [a * g + b * float(v) for g, v in zip(self.gust, n, strict=True)]
        self.k += 1
        self.stats.steps += 1
        self._build_state()
        if self.cfg.lockstep and self.k % self._status_every == 0:
            # the battery runs in plant time, so in lockstep its report does too: once a
            # plant second, in a datagram of its own before the state (the 1 Hz wall-clock
            # one comes only every tens of plant seconds at lockstep speed)
            self.outbox.append(self.codec.encode(self.sys_status()))

    def _build_state(self) -> None:
        t = self.t_usec
        if self.sensors is None:
            # truth profile: one ODOMETRY, packed straight from its wire values
            self._state_vals = C.odometry_values(t, self.x, reset_counter=self.reset_counter)
            self._state_msgs = None
        else:
            self._state_msgs = [(self.codec, m) for m in self.sensors.messages(t, self.x,
                                                                               self.dt_s)]
            if self.cfg.emit_truth:
                self._state_msgs.append((self.truth_codec, C.odometry(
                    t, self.x, C.mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN, self.reset_counter)))

    def state_datagram(self) -> bytes:
        """The newest state as one datagram (freshly encoded: new signature timestamps)."""
        if self._state_msgs is None:
            return self.codec.encode_payload(_ODOMETRY, self._state_vals)
        return b"".join(c.encode(m) for c, m in self._state_msgs)

    def custom_mode(self) -> int:
        """``HEARTBEAT.custom_mode``: mode (DISARMED/ARMED/CUT) and latched cut reasons."""
        cut = self.cut_reason
        mode = K.VEHICLE_CUT if cut else (K.VEHICLE_ARMED if self.armed else
                                          K.VEHICLE_DISARMED)
        return K.vehicle_custom_mode(mode, cut)

    def heartbeat_datagram(self) -> bytes:
        """The vehicle's HEARTBEAT: ``custom_mode`` (always with
        ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``), armed bit when the motors run."""
        base = _HB_BASE | (C.ARMED_FLAG if self.motors_on else 0)
        return self.codec.encode(_HEARTBEAT(mavlink.MAV_TYPE_QUADROTOR,
                                            mavlink.MAV_AUTOPILOT_GENERIC, base,
                                            self.custom_mode(), mavlink.MAV_STATE_ACTIVE, 3))

    def sys_status(self) -> mavlink.MAVLink_sys_status_message:
        """``SYS_STATUS`` with the battery: terminal voltage, current, remaining %."""
        bat = self.battery
        return K.sys_status(bat.voltage_v(self.charge_c, self.current_a),
                            bat.remaining_pct(self.charge_c), self.current_a)

    def status_datagram(self) -> bytes:
        """The 1 Hz datagram for :attr:`remote`: HEARTBEAT and SYS_STATUS."""
        self._hb_on, self._hb_cut = self.motors_on, self.cut_reason
        return self.heartbeat_datagram() + self.codec.encode(self.sys_status())

    def _mode_changed(self) -> None:
        """Queue a HEARTBEAT for the owner when the mode or cut reasons changed."""
        cut = self.cut_reason
        on = self.armed and not cut
        if on != self._hb_on or cut != self._hb_cut:
            self._hb_on, self._hb_cut = on, cut
            self.outbox.append(self.heartbeat_datagram())

    def cut(self, reason: int) -> None:
        """Cut the motors, latched with ``reason`` (``spider_link.control.CUT_*``) until a
        disarmed command from the owner; the owner hears of it at once (:attr:`outbox`)."""
        if not self.cut_reason & reason:
            if not self.cut_reason:
                self.stats.cuts += 1
            self.cut_reason |= reason
            self._mode_changed()

    # ------------------------------------------------------------------ authority
    def _claim(self, key: tuple) -> None:
        self.owner = key
        self.owner_id = K.ControllerId(key[1], key[2], key[3], key[0][1])
        self.stats.claims += 1

    def release(self) -> None:
        """Free the vehicle (the next valid command claims it)."""
        if self.owner is not None:
            self.owner = None
            self.owner_id = None
            self.stats.releases += 1

    def check_owner(self, now_ns: int) -> None:
        """Release an owner silent for ``owner_release_s`` whose motors are not running;
        in lockstep (nothing runs the watchdog) cut its motors first (``CUT_LINK_TIMEOUT``).
        """
        if self.owner is None or now_ns - self.last_valid_ns < self._release_ns:
            return
        if self.motors_on:
            if not self.cfg.lockstep:
                return  # the watchdog cuts first; released after that
            self.cut(K.CUT_LINK_TIMEOUT)
        self.release()

    def _report(self, addr, sysid: int, compid: int, now_ns: int,
                heartbeat: bool = False) -> list[bytes]:
        """A control report for a non-owner (with our HEARTBEAT first when ``heartbeat``),
        at most one per ``report_min_interval_s``."""
        if now_ns < self._report_next_ns or self.owner_id is None:
            return []
        self._report_next_ns = now_ns + self._report_ns
        self.stats.reports += 1
        # encoded in the order sent: signed, each packet's timestamp must increase
        hb = self.heartbeat_datagram() if heartbeat else b""
        return [hb + self.codec.encode(K.control_report(self.owner_id, self.motors_on,
                                                        sysid, compid))]

    # ------------------------------------------------------------------ protocol
    def _validate(self, c0, c1, c2, c3, flags: int) -> list | None:
        """ω² from a command's first four normalised controls, or None (counted) if bad."""
        st = self.stats
        u0, u1, u2, u3 = float(c0), float(c1), float(c2), float(c3)
        isf = math.isfinite
        if not (isf(u0) and isf(u1) and isf(u2) and isf(u3)):
            st.rejected += 1
            st.rejected_nan += 1
            return None
        if not (0.0 <= u0 <= 1.0 and 0.0 <= u1 <= 1.0 and 0.0 <= u2 <= 1.0
                and 0.0 <= u3 <= 1.0):
            st.rejected += 1
            st.rejected_range += 1
            return None
        if bool(flags & C.LOCKSTEP_FLAG) != self.cfg.lockstep:
            st.rejected += 1
            st.mode_mismatch += 1
            return None
        s = self.u_scale
        return [u0 * s, u1 * s, u2 * s, u3 * s]

    def _on_command(self, tc: int, flags: int, c0, c1, c2, c3, mode: int,
                    now_ns: int, key: tuple) -> bool:
        """Apply one ``HIL_ACTUATOR_CONTROLS`` of the owner (or of anyone while the vehicle
        is free: a valid one claims it); True if the newest state is to be sent."""
        st = self.stats
        st.commands += 1
        u = self._validate(c0, c1, c2, c3, flags)
        if u is None:
            return False
        if self.owner is None:
            self._claim(key)
        t = self.t_usec
        tc = int(tc)
        armed = bool(mode & C.ARMED_FLAG)
        if self.cfg.lockstep:
            if tc == t:
                self.u_cmd, self.armed, self.cmd_rx_ns = u, armed, now_ns
                cut = self.cut_reason
                if cut and not armed:
                    self.cut_reason = cut = 0  # a disarmed command clears the latched cut
                if (armed and not cut) != self._hb_on or cut != self._hb_cut:
                    self._mode_changed()
                self.step(u, armed and not self.cut_reason)
            elif tc < t:
                st.duplicates += 1
            else:
                st.rejected += 1
                st.future += 1
            return True
        if tc > t:
            st.rejected += 1
            st.future += 1
            return False
        # A delayed or reordered datagram must never replace a newer command, and a
        # command for a state older than the watchdog is not applied.
        if tc < self.cmd_t_usec or t - tc > self.cfg.watchdog_s * 1e6:
            st.rejected += 1
            st.stale += 1
            return False
        # Accepted: "fresh" for the watchdog even while a cut is latched (the motors stay
        # off until a disarmed command clears it).
        self.u_cmd, self.armed, self.cmd_rx_ns = u, armed, now_ns
        self.cmd_t_usec = tc
        self.watchdog_tripped = False
        cut = self.cut_reason
        if cut and not armed:
            self.cut_reason = cut = 0
        if (armed and not cut) != self._hb_on or cut != self._hb_cut:
            self._mode_changed()
        return False

    def handle(self, data: bytes, addr, now_ns: int) -> list[bytes]:
        """Process one received datagram; return the datagrams to send back to ``addr``.

        Datagrams for the owner (a mode change) are queued in :attr:`outbox`.

        Parameters
        ----------
        data : bytes
        addr : (host, port)
        now_ns : int
            ``time.monotonic_ns()``.
        """
        # the usual datagram, one unsigned HIL_ACTUATOR_CONTROLS: straight from its values
        # (time_usec, flags, controls[16], mode); the sender's system and component ids
        # are bytes 5 and 6 of its MAVLink 2 header (unsigned: link id 0)
        v = self.codec.decode_values(data, _HAC_ID)
        if v is not None:
            own = self.owner
            if own is not None and (addr != own[0] or data[5] != own[1]
                                    or data[6] != own[2] or own[3]):
                self.stats.not_owner += 1
                return self._report(addr, data[5], data[6], now_ns)
            self.remote = addr
            self.last_valid_ns = now_ns
            if self._on_command(v[0], v[1], v[2], v[3], v[4], v[5], v[18], now_ns,
                                own or (addr, data[5], data[6], 0)):
                return [self.state_datagram()]
            return []
        msgs = self.codec.decode(data)
        if not msgs:
            return []
        out: list[bytes] = []
        send_state = False
        st = self.stats
        for m in msgs:
            hdr = m._header  # noqa: SLF001 - get_header() is a method call per packet
            key = (addr, hdr.srcSystem, hdr.srcComponent, m._link_id or 0)  # noqa: SLF001
            mine = self.owner is None or key == self.owner
            if mine:
                self.remote = addr
                self.last_valid_ns = now_ns
            mid = hdr.msgId
            if mid == _HAC_ID:
                if mine:
                    c = m.controls
                    send_state |= self._on_command(m.time_usec, m.flags, c[0], c[1], c[2],
                                                   c[3], m.mode, now_ns, key)
                else:
                    st.not_owner += 1
                    out += self._report(addr, key[1], key[2], now_ns)
            elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                st.heartbeats_rx += 1
                if mine:
                    send_state = True
                else:  # our HEARTBEAT and who owns us, never the state
                    out += self._report(addr, key[1], key[2], now_ns, heartbeat=True)
            elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
                # Answer requests (tc1 == 0) with plant time in ns, echoing ts1: the peer
                # measures round-trip time and clock offset (what the onboard relay does).
                # Anyone may ask: it neither claims nor touches anything.
                if m.tc1 == 0:
                    out.append(self.codec.encode(
                        mavlink.MAVLink_timesync_message(self.t_usec * 1000, m.ts1)))
                    st.timesync += 1
            elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
                ack, reset = self._command(m, mine)
                out.append(ack)
                send_state |= reset
            else:
                st.ignored += 1
        if send_state:
            out.append(self.state_datagram())
        return out

    def _command(self, m, mine: bool) -> tuple[bytes, bool]:
        """A ``COMMAND_LONG``: the ack, and whether it reset the vehicle. The kill is
        accepted from anyone; the reset only from the owner (or anyone while free)."""
        if m.target_system not in (0, self.system_id):
            self.stats.ignored += 1
            return b"", False
        accepted_reset = False
        if K.is_kill_command(m):
            self.stats.kills += 1
            self.cut(K.CUT_KILL)
            res = mavlink.MAV_RESULT_ACCEPTED
        elif K.is_release_command(m):
            # the owner gives the vehicle up (a service that stops cleanly): free at once,
            # never while the motors run; from anyone else: denied
            if mine and not self.motors_on:
                self.release()
                res = mavlink.MAV_RESULT_ACCEPTED
            else:
                if not mine:
                    self.stats.not_owner += 1
                res = mavlink.MAV_RESULT_DENIED
        elif m.command != C.RESET_COMMAND:
            res = mavlink.MAV_RESULT_UNSUPPORTED
        elif not mine:
            self.stats.not_owner += 1
            res = mavlink.MAV_RESULT_DENIED
        else:
            p = (m.param1, m.param2, m.param3, m.param4)
            if not all(math.isfinite(v) for v in p) or p[2] > 0.0:
                res = mavlink.MAV_RESULT_DENIED
            else:
                self.reset(*p)
                res = mavlink.MAV_RESULT_ACCEPTED
                accepted_reset = True
        hdr = m.get_header()
        return self.codec.encode(C.command_ack(m.command, res, hdr.srcSystem,
                                               hdr.srcComponent)), accepted_reset

    def realtime_step(self, now_ns: int) -> None:
        """Real time: one step with the held command; past the watchdog a running motor
        set is cut (latched, ``CUT_LINK_TIMEOUT``) until a disarmed command."""
        fresh = self.cmd_rx_ns and now_ns - self.cmd_rx_ns <= self.cfg.watchdog_s * 1e9
        if not fresh:
            if self.cmd_rx_ns and not self.watchdog_tripped:
                self.watchdog_tripped = True
                self.stats.watchdog += 1
                if self.motors_on:
                    self.cut(K.CUT_LINK_TIMEOUT)
            self.step(self.u_cmd, False)
        else:
            self.step(self.u_cmd, self.armed and not self.cut_reason)

    def link_stats(self) -> dict:
        d = self.stats.as_dict()
        cs = self.codec.stats
        d.update(rx_packets=cs.rx_packets, crc_errors=cs.crc_errors,
                 parse_errors=cs.parse_errors, bad_signature=cs.bad_signature,
                 unsigned_dropped=cs.unsigned_dropped, replayed=cs.replayed,
                 dropped=cs.crc_errors + cs.parse_errors, t_s=self.t_usec * 1e-6)
        return d


def _set_timer_slack_ns(ns: int) -> None:
    """Linux: make sleeps wake within ``ns`` of their deadline (prctl PR_SET_TIMERSLACK)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, ctypes.c_ulong(int(ns)), 0, 0, 0)
    except (OSError, AttributeError):
        pass


class Plant:
    """N vehicles on N UDP ports, one thread.

    Parameters
    ----------
    cfg : PlantConfig
    signing_key : bytes, optional
        32-byte key: sign everything sent, require signatures on everything received.
    log : callable, optional
        ``log(line)`` for the once-a-second stats line.
    record_timing : bool
        Real time: keep every step's lateness (ns after its deadline) in
        :attr:`lateness_ns` (for the benchmark).
    """

    def __init__(self, cfg: PlantConfig, signing_key: bytes | None = None,
                 log: Callable[[str], None] | None = None, record_timing: bool = False):
        self.cfg = cfg
        self.vehicles = [Vehicle(i, cfg, signing_key) for i in range(cfg.vehicles)]
        faults = parse_fault_spec(cfg.faults, ("rx", "tx"))
        self.links = []
        for i in range(cfg.vehicles):
            port = cfg.port + i if cfg.port else 0
            imp = None
            if faults["rx"].active or faults["tx"].active:
                imp = LinkImpairment(tx=faults["tx"], rx=faults["rx"],
                                     seed=cfg.seed * 1000 + i)
            self.links.append(UdpLink((cfg.host, port), impairment=imp))
        self.log = log
        self.record_timing = record_timing
        self.lateness_ns = array.array("q")
        self.step_times_ns = array.array("q")
        self.late_steps = 0
        self.skipped = 0
        self._owner_check_next = 0
        self._opened = False

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Plant:
        """Bind every vehicle's port (raises OSError naming the address)."""
        try:
            for link in self.links:
                link.open()
        except OSError:
            self.close()
            raise
        self._opened = True
        return self

    def close(self) -> None:
        for link in self.links:
            link.close()
        self._opened = False

    def __enter__(self) -> Plant:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def addresses(self) -> list[tuple[str, int]]:
        """Bound ``(host, port)`` of each vehicle."""
        return [link.local_addr for link in self.links]

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict:
        """Summed and per-vehicle stats."""
        per = [v.link_stats() for v in self.vehicles]
        tot = {k: sum(d[k] for d in per) for k in per[0] if k != "t_s"}
        tot["late_steps"] = self.late_steps
        tot["skipped"] = self.skipped
        return {"total": tot, "vehicles": per}

    def stats_line(self) -> str:
        s = self.stats()["total"]
        t = self.vehicles[0].t_usec * 1e-6
        return (f"plant v={len(self.vehicles)} t={t:.3f}s steps={s['steps']} "
                f"rx={s['rx_packets']} rejected={s['rejected']} dup={s['duplicates']} "
                f"resend={s['resends']} dropped={s['dropped']} badsig={s['bad_signature']} "
                f"unsigned={s['unsigned_dropped']} replayed={s['replayed']} "
                f"stale={s['stale']} wd={s['watchdog']} late={s['late_steps']} "
                f"skipped={s['skipped']} not_owner={s['not_owner']} "
                f"reports={s['reports']} claims={s['claims']} released={s['releases']} "
                f"kills={s['kills']} cuts={s['cuts']}")

    # ------------------------------------------------------------------ loop
    def _send(self, i: int, data: bytes, addr=None) -> None:
        if not data:
            return
        v = self.vehicles[i]
        dest = addr if addr is not None else v.remote
        if dest is None:
            return
        self.links[i].send(data, dest)
        v.stats.tx_datagrams += 1
        v.last_tx_ns = time.monotonic_ns()

    def _receive(self, i: int, now_ns: int) -> None:
        v = self.vehicles[i]
        link = self.links[i]
        if link.impairment is None:
            # one datagram a call: the caller selects again while more are queued
            try:
                data, addr = link._sock.recvfrom(65535)  # noqa: SLF001
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return
            link.stats.rx_datagrams += 1
            link.stats.rx_bytes += len(data)
            batch = ((data, addr),)
        else:
            batch = link.recv_all()
        for data, addr in batch:
            outs = v.handle(data, addr, now_ns)
            if v.outbox:
                self._flush(i)
            for out in outs:
                self._send(i, out, addr)

    def _flush(self, i: int) -> None:
        """Send vehicle ``i``'s queued datagrams to its owner (or last valid sender)."""
        v = self.vehicles[i]
        todo, v.outbox = v.outbox, []
        for data in todo:
            self._send(i, data)

    def serve_forever(self, stop: threading.Event | None = None) -> None:
        """Run until ``stop`` is set (checked at least every 20 ms)."""
        if not self._opened:
            self.open()
        stop = stop or threading.Event()
        if self.cfg.lockstep:
            self._serve_lockstep(stop)
        else:
            self._serve_realtime(stop)

    #: How often the owners' silence is checked (ns): 1/40 of the 2 s release time.
    OWNER_CHECK_NS = 50_000_000

    def _housekeeping(self, now_ns: int, hb_next: list, stats_next: list) -> None:
        if now_ns >= self._owner_check_next:
            self._owner_check_next = now_ns + self.OWNER_CHECK_NS
            for i, v in enumerate(self.vehicles):
                if v.owner is not None:
                    v.check_owner(now_ns)
                    if v.outbox:
                        self._flush(i)
        if now_ns >= hb_next[0]:
            hb_next[0] = now_ns + int(self.cfg.heartbeat_period_s * 1e9)
            for i, v in enumerate(self.vehicles):
                if v.remote is not None:
                    self._send(i, v.status_datagram())
        if now_ns >= stats_next[0]:
            stats_next[0] += int(self.cfg.stats_period_s * 1e9)
            if stats_next[0] < now_ns:
                stats_next[0] = now_ns + int(self.cfg.stats_period_s * 1e9)
            if self.log is not None:
                self.log(self.stats_line())

    def _pending_due_ns(self) -> int | None:
        due = None
        for link in self.links:
            if link.impairment is not None:
                d = link.impairment.next_due_ns()
                if d is not None and (due is None or d < due):
                    due = d
        return due

    def _serve_lockstep(self, stop: threading.Event) -> None:
        cfg = self.cfg
        resend_ns = int(cfg.resend_timeout_s * 1e9)
        idle_ns = 5_000_000_000  # after 5 s of silence, re-send only once a second
        fds = {link.fileno(): i for i, link in enumerate(self.links)}
        fdl = list(fds)
        impaired = [i for i, link in enumerate(self.links) if link.impairment is not None]
        now = time.monotonic_ns()
        hb_next = [now + int(cfg.heartbeat_period_s * 1e9)]
        stats_next = [now + int(cfg.stats_period_s * 1e9)]
        vehicles = self.vehicles
        spin_ns = int(cfg.lockstep_spin_s * 1e9)
        poller = select.poll()
        for link in self.links:
            if link.impairment is None:
                poller.register(link.fileno(), select.POLLIN)
        spinning = False  # the peer answered within the spin window last time
        # silences are looked at every quarter of the re-send timeout: a re-send is at most
        # that late (5 ms of 20 by default)
        check_ns = max(1, resend_ns // 4)
        next_check = now
        while not stop.is_set():
            ready: set[int] = set()
            if spinning:
                ready = self._spin_lockstep(poller, fds, spin_ns)
                spinning = bool(ready)
            if not ready:
                timeout = cfg.resend_timeout_s
                due = self._pending_due_ns() if impaired else None
                if due is not None:
                    timeout = max(0.0, min(timeout, (due - time.monotonic_ns()) * 1e-9))
                t_sel = time.monotonic_ns()
                r, _, _ = select.select(fdl, [], [], timeout)
                ready = {fds[f] for f in r}
                # would spinning have caught it? (the peer answered within the window)
                spinning = bool(ready) and time.monotonic_ns() - t_sel < spin_ns
            now = time.monotonic_ns()
            ready.update(impaired)
            for i in ready:
                self._receive(i, now)
            if now >= next_check:
                # every vehicle's silence, a few times per re-send timeout, not at every
                # pass: with fifty vehicles a pass serves about one of them
                next_check = now + check_ns
                for i, v in enumerate(vehicles):
                    if v.remote is None:
                        continue
                    quiet = now - v.last_valid_ns
                    if quiet >= resend_ns and now - v.last_tx_ns >= (
                            resend_ns if quiet < idle_ns else 1_000_000_000):
                        v.stats.resends += 1
                        self._send(i, v.state_datagram())
            self._housekeeping(now, hb_next, stats_next)

    @staticmethod
    def _spin_lockstep(poller, fds: dict, spin_ns: int) -> set[int]:
        """Busy-poll (``poll(0)``) up to ``spin_ns``; the vehicle indices with data."""
        end = time.monotonic_ns() + spin_ns
        poll = poller.poll
        while True:
            ev = poll(0)
            if ev:
                return {fds[fd] for fd, _ in ev}
            if time.monotonic_ns() >= end:
                return set()

    #: Real time: at most this many reads of every link before a step (each pass of
    #: ``select`` reads one datagram of every link that has one): 12,800 datagrams a second
    #: per vehicle at 200 Hz. What is left stays queued for the next step, and the kernel
    #: drops what overflows the socket's buffer (a flood; counted in the link's drops).
    MAX_RX_PASSES = 64

    def _receive_before_step(self, fdl: list[int], fds: dict, impaired: list[int],
                             now_ns: int) -> None:
        """Real time: everything that arrived since the last step, as the onboard relay's
        ``receive_all`` does at each 5 ms hook: datagrams of links that have them
        (``select`` with no wait), one a link per pass, until none is left."""
        for _ in range(self.MAX_RX_PASSES):
            r, _, _ = select.select(fdl, [], [], 0) if fdl else ((), (), ())
            if not r:
                break
            for f in r:
                self._receive(fds[f], now_ns)
        for i in impaired:
            self._receive(i, now_ns)

    def _serve_realtime(self, stop: threading.Event) -> None:
        """Step at absolute deadlines; read the links just before each step, never on
        arrival (a vehicle's commands, TIMESYNC and the rest wait for its next step, as on
        the drone). Between steps the thread sleeps on the clock alone, so a datagram never
        wakes it: with twenty vehicles, a command a vehicle-tick would otherwise cost the
        service's loop a wake-up of this process each."""
        cfg = self.cfg
        _set_timer_slack_ns(1000)
        period_ns = cfg.period_us * 1000
        spin_ns = int(cfg.spin_s * 1e9)
        impaired = [i for i, link in enumerate(self.links) if link.impairment is not None]
        fds = {link.fileno(): i for i, link in enumerate(self.links)
               if link.impairment is None}
        fdl = list(fds)
        vehicles = self.vehicles
        now = time.monotonic_ns()
        hb_next = [now + int(cfg.heartbeat_period_s * 1e9)]
        stats_next = [now + int(cfg.stats_period_s * 1e9)]
        deadline = now + period_ns
        rec = self.record_timing
        while not stop.is_set():
            now = time.monotonic_ns()
            if now >= deadline:
                late = now - deadline
                if rec:
                    self.lateness_ns.append(late)
                    self.step_times_ns.append(now)
                missed = late // period_ns
                if missed >= 1:
                    self.late_steps += 1
                if missed > cfg.max_catchup_steps:
                    self.skipped += int(missed)
                    deadline = now  # re-anchor: plant time now lags the wall clock
                    missed = 0
                self._receive_before_step(fdl, fds, impaired, now)
                for _ in range(int(missed) + 1):
                    for i, v in enumerate(vehicles):
                        v.realtime_step(now)
                        if v.outbox:
                            self._flush(i)
                        if v.remote is not None:
                            self._send(i, v.state_datagram())
                    deadline += period_ns
                self._housekeeping(now, hb_next, stats_next)
                continue
            wait_ns = deadline - now - spin_ns
            if wait_ns > 0:
                if impaired:
                    due = self._pending_due_ns()
                    if due is not None:
                        wait_ns = max(0, min(wait_ns, due - now))
                time.sleep(wait_ns * 1e-9)
                if impaired:  # held datagrams of an impaired link that fell due
                    now = time.monotonic_ns()
                    for i in impaired:
                        self._receive(i, now)
            # else: spin until the deadline
