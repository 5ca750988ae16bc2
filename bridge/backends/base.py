"""The backend interface of the control loop, and the registry of backends by URI scheme.

A backend is one link to one vehicle: the software plant (``sim+udp://``), the real drone
(``spider+udp://``). The loop never knows which: it asks for the newest observation, turns
it into a state estimate with the backend's estimator, and sends a command.

Rules (Crazyflie-style drivers, made stricter):

- a backend is chosen by the URI's scheme from a registry; an unknown scheme is an error;
- constructors parse and validate only — they never block and open no socket;
- :meth:`Backend.open` has a timeout and raises :class:`BackendError` with a clear reason;
- every backend is a context manager (``with create_backend(uri) as b: ...``).
"""

from __future__ import annotations

import dataclasses
import math
import urllib.parse
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from spider_hil.airframe import ROLLING_SPIDER, Airframe
from spider_hil.samples import SensorFrame

if TYPE_CHECKING:
    from spider_link.control import ControllerId

__all__ = [
    "Backend",
    "BackendBase",
    "BackendError",
    "Estimator",
    "IdentityEstimator",
    "LinkHealth",
    "Observation",
    "VehicleStatus",
    "register_backend",
    "create_backend",
    "available_schemes",
    "parse_uri",
    "parse_query",
    "query_flag",
    "query_number",
]


class BackendError(RuntimeError):
    """A backend could not be created, opened or used; the message says why."""


@dataclasses.dataclass
class Observation:
    """The newest thing the vehicle told us.

    Attributes
    ----------
    t_s : float
        Vehicle time of the observation (s): plant time for the sim, sensor time for the
        drone.
    recv_ns : int
        Local monotonic time it arrived (ns), always — trusted or not.
    x : ndarray, shape (12,) or None
        Full state, docs/model.md §1 order, when the link carries truth (``sim+udp`` truth profile);
        None for sensor-level links.
    sensors : SensorFrame or None
        The sensor samples that arrived since the previous observation, for sensor-level
        links (the estimator reads them); None for truth links.
    link_trusted : bool
        False when the backend distrusts the link that brought it (an unhealthy estimator
        past its grace, a relay that reports a cut). The estimator still reads it (a
        failsafe landing flies on the best estimate), but every freshness judgement — the
        arming check, hold/stop in FAILSAFE, the link-timeout FAILSAFE itself — treats it
        as if it had not arrived: a link that is only distrusted fails exactly like a
        silent one.
    """

    t_s: float
    recv_ns: int
    x: np.ndarray | None = None
    sensors: SensorFrame | None = None
    link_trusted: bool = True


@dataclasses.dataclass
class LinkHealth:
    """Link quality as the backend measures it (published in ``status``)."""

    connected: bool = False
    rx_packets: int = 0
    tx_packets: int = 0
    rx_dropped: int = 0
    bad_signatures: int = 0
    last_rx_age_s: float = float("inf")
    rtt_ms: float | None = None
    loss_pct: float | None = None

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if d["last_rx_age_s"] == float("inf"):
            d["last_rx_age_s"] = None
        return d


@runtime_checkable
class Estimator(Protocol):
    """Turns observations into the 12-state estimate the controller needs."""

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Forget everything; optionally start from ``x0`` (12,)."""
        ...

    def update(self, obs: Observation, u_prev: np.ndarray) -> np.ndarray:
        """Fold in ``obs`` (and the last command ``u_prev``, ω² (4,)); return x̂ (12,)."""
        ...

    def health(self) -> dict:
        """Estimator health (innovation checks, silent sensors) for ``status``."""
        ...


class IdentityEstimator:
    """Estimator for truth links: the observation's state is the estimate."""

    def __init__(self) -> None:
        self._x = np.zeros(12)

    def reset(self, x0: np.ndarray | None = None) -> None:
        self._x[:] = 0.0 if x0 is None else x0

    def update(self, obs: Observation, u_prev: np.ndarray) -> np.ndarray:
        if obs.x is None:
            raise BackendError("identity estimator needs a truth observation (x)")
        self._x[:] = obs.x
        return self._x

    def health(self) -> dict:
        return {"kind": "identity", "ok": True}


@dataclasses.dataclass(slots=True)
class VehicleStatus:
    """What the vehicle says about itself (``HEARTBEAT``, ``SYS_STATUS``, control reports;
    docs/protocol.md, "Vehicle status" and "Control authority").

    Attributes
    ----------
    mode : str or None
        ``DISARMED``, ``ARMED`` or ``CUT`` from the vehicle's ``HEARTBEAT.custom_mode``
        (None before one arrived, or from a vehicle that does not report it).
    cut_reasons : list of str
        Why the motors are cut (latched until a disarmed command).
    battery_v : float or None
        Battery voltage (V) from ``SYS_STATUS``.
    battery_current_a : float or None
        Battery current (A), where the vehicle reports it.
    battery_remaining_pct : int or None
        Remaining charge (%), where the vehicle reports it (the plant; not the relay).
    battery_rx_ns : int
        Local time the newest ``SYS_STATUS`` arrived (ns; 0 never).
    owner : spider_link.control.ControllerId or None
        The controller that owns the vehicle, from the newest control report (None: no
        report, i.e. we own it or it is free).
    owner_armed : bool
        The owner's motors were armed at the newest report.
    owner_report_ns : int
        Local time of the newest control report (ns; 0 never).
    reports : int
        Control reports received.
    """

    mode: str | None = None
    cut_reasons: list[str] = dataclasses.field(default_factory=list)
    battery_v: float | None = None
    battery_current_a: float | None = None
    battery_remaining_pct: int | None = None
    battery_rx_ns: int = 0
    owner: ControllerId | None = None
    owner_armed: bool = False
    owner_report_ns: int = 0
    reports: int = 0


@runtime_checkable
class Backend(Protocol):
    """One link to one vehicle: everything the loop, the service and the API server use.

    :class:`BackendBase` gives every member past the core (``open`` … ``health``) a
    default that means "this link has none of it", so a backend implements only what its
    vehicle has.

    Attributes
    ----------
    uri : str
        The URI it was created from.
    lockstep : bool
        True when the vehicle owns the clock: the loop then waits for each new state
        (:meth:`wait`) instead of the wall clock.
    period_s : float
        Control period (s), 0.005.
    run_id : int
        The vehicle's run, incremented when the backend sees it restart (a battery swap):
        the loop then resets the estimator and the controller.
    watchdog_s : float
        The vehicle's command watchdog (s): a stall of the loop longer than this means the
        vehicle has cut its motors (``inf``: it has none).
    retransmit_s : float
        Lockstep re-send interval (s) of the last command while the answer is late; the
        service caps it (``loop.lockstep_retransmit_s``). Unused by a backend that does not
        re-send.
    vehicle : VehicleStatus or None
        What the vehicle says about itself (battery, its own cut); None when it says
        nothing.
    mocap_input : bool
        Whether :meth:`feed_mocap` fuses motion capture; the server counts poses sent to
        a backend without it as ignored.
    link_id : int
        Our signing link id, set by the service before :meth:`open` (one stable MAVLink
        identity per host and vehicle, docs/protocol.md, "Control authority"); unused by a
        link without one.
    """

    uri: str
    lockstep: bool
    period_s: float
    run_id: int
    watchdog_s: float
    retransmit_s: float
    vehicle: VehicleStatus | None
    mocap_input: bool
    link_id: int

    def open(self, timeout_s: float = 5.0) -> None:
        """Connect; raise :class:`BackendError` if the vehicle does not answer in time."""
        ...

    def close(self) -> None:
        """Release sockets and threads; idempotent."""
        ...

    def poll(self) -> Observation | None:
        """The newest observation since the last call, or None (never blocks)."""
        ...

    def wait(self, timeout_s: float) -> Observation | None:
        """Lockstep: block up to ``timeout_s`` for the next observation; None on timeout."""
        ...

    def send(self, t_s: float, u_omega_sq: np.ndarray, armed: bool) -> None:
        """Command ω² (4,) (rad²/s²) for vehicle time ``t_s``; ``armed`` False cuts motors."""
        ...

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Restart the vehicle's run where it supports it (the software plant); raise
        :class:`BackendError` where it does not."""
        ...

    def make_estimator(self, airframe: Airframe = ROLLING_SPIDER) -> Estimator:
        """The estimator that fits this link (identity for truth links); a model-based one
        models ``airframe`` — the gain table's, what the service believes it flies."""
        ...

    def health(self) -> LinkHealth:
        """Current link health."""
        ...

    def loop_started(self) -> None:
        """The control loop runs from now (called once, in the loop thread): what the
        backend measured before, while nobody drained the link, is not the link's."""
        ...

    def pop_notices(self) -> list[str]:
        """Link notices since the last call (rejected messages, restarts, …) for the
        service's event stream."""
        ...

    def arm_allowed(self) -> tuple[bool, str]:
        """May the vehicle arm now, as far as the link can tell? ``(True, "")`` or
        ``(False, reason)``."""
        ...

    def vehicle_cut(self) -> str | None:
        """The vehicle reports its motors cut: why; None otherwise."""
        ...

    def kill_now(self) -> bool:
        """Send the vehicle's own kill (obeyed whoever owns it); False when not sent."""
        ...

    def share_cpu_with_plant(self) -> None:
        """The loop thread shares its CPU with the plant (``loop.cpu``): do not busy-wait."""
        ...

    def readable_fd(self) -> int | None:
        """A file descriptor that turns readable when :meth:`poll` may hand out something
        new (a lockstep shared loop polls only the vehicles whose descriptor is ready, with
        one ``poll`` for all of them); None: poll this vehicle at every pass."""
        ...

    def link_counters(self) -> dict:
        """What the link's edge dropped, for ``status.link`` (empty: nothing counted)."""
        ...

    def link_stats(self) -> dict:
        """Measured link quality, for ``status.link`` (empty: nothing measured)."""
        ...

    def control_status(self) -> dict | None:
        """``status.link.control``: who controls the vehicle (None: no control authority
        on this link)."""
        ...

    def battery(self) -> dict | None:
        """``status.battery`` (None: the vehicle reports no battery)."""
        ...

    def feed_mocap(self, t_s: float, pos_ned_m, q_wxyz) -> None:
        """Hand a motion-capture pose to the next observation (when :attr:`mocap_input`);
        raise ``ValueError`` for a pose that fails the edge checks."""
        ...

    def __enter__(self) -> Backend: ...

    def __exit__(self, *exc) -> None: ...


class BackendBase:
    """Defaults for every :class:`Backend` member past the core: a link with no vehicle
    status, no link measurements, no control authority, no kill of its own and no mocap.

    Subclasses set ``uri``, ``lockstep`` and ``period_s`` and implement ``open``,
    ``close``, ``poll``, ``wait``, ``send``, ``make_estimator`` and ``health``.
    """

    uri: str
    lockstep: bool = False
    period_s: float = 0.005
    run_id: int = 0
    watchdog_s: float = math.inf
    retransmit_s: float = math.inf
    vehicle: VehicleStatus | None = None
    mocap_input: bool = False
    link_id: int = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Nothing to release."""

    def reset(self, x0: np.ndarray | None = None) -> None:
        """This vehicle has no reset."""
        raise BackendError(f"backend {self.uri} cannot reset its vehicle")

    def loop_started(self) -> None:
        """Nothing measured before the loop."""

    def pop_notices(self) -> list[str]:
        """No notices."""
        return []

    def arm_allowed(self) -> tuple[bool, str]:
        """The link sets no arming condition of its own."""
        return True, ""

    def vehicle_cut(self) -> str | None:
        """The vehicle reports no cut."""
        return None

    def kill_now(self) -> bool:
        """No kill of the vehicle's own: not sent."""
        return False

    def share_cpu_with_plant(self) -> None:
        """No busy-waiting to give up."""

    def readable_fd(self) -> int | None:
        """No descriptor to wait on: polled at every pass."""
        return None

    def link_counters(self) -> dict:
        """Nothing counted."""
        return {}

    def link_stats(self) -> dict:
        """Nothing measured."""
        return {}

    def control_status(self) -> dict | None:
        """No control authority on this link."""
        return None

    def battery(self) -> dict | None:
        """No battery reported."""
        return None

    def feed_mocap(self, t_s: float, pos_ned_m, q_wxyz) -> None:
        """No motion-capture input (``mocap_input`` is False): never called by the server."""
        raise BackendError(f"backend {self.uri} takes no motion capture")


_REGISTRY: dict[str, Callable[[urllib.parse.SplitResult, str], Backend]] = {}


def register_backend(scheme: str):
    """Class/function decorator: register a backend factory for ``scheme``.

    The factory is called as ``factory(parsed_uri, uri)`` and must not block.
    """

    def deco(factory):
        if scheme in _REGISTRY:
            raise ValueError(f"backend scheme {scheme!r} registered twice")
        _REGISTRY[scheme] = factory
        return factory

    return deco


def _load_builtin() -> None:
    # Importing a backend module registers it. Missing modules simply are not available.
    import importlib

    for mod in ("bridge.backends.sim_udp", "bridge.backends.spider_udp"):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise


def available_schemes() -> list[str]:
    """The registered schemes, sorted."""
    _load_builtin()
    return sorted(_REGISTRY)


def parse_uri(uri: str) -> urllib.parse.SplitResult:
    """Split a backend URI, requiring ``scheme://host:port``."""
    parts = urllib.parse.urlsplit(uri)
    if not parts.scheme or "://" not in uri:
        raise BackendError(f"backend URI {uri!r} has no scheme (expected e.g. "
                           "sim+udp://127.0.0.1:14560)")
    try:
        port = parts.port
    except ValueError as exc:
        raise BackendError(f"backend URI {uri!r}: {exc}") from None
    if not parts.hostname or port is None:
        raise BackendError(f"backend URI {uri!r} needs HOST:PORT")
    return parts


def parse_query(parts: urllib.parse.SplitResult, uri: str, known: set[str] | frozenset[str]
                ) -> dict[str, str]:
    """The URI's query as ``{name: value}``, strictly: no path, no unknown or repeated names.

    Raises
    ------
    BackendError
        Naming the URI and what is wrong with it.
    """
    if parts.path not in ("", "/"):
        raise BackendError(f"backend URI {uri!r}: unexpected path {parts.path!r}")
    try:
        query = urllib.parse.parse_qs(parts.query, keep_blank_values=True,
                                      strict_parsing=bool(parts.query))
    except ValueError as exc:
        raise BackendError(f"backend URI {uri!r}: bad query: {exc}") from None
    unknown = sorted(set(query) - set(known))
    if unknown:
        raise BackendError(f"backend URI {uri!r}: unknown parameter(s) "
                           f"{', '.join(unknown)}; known: {', '.join(sorted(known))}")
    for k, vals in query.items():
        if len(vals) != 1:
            raise BackendError(f"backend URI {uri!r}: {k} given {len(vals)} times")
    return {k: v[0] for k, v in query.items()}


_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def query_flag(query: dict[str, str], name: str, default: bool, uri: str) -> bool:
    """A boolean query parameter (``1/0/true/false/yes/no/on/off``) of :func:`parse_query`'s
    result, or ``default`` when absent.

    Raises
    ------
    BackendError
        Any other value, naming the URI and the parameter.
    """
    if name not in query:
        return default
    v = query[name]
    s = v.strip().lower()
    if s in _TRUE:
        return True
    if s in _FALSE:
        return False
    raise BackendError(f"backend URI {uri!r}: {name}={v!r} must be 0/1/true/false")


def query_number(query: dict[str, str], name: str, default: float, lo: float, hi: float,
                 uri: str) -> float:
    """A numeric query parameter within ``[lo, hi]``, or ``default`` when absent.

    Raises
    ------
    BackendError
        Not a number, or out of range, naming the URI, the parameter and the range.
    """
    if name not in query:
        return default
    try:
        val = float(query[name])
    except ValueError:
        val = math.nan
    if not lo <= val <= hi:
        raise BackendError(f"backend URI {uri!r}: {name} must be a number in "
                           f"{lo:g}..{hi:g}, got {query[name]!r}")
    return val


def create_backend(uri: str) -> Backend:
    """Create (not open) the backend for ``uri``; unknown schemes are an error."""
    _load_builtin()
    parts = parse_uri(uri)
    factory = _REGISTRY.get(parts.scheme)
    if factory is None:
        raise BackendError(f"unknown backend scheme {parts.scheme!r} in {uri!r}; known: "
                           f"{', '.join(sorted(_REGISTRY)) or 'none'}")
    return factory(parts, uri)
