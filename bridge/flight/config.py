"""The service's configuration: one TOML file, validated, with environment overrides.

Precedence (later wins): built-in defaults < the TOML file < environment variables <
``overrides`` (the command-line flags of ``spider-hil serve``).

Environment overrides
---------------------
``SPIDER_HIL_<FIELD>`` sets a top-level field (``SPIDER_HIL_VEHICLE=spider2``,
``SPIDER_HIL_BACKEND=sim+udp://127.0.0.1:14561``, ``SPIDER_HIL_GAINS=...``).
``SPIDER_HIL_<SECTION>__<FIELD>`` (two underscores) sets a field of a section
(``SPIDER_HIL_SAFETY__MAX_TILT_RAD=0.5``, ``SPIDER_HIL_ZENOH__LISTEN='["tcp/127.0.0.1:7448"]'``).
Names are case-insensitive. The value is read as JSON when it parses as JSON (numbers,
booleans, lists), otherwise as a plain string. A variable whose first part names a section
but whose field is unknown is an error; variables whose first part is not a config field
(e.g. ``SPIDER_HIL_KEYFILE``) are left alone for other tools.

Relative paths in a file (``gains``, ``recorder.directory``, ``zenoh.users_file``, TLS files)
are resolved against the directory of that file; relative paths from the environment or
overrides against the current directory.

Errors
------
Anything invalid raises :class:`ConfigError` whose message names the field, e.g.
``safety.max_tilt_rad: Input should be greater than 0 (got -1.0)``.
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
import urllib.parse
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from spider_hil.gains import table_path
from spider_link.scheduling import AUTO_RT_PRIORITY
from spider_link.udp import is_loopback

__all__ = [
    "ConfigError",
    "ControllerConfig",
    "LoopConfig",
    "RecorderConfig",
    "SafetyConfig",
    "ServiceConfig",
    "TelemetryConfig",
    "TlsConfig",
    "ZenohConfig",
    "ZenohUser",
    "DEFAULT_GAINS",
    "ENV_PREFIX",
    "FleetConfig",
    "load_config",
    "load_fleet_config",
]

ENV_PREFIX = "SPIDER_HIL_"
#: The shipped gain table the service flies by default: package data (gains/__init__.py), so
#: an installed wheel has it as well as a source checkout.
DEFAULT_GAINS = table_path("sched-1deg-vel")


class ConfigError(ValueError):
    """The configuration is invalid; the message names the field."""


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class ControllerConfig(_Model):
    """Which controller law flies the gains.

    Attributes
    ----------
    form : {"thesis", "feedforward"}
        ``thesis``: x̄ as designed (docs/design.md §1); ``feedforward``: x̄ from the reference's
        position, velocity and yaw rate.
    scheduling : {"measured_yaw", "reference_yaw"}
        The variable that indexes the gain schedule (docs/design.md §3).
    """

    form: Literal["thesis", "feedforward"] = "feedforward"
    scheduling: Literal["measured_yaw", "reference_yaw"] = "measured_yaw"


class ZenohUser(_Model):
    """One Zenoh identity (usrpwd authentication) and its role.

    Attributes
    ----------
    name : str
        User name.
    password : str or None
        Password (inline); None when it comes from ``zenoh.users_file``.
    role : {"operator", "observer", "service"}
        Operators may send ``cmd/**`` and ``setpoint``; observers only read; a service
        identity (in a router's config) acts for its ``vehicle`` only.
    vehicle : str or None
        The vehicle a ``service`` identity is scoped to (required for that role).
    """

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.@-]+$")
    password: str | None = Field(None, min_length=1)
    role: Literal["operator", "observer", "service"] = "observer"
    vehicle: str | None = Field(None, pattern=r"^[A-Za-z0-9_-]{1,64}$")

    @model_validator(mode="after")
    def _scoped(self) -> ZenohUser:
        if self.role == "service" and self.vehicle is None:
            raise ValueError(f"user {self.name!r}: a service identity needs vehicle = "
                             "\"<its vehicle>\" (it may act in that namespace only)")
        if self.role != "service" and self.vehicle is not None:
            raise ValueError(f"user {self.name!r}: vehicle applies to role = \"service\" only")
        return self


class TlsConfig(_Model):
    """TLS / mTLS for Zenoh links (``tls/host:port`` endpoints).

    Attributes
    ----------
    root_ca_certificate : Path or None
        CA that signs the peers' certificates.
    listen_certificate, listen_private_key : Path or None
        The service's certificate and key for its listening endpoints.
    connect_certificate, connect_private_key : Path or None
        Client-side certificate and key (mTLS).
    enable_mtls : bool
        Require client certificates.
    """

    root_ca_certificate: Path | None = None
    listen_certificate: Path | None = None
    listen_private_key: Path | None = None
    connect_certificate: Path | None = None
    connect_private_key: Path | None = None
    enable_mtls: bool = False


class ZenohConfig(_Model):
    """The Zenoh session of the service (namespace ``<namespace>/<vehicle>/…``).

    Attributes
    ----------
    namespace : str
        First key chunk (``spider``).
    mode : {"peer", "client"}
        Session mode.
    listen, connect : list of str
        Explicit endpoints, e.g. ``tcp/127.0.0.1:7447``. ``listen`` defaults to
        ``tcp/127.0.0.1:7447`` — or to nothing when ``connect`` is given (behind a router,
        clients come through the router; several services can share a machine).
    multicast_scouting, gossip_scouting : bool
        Off by default (explicit endpoints only).
    users_file : Path or None
        A ``user:password`` dictionary file (usrpwd authentication).
    users : list of ZenohUser
        Identities and roles (inline passwords or names from ``users_file``).
    service_user, service_password : str or None
        The service's own credentials when it connects to an authenticating router/peer.
    tls : TlsConfig or None
        TLS settings.
    timeout_ms : int
        Connect timeout (ms) used with ``connect.exit_on_failure``.
    extra : dict
        Raw Zenoh config entries merged last (escape hatch; JSON5 keys as in Zenoh's docs).
    insecure : bool
        Allow a real-drone backend (``spider+udp`` off loopback) without ``users`` /
        ``users_file``: every client reaching the endpoint is then an operator. Refused
        unless set explicitly; the service logs it loudly at start.
    """

    namespace: str = Field("spider", pattern=r"^[A-Za-z0-9_-]+$")
    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    users_file: Path | None = None
    users: list[ZenohUser] = Field(default_factory=list)
    service_user: str | None = None
    service_password: str | None = None
    tls: TlsConfig | None = None
    timeout_ms: int = Field(5000, gt=0)
    extra: dict[str, Any] = Field(default_factory=dict)
    insecure: bool = False

    @model_validator(mode="after")
    def _no_default_listener_behind_a_router(self) -> ZenohConfig:
        # Connecting to a router: clients reach the service through it, so it listens on
        # nothing unless told to (a second service on the machine would otherwise fail on
        # the default port 7447).
        if self.connect and "listen" not in self.model_fields_set:
            object.__setattr__(self, "listen", [])
        return self

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for ep in v:
            if not re.match(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/\S+$", ep):
                raise ValueError(f"endpoint {ep!r} must look like tcp/127.0.0.1:7447")
        return v


class TelemetryConfig(_Model):
    """Publication rates.

    Attributes
    ----------
    state_hz : float
        ``telemetry/state`` rate (Hz), decimated from the 200 Hz loop; ≤ 200.
    loop_hz : float
        ``telemetry/loop`` (timing statistics) rate (Hz).
    """

    state_hz: float = Field(50.0, gt=0, le=200)
    loop_hz: float = Field(1.0, gt=0, le=50)


#: The landing segment aims this far below the floor (m) to settle on it.
LAND_BELOW_M = 0.15
#: On the ground this long (vehicle time, s) → landed.
LANDED_SETTLE_S = 0.3
#: A take-off whose reference has ended with the vehicle still on the ground gets this long
#: (vehicle time) to lift off — its integrators raising the thrust for a vehicle heavier
#: than the gains were designed for — before it is given up and the motors stop (s).
TAKEOFF_LIFTOFF_GRACE_S = 5.0
#: TAKEOFF ends in HOLD once its reference has ended and the vehicle is airborne within this
#: of the take-off altitude (m); one still short of it after the grace holds where it is.
TAKEOFF_REACHED_M = 0.1
#: The onboard relay's own flight-time cap (firmware/src/relay.h): it cuts the motors.
RELAY_MAX_FLIGHT_S = 20.0


class SafetyConfig(_Model):
    """Limits the supervisor enforces (SI units, NED).

    Attributes
    ----------
    geofence_min_ned_m, geofence_max_ned_m : tuple of 3 float
        The allowed box (m, NED; z down, so ``min z`` is the ceiling, e.g. −4 m is 4 m up).
    max_tilt_rad : float
        Roll or pitch beyond this is a breach (rad).
    max_speed_mps : float
        Ground-frame speed beyond this is a breach (m/s).
    max_flight_time_s : float
        Time armed (vehicle time) after which the vehicle lands.
    link_timeout_s : float
        No fresh observation for this long (wall time) → FAILSAFE.
    on_link_loss : {"hold", "land"}
        FAILSAFE action: hold the last pose or descend.
    failsafe_disarm_s : float
        FAILSAFE's backstop: still no touchdown this long after entering FAILSAFE →
        disarm (motors off); vehicle time while an estimate moves, wall time when none
        does. Raised to a landing from the ceiling + 1 s when shorter
        (:attr:`failsafe_backstop_s`); with an estimate, FAILSAFE disarms on touchdown.
    on_breach : {"land", "kill"}
        Geofence / tilt / speed breach action.
    max_setpoint_jump_m : float
        A streamed setpoint farther than this from the current reference (the previous
        setpoint, or the hold pose) is refused: a stream must move continuously (at
        ``max_speed_mps`` and 50 Hz a step is 8 cm); for a large move use ``goto``.
    max_join_distance_m : float
        A trajectory or goto starting farther than this from the vehicle is refused.
    join_speed_mps : float
        Mean speed of the smooth joining segment flown before a far trajectory start.
    join_tolerance_m : float
        Closer than this, a trajectory starts at once (no joining segment).
    setpoint_timeout_s : float
        Streamed setpoints older than this (wall time) → HOLD.
    idle_omega_frac : float
        Rotor speed while ARMED on the ground, as a fraction of ω_max.
    takeoff_speed_mps, landing_speed_mps : float
        Mean climb / descent speed of the takeoff and landing segments.
    max_altitude_m : float
        Highest takeoff altitude accepted (m above ground).
    landed_z_m : float
        ``z`` above which (NED, ≥ −landed_z_m) the vehicle counts as on the ground.
    battery_warn_v, battery_refuse_arm_v, battery_land_v : float
        Battery voltage thresholds (V) below which an event warns, ``arm`` is refused, and
        a flying vehicle lands. In that order (warn ≥ refuse-arm ≥ land): no flight starts
        that must land at once. They compare the *resting* voltage: the reported voltage
        plus the sag of the load now (``battery_sag_v``), so one scale serves the vehicle
        at rest and in flight. The defaults fit the Rolling Spider's 1S LiPo (≈ 20 %,
        15 % and 8 % charge; docs/lab-guide.md, "Battery").
    battery_sag_v : float
        The voltage sag at hover (V): internal resistance × hover current (0.05 Ω × 4 A
        for the Rolling Spider's pack). Scaled with the commanded rotor power
        ``(Σω² / Σω²_hover)^1.5``; 0 compares the reported voltage as it is.
    """

    geofence_min_ned_m: tuple[float, float, float] = (-5.0, -5.0, -4.0)
    geofence_max_ned_m: tuple[float, float, float] = (5.0, 5.0, 0.5)
    max_tilt_rad: float = Field(0.7, gt=0, le=math.pi / 2)
    max_speed_mps: float = Field(4.0, gt=0)
    max_flight_time_s: float = Field(600.0, gt=0)
    link_timeout_s: float = Field(0.25, gt=0)
    on_link_loss: Literal["hold", "land"] = "land"
    failsafe_disarm_s: float = Field(2.0, gt=0)
    on_breach: Literal["land", "kill"] = "land"
    max_join_distance_m: float = Field(3.0, gt=0)
    max_setpoint_jump_m: float = Field(0.5, gt=0)
    join_speed_mps: float = Field(0.5, gt=0)
    join_tolerance_m: float = Field(0.05, ge=0)
    setpoint_timeout_s: float = Field(0.5, gt=0)
    idle_omega_frac: float = Field(0.15, ge=0, lt=0.6)
    takeoff_speed_mps: float = Field(0.5, gt=0, le=3)
    landing_speed_mps: float = Field(0.4, gt=0, le=3)
    max_altitude_m: float = Field(3.5, gt=0)
    landed_z_m: float = Field(0.02, gt=0)
    battery_warn_v: float = Field(3.66, ge=0, le=60)
    battery_refuse_arm_v: float = Field(3.62, ge=0, le=60)
    battery_land_v: float = Field(3.55, ge=0, le=60)
    battery_sag_v: float = Field(0.2, ge=0, le=5)

    @property
    def ceiling_altitude_m(self) -> float:
        """The highest altitude the vehicle may reach (m above ground): the geofence top."""
        return -float(self.geofence_min_ned_m[2])

    def landing_time_s(self, altitude_m: float | None = None) -> float:
        """Worst landing time from ``altitude_m`` (default: the ceiling), vehicle time (s).

        The landing segment descends to ``LAND_BELOW_M`` under the floor at a mean speed of
        ``landing_speed_mps``, then the vehicle must rest ``LANDED_SETTLE_S`` on the ground.
        """
        h = self.ceiling_altitude_m if altitude_m is None else float(altitude_m)
        return (max(h, 0.0) + LAND_BELOW_M) / self.landing_speed_mps + LANDED_SETTLE_S

    @property
    def failsafe_backstop_s(self) -> float:
        """FAILSAFE's disarm timer (s): ``failsafe_disarm_s``, but never shorter than a
        landing from the ceiling plus 1 s — the timer is a backstop for when no estimate
        is left to see the touchdown, not the way a failsafe ends. It counts vehicle time
        while an estimate moves, wall time when none does
        (:meth:`bridge.flight.supervisor.Supervisor._backstop_over`)."""
        return max(self.failsafe_disarm_s, self.landing_time_s() + 1.0)

    @model_validator(mode="after")
    def _box(self) -> SafetyConfig:
        for i, axis in enumerate("xyz"):
            lo, hi = self.geofence_min_ned_m[i], self.geofence_max_ned_m[i]
            if not lo < hi:
                raise ValueError(f"geofence {axis}: min {lo} must be < max {hi}")
        if not self.geofence_min_ned_m[2] < 0.0 <= self.geofence_max_ned_m[2]:
            raise ValueError("geofence must contain the ground (min z < 0 <= max z)")
        if not self.battery_warn_v >= self.battery_refuse_arm_v >= self.battery_land_v:
            raise ValueError(
                f"battery thresholds must be in order battery_warn_v ({self.battery_warn_v:g})"
                f" >= battery_refuse_arm_v ({self.battery_refuse_arm_v:g}) >= battery_land_v "
                f"({self.battery_land_v:g}): otherwise a flight may start that must land at "
                "once")
        return self


class RecorderConfig(_Model):
    """Flight recorder.

    Attributes
    ----------
    directory : Path or None
        Where flight files go (one per flight, ``<vehicle>-<UTC time>.flight``); None = off.
    flush_interval_s : float
        Buffered records are written and flushed at least this often (wall time, ≤ 1 s).
    min_free_mb : float
        ``arm`` is refused unless the recorder's file system has this much free space
        (MB; a 10-minute flight at 200 Hz is 26 MB, format 3).
    on_failure : {"continue", "land", "kill"}
        What a flight does when the recorder fails mid-flight (disk full, folder gone, a
        write error): ``continue`` (default, as PX4 and ArduPilot treat their logger: the
        log is not flight-critical, the failure is reported in ``status.recorder`` and an
        event), ``land``, or ``kill`` (motors off at once: only for a vehicle on a stand).
    """

    directory: Path | None = None
    flush_interval_s: float = Field(0.25, gt=0, le=1.0)
    min_free_mb: float = Field(64.0, ge=0)
    on_failure: Literal["continue", "land", "kill"] = "continue"


class LoopConfig(_Model):
    """The control loop.

    Attributes
    ----------
    spin_us : int
        Spin this long before each real-time deadline instead of sleeping (µs).
    lockstep_retransmit_s : float
        Lockstep: re-send the last command when the next state is this late (s, wall).
    gc_mode : {"freeze", "disable", "normal"}
        Garbage-collector policy in the loop thread.
    realtime_priority : int or "auto"
        ``SCHED_FIFO`` priority (1…99) for the loop thread on Linux, 0 = off (normal
        scheduling), ``"auto"`` = try ``SCHED_FIFO 10`` with a real-time backend (as the
        plant's ``--rt-priority auto``) and run normally with a lockstep one. Needs
        CAP_SYS_NICE or RLIMIT_RTPRIO; when refused the loop runs normally and
        ``status()["loop"]["realtime_priority"]`` says why.
    side_priority : int or "auto"
        ``SCHED_FIFO`` priority (1…99) that ``spider-hil serve`` gives the process's other
        threads (Zenoh's, the query workers, the publisher, the recorder's writer) once its
        vehicles fly, 0 = leave them at normal scheduling. ``"auto"`` (default) = one below
        the lowest priority a loop of the process was granted, and nothing when no loop
        runs real-time. A thread holding the interpreter's lock that other work preempts
        makes the loop wait for it (the lock has no priority inheritance); raised just
        below the loop, only real-time threads at its priority or above preempt it
        (docs/fleet.md, "Priorities"). Below ``realtime_priority`` when both are numbers
        (10 for ``"auto"``); the same for every vehicle of a fleet (it is the process's).
    switch_interval_us : int
        The interpreter's thread switch interval (``sys.setswitchinterval``, µs) set by the
        service: how long the loop thread can wait for the GIL when it wakes while another
        thread computes (Python's default is 5000); 0 leaves it alone.
    cpu : "off" or "auto" or int
        Pin the loop thread to a CPU (Linux). ``"off"`` (default): not pinned; in lockstep
        the backend and the plant then busy-poll on two CPUs (fastest with two free
        cores). ``"auto"``: with a lockstep backend the lowest CPU available — where
        ``spider-hil plant --lockstep --cpu auto`` runs too: a round trip on one CPU is a
        context switch, between two (virtual) CPUs a wake-up each way, so on a small or
        loaded machine this is the faster and steadier choice (``docs/BENCHMARKS.md``);
        with a real-time backend unpinned. Pinned, the lockstep backend does not busy-poll
        (that would take the CPU from the plant) unless its URI sets ``spin_us``.
    scheduler : {"own", "shared"}
        ``"own"`` (default): the vehicle's loop has a thread of its own. ``"shared"``: the
        vehicles of one ``spider-hil serve`` that say so are ticked by one loop thread, in
        turn (:mod:`bridge.flight.scheduler`): a fleet of many vehicles in one process then
        never hands the interpreter's lock over in the middle of a tick (docs/fleet.md).
        They share one control period, one kind of link and one ``[loop]`` section.
    processes : int or "auto"
        How many processes fly a fleet (``[[vehicles]]``): 1 (default) is one process for
        all; K > 1 splits the vehicles, in the file's order, into K shares of nearly equal
        size, each flown by a ``serve`` child process of its own (its own interpreter,
        loop and Zenoh session), joined behind the parent's one Zenoh endpoint
        (:mod:`bridge.tools.shares`, docs/fleet.md); ``"auto"`` = one per CPU the process
        may run on, at most one per vehicle. Every vehicle of a fleet gives the same value.
        Not with Zenoh authentication or TLS (``zenoh.users``, ``users_file``, ``tls``).
    """

    spin_us: int = Field(300, ge=0, le=4000)
    lockstep_retransmit_s: float = Field(0.02, gt=0, le=1.0)
    gc_mode: Literal["freeze", "disable", "normal"] = "freeze"
    switch_interval_us: int = Field(500, ge=0, le=100_000)
    realtime_priority: Literal["auto"] | Annotated[int, Field(ge=0, le=99)] = 0
    side_priority: Literal["auto"] | Annotated[int, Field(ge=0, le=98)] = "auto"
    cpu: Literal["off", "auto"] | Annotated[int, Field(ge=0, le=4095)] = "off"
    scheduler: Literal["own", "shared"] = "own"
    processes: Literal["auto"] | Annotated[int, Field(ge=1, le=256)] = 1

    @model_validator(mode="after")
    def _side_below_loop(self) -> LoopConfig:
        loop = AUTO_RT_PRIORITY if self.realtime_priority == "auto" else self.realtime_priority
        side = self.side_priority
        if isinstance(side, int) and side > 0 and (loop == 0 or side >= loop):
            raise ValueError(f"side_priority = {side} is not below the loop's "
                             f"realtime_priority ({loop}): a side thread at the loop's "
                             "priority or above delays its ticks; give it less, or 0")
        return self


class ServiceConfig(_Model):
    """Everything ``spider-hil serve`` needs.

    Attributes
    ----------
    vehicle : str
        Vehicle id, a single key chunk (``spider1``).
    backend : str
        Backend URI (``sim+udp://127.0.0.1:14560?lockstep=1``, ``spider+udp://…``).
    gains : Path
        Gain-table file.
    """

    vehicle: str = Field("spider1", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    backend: str = "sim+udp://127.0.0.1:14560"
    gains: Path = DEFAULT_GAINS
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    telemetry: TelemetryConfig = Field(default_factory=TelemetryConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    recorder: RecorderConfig = Field(default_factory=RecorderConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)

    @field_validator("backend")
    @classmethod
    def _uri(cls, v: str) -> str:
        if not re.match(r"^[a-z][a-z0-9+.-]*://[^/?#]+", v):
            raise ValueError(f"backend URI {v!r} must look like sim+udp://HOST:PORT")
        return v

    @model_validator(mode="after")
    def _lands_inside_the_relay_cap(self) -> ServiceConfig:
        # The real drone's relay cuts the motors RELAY_MAX_FLIGHT_S after arming, whatever
        # we do: the service's max flight time must leave room for the worst landing.
        # (the software plant's sensors profile, on loopback, has no such cap)
        host = urllib.parse.urlsplit(self.backend).hostname or ""
        drone = self.backend.startswith("spider+udp://") and not is_loopback(host)
        z = self.zenoh
        if drone and z.users_file is None and not z.users and not z.insecure:
            raise ValueError(
                "a real-drone backend (spider+udp off loopback) needs Zenoh authentication: "
                "set [zenoh] users_file and users (docs/zenoh-api.md, \"Roles\"), or "
                "insecure = true to let every client that reaches the endpoint steer it")
        if drone:
            s = self.safety
            land = s.landing_time_s()
            limit = RELAY_MAX_FLIGHT_S - land
            if "max_flight_time_s" not in s.model_fields_set and limit > 0:
                # not configured: derived, the longest flight that still lands in time
                derived = s.model_copy(update={"max_flight_time_s": math.floor(limit * 10) / 10})
                object.__setattr__(self, "safety", derived)
                return self
            if s.max_flight_time_s > limit:
                raise ValueError(
                    f"safety.max_flight_time_s {s.max_flight_time_s:g} s cannot land in time: "
                    f"the onboard relay cuts the motors {RELAY_MAX_FLIGHT_S:g} s after "
                    f"arming and the worst landing takes {land:.1f} s (from the geofence "
                    f"ceiling {s.ceiling_altitude_m:g} m at landing_speed_mps "
                    f"{s.landing_speed_mps:g}); use at most {max(limit, 0.0):.1f} s, or a "
                    "lower ceiling / faster landing")
        return self


_SECTIONS = {name for name, f in ServiceConfig.model_fields.items()
             if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel)}
_TOP = set(ServiceConfig.model_fields) - _SECTIONS
_FILE_PATHS = (("gains",), ("recorder", "directory"), ("zenoh", "users_file"),
               *(("zenoh", "tls", k) for k in TlsConfig.model_fields if k != "enable_mtls"))


def _env_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def _env_layer(env: Mapping[str, str]) -> dict:
    out: dict[str, Any] = {}
    for name, raw in env.items():
        if not name.upper().startswith(ENV_PREFIX):
            continue
        rest = name[len(ENV_PREFIX):].lower()
        if "__" in rest:
            section, _, field = rest.partition("__")
            if section not in _SECTIONS:
                continue
            if "__" in field:
                sub, _, leaf = field.partition("__")
                out.setdefault(section, {}).setdefault(sub, {})[leaf] = _env_value(raw)
            else:
                out.setdefault(section, {})[field] = _env_value(raw)
        elif rest in _TOP:
            out[rest] = raw
    return out


def _merge(base: dict, top: Mapping) -> dict:
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _undot(overrides: Mapping) -> dict:
    out: dict[str, Any] = {}
    for k, v in overrides.items():
        if v is None:
            continue
        parts = str(k).split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        if isinstance(v, Mapping):
            d[parts[-1]] = _merge(d.get(parts[-1], {}), _undot(v))
        else:
            d[parts[-1]] = v
    return out


def _resolve_paths(layer: dict, base: Path) -> None:
    for path in _FILE_PATHS:
        d = layer
        for p in path[:-1]:
            d = d.get(p) if isinstance(d, dict) else None
            if d is None:
                break
        if isinstance(d, dict) and isinstance(d.get(path[-1]), str):
            p = Path(d[path[-1]]).expanduser()
            d[path[-1]] = p if p.is_absolute() else base / p


def _format_error(exc: ValidationError, source: str) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        got = err.get("input")
        shown = "" if isinstance(got, dict | list) or err["type"] == "missing" else \
            f" (got {got!r})"
        lines.append(f"{loc}: {msg}{shown}")
    return f"{source}: " + "; ".join(lines)


def _layers(path: Path | None, overrides: Mapping | None,
            env: Mapping[str, str] | None) -> tuple[dict, dict, dict, str]:
    """The file's table, the environment's and the overrides' (paths resolved), and the
    name of their source for error messages."""
    env = os.environ if env is None else env
    data: dict[str, Any] = {}
    source = "configuration"
    if path is not None:
        path = Path(path)
        source = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config file: {exc.strerror}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
        _resolve_paths(data, path.resolve().parent)
        for table in data.get("vehicles", []) if isinstance(data.get("vehicles"), list) else []:
            if isinstance(table, dict):
                _resolve_paths(table, path.resolve().parent)
    env_layer = _env_layer(env)
    _resolve_paths(env_layer, Path.cwd())
    over = _undot(overrides or {})
    _resolve_paths(over, Path.cwd())
    if env_layer:
        source += " + environment"
    if over:
        source += " + overrides"
    return data, env_layer, over, source


def load_config(path: Path | None = None, overrides: Mapping | None = None,
                env: Mapping[str, str] | None = None) -> ServiceConfig:
    """Load and validate the configuration of one vehicle's service.

    Parameters
    ----------
    path : Path or None
        TOML file; None = defaults only.
    overrides : mapping or None
        Highest-precedence values, nested (``{"safety": {"max_tilt_rad": 0.5}}``) or dotted
        (``{"safety.max_tilt_rad": 0.5}``); None values are ignored (unset CLI flags).
    env : mapping or None
        Environment (default ``os.environ``); see the module docstring for the rule.

    Returns
    -------
    ServiceConfig

    Raises
    ------
    ConfigError
        Unreadable file, TOML syntax error, a field that fails validation (named), or a
        file naming a fleet (``[[vehicles]]``: use :func:`load_fleet_config`).
    """
    data, env_layer, over, source = _layers(path, overrides, env)
    if "vehicles" in data:
        raise ConfigError(f"{source}: names a fleet ([[vehicles]]); load it with "
                          "load_fleet_config")
    return _service((data, env_layer, over), source)


def _service(layers: tuple[Mapping, ...], source: str) -> ServiceConfig:
    """The layers merged in order (later wins) and validated; errors name ``source``."""
    merged: dict = {}
    for layer in layers:
        merged = _merge(merged, layer)
    try:
        return ServiceConfig.model_validate(merged)
    except ValidationError as exc:
        raise ConfigError(_format_error(exc, source)) from None


class FleetConfig(_Model):
    """The vehicles one ``spider-hil serve`` process flies, sharing one Zenoh session.

    Attributes
    ----------
    vehicles : tuple of ServiceConfig
        One per vehicle, in the file's order; ids and backend endpoints are distinct, and
        every vehicle has the same ``zenoh`` section (the process has one session).
    """

    vehicles: tuple[ServiceConfig, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _one_of_each(self) -> FleetConfig:
        seen: dict[str, int] = {}
        ends: dict[str, str] = {}
        for i, v in enumerate(self.vehicles):
            if v.vehicle in seen:
                raise ValueError(f"vehicles[{i}]: vehicle id {v.vehicle!r} is also "
                                 f"vehicles[{seen[v.vehicle]}]'s: an id names one vehicle")
            seen[v.vehicle] = i
            end = urllib.parse.urlsplit(v.backend).netloc
            if end in ends:
                raise ValueError(f"vehicles[{i}] ({v.vehicle}): backend endpoint {end} is "
                                 f"also {ends[end]}'s: one link, one controller")
            ends[end] = v.vehicle
            if v.loop.scheduler == "shared":
                first = next(w for w in self.vehicles if w.loop.scheduler == "shared")
                if v.loop != first.loop:
                    raise ValueError(f"vehicles[{i}] ({v.vehicle}): a [loop] of its own, but "
                                     f"the vehicles of a shared loop ({first.vehicle}, …) are "
                                     "ticked by one thread: give them one [loop] section")
            if v.zenoh != self.vehicles[0].zenoh:
                raise ValueError(f"vehicles[{i}] ({v.vehicle}): a zenoh section of its own; "
                                 "the fleet shares one session: set [zenoh] once, at the top")
            if v.loop.side_priority != self.vehicles[0].loop.side_priority:
                raise ValueError(f"vehicles[{i}] ({v.vehicle}): loop.side_priority = "
                                 f"{v.loop.side_priority!r}, but {self.vehicles[0].vehicle}'s "
                                 f"is {self.vehicles[0].loop.side_priority!r}: it is the "
                                 "process's, so set it once, at the top")
            if v.loop.processes != self.vehicles[0].loop.processes:
                raise ValueError(f"vehicles[{i}] ({v.vehicle}): loop.processes = "
                                 f"{v.loop.processes!r}, but {self.vehicles[0].vehicle}'s is "
                                 f"{self.vehicles[0].loop.processes!r}: it counts the "
                                 "fleet's processes, so set it once, at the top")
        zc = self.zenoh
        if self.vehicles[0].loop.processes != 1 and (zc.users or zc.users_file or zc.tls):
            raise ValueError("loop.processes splits the fleet into processes joined by an "
                             "unauthenticated loopback router, so it cannot be used with "
                             "zenoh.users, users_file or tls: run one `serve` per share "
                             "behind a `spider-hil router` that holds the users")
        return self

    @property
    def zenoh(self) -> ZenohConfig:
        """The session's configuration (the same in every vehicle)."""
        return self.vehicles[0].zenoh


def load_fleet_config(path: Path | None = None, overrides: Mapping | None = None,
                      env: Mapping[str, str] | None = None) -> FleetConfig:
    """Load and validate a service configuration that may name several vehicles.

    A file with ``[[vehicles]]`` tables is a fleet: its top-level fields and sections are
    every vehicle's defaults, and each table sets that vehicle's own (at least ``vehicle``
    and ``backend``; any field or section but ``zenoh``). Precedence, later wins: defaults
    < the file's top level < the vehicle's table < environment < ``overrides``. A file
    without ``[[vehicles]]`` is a fleet of one, exactly :func:`load_config`'s.

    Parameters
    ----------
    path, overrides, env
        As :func:`load_config`. With a fleet, ``overrides`` may not set ``vehicle`` or
        ``backend`` (each names one vehicle).

    Returns
    -------
    FleetConfig

    Raises
    ------
    ConfigError
        As :func:`load_config`; a vehicle's error names it (``vehicles[1] (spider2):
        safety.max_tilt_rad: ...``); a repeated id or backend endpoint, a ``zenoh``
        section inside a vehicle, or a vehicle-naming override is refused.
    """
    data, env_layer, over, source = _layers(path, overrides, env)
    tables = data.pop("vehicles", None)
    if tables is None:
        return FleetConfig(vehicles=(_service((data, env_layer, over), source),))
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict)
                                                              for t in tables):
        raise ConfigError(f"{source}: vehicles: expected one or more [[vehicles]] tables")
    for name in ("vehicle", "backend"):
        if name in over or name in env_layer:
            raise ConfigError(f"{source}: {name} is set for the whole fleet (a command-line "
                              f"flag or {ENV_PREFIX}{name.upper()}), but each of the "
                              f"{len(tables)} [[vehicles]] names its own")
    vehicles = []
    for i, table in enumerate(tables):
        label = f"vehicles[{i}]" + (f" ({table['vehicle']})" if "vehicle" in table else "")
        for name in ("vehicle", "backend"):
            if name not in table:
                raise ConfigError(f"{source}: {label}: {name} missing (each vehicle names "
                                  "its own id and backend)")
        if "zenoh" in table:
            raise ConfigError(f"{source}: {label}: a zenoh section of its own; the fleet "
                              "shares one session: set [zenoh] once, at the top")
        vehicles.append(_service((data, table, env_layer, over), f"{source}: {label}"))
    try:
        return FleetConfig(vehicles=tuple(vehicles))
    except ValidationError as exc:
        raise ConfigError(_format_error(exc, source)) from None
