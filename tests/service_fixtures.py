"""The real flight service behind the Zenoh API tests.

``bridge.flight.service.FlightService`` in-process (the tests reach into the edge's counters and
the service's state) on a lockstep software plant (``spider-hil plant`` subprocess),
wrapped by a real ``ZenohServer`` on a free loopback port, scouting off.

One plant and its services live for a test module; each test gets its own
``ZenohServer`` around them (its counters start at zero) and :func:`settle` brings the
vehicle back to DISARMED on the ground at the origin afterwards. The plant has one
controller per vehicle (docs/protocol.md, "Control authority"): every service here has a
vehicle of its own (``--vehicles N``).

Both sides run on one CPU (``--cpu auto`` and ``loop.cpu = "auto"``): a lockstep round
trip is then a context switch, nobody busy-polls, and the other CPU stays free for the
tests (the box has two).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import pytest
from stack import wait_until

from bridge.api.server import ZenohServer
from bridge.flight.config import load_config
from bridge.flight.service import FlightService
from sim_backend.testing import PlantProcess
from spider_link.udp import free_port

#: A lockstep plant sharing one CPU with the services' loops; an ideal battery (a lockstep
#: run drains it in plant time: a module's worth of hovering would refuse arming).
PLANT_ARGS = ["--lockstep", "--quiet", "--cpu", "auto", "--battery-minutes", "0"]

#: Flying modes, left by landing.
FLYING = ("TAKEOFF", "HOLD", "TRACKING", "LANDING", "FAILSAFE")


def plant(vehicles: int = 1) -> PlantProcess:
    """A lockstep plant with ``vehicles`` independent vehicles, to use as a context manager
    (entering starts it, leaving kills it)."""
    return PlantProcess([*PLANT_ARGS, "--vehicles", str(vehicles)])


def service_config(addr: tuple[str, int], vehicle: str = "spider1", **over):
    """The service's config: the plant vehicle at ``addr``, no Zenoh of its own."""
    o = {"backend": f"sim+udp://{addr[0]}:{addr[1]}?lockstep=1", "vehicle": vehicle,
         "loop.cpu": "auto", **over}
    return load_config(None, o, env={})


def flight_service(addr: tuple[str, int], vehicle: str = "spider1", **over) -> FlightService:
    """A FlightService for the plant vehicle at ``addr`` (not started)."""
    return FlightService(service_config(addr, vehicle, **over))


def start_service(addr: tuple[str, int], vehicle: str = "spider1", **over) -> FlightService:
    """A started FlightService whose link is fresh (``arm`` would be accepted)."""
    svc = flight_service(addr, vehicle, **over)
    try:
        svc.start(timeout_s=20)
        wait_until(lambda: svc.status()["link"]["fresh"], 20, f"{vehicle}: a fresh link")
    except BaseException:
        svc.stop()
        raise
    return svc


def started_on_shared_loop(addresses: list[tuple[str, int]], prefix: str, shared,
                           recorder_dir=None) -> list[FlightService]:
    """One started FlightService per plant vehicle at ``addresses`` (``<prefix><i>``), all
    ticked by the one ``shared`` loop (``bridge.flight.scheduler.SharedLoop``), in real
    time unless the plant is a lockstep one; each records its flights under
    ``recorder_dir / <vehicle>`` (None: no recorder)."""
    svcs = [FlightService(load_config(None, {
        "vehicle": f"{prefix}{i}", "backend": f"sim+udp://{h}:{p}",
        "recorder.directory": None if recorder_dir is None else str(recorder_dir / f"{prefix}{i}"),
        "loop.scheduler": "shared"}, env={}), scheduler=shared)
        for i, (h, p) in enumerate(addresses)]
    for svc in svcs:
        svc.start(timeout_s=30)
    return svcs


def counts(svc: FlightService) -> tuple[int, int]:
    """(accepted, rejected) commands the service counted: a command that reached it — even
    a malformed one — moves one of them."""
    c = svc.status()["commands"]
    return c["accepted"], c["rejected"]


def settle(svc: FlightService, timeout_s: float = 30.0) -> None:
    """Back to DISARMED, on the ground at the origin, with nothing left in its deques.

    Flying: land (on the ground it disarms); ARMED or KILLED: disarm; landed away from
    the origin: the plant's reset. Events and telemetry produced meanwhile are dropped, so
    the next test's server publishes only what that test does.
    """
    if svc.mode in FLYING:
        svc.submit("land")
        wait_until(lambda: svc.mode == "DISARMED" or svc.mode == "KILLED", timeout_s, "landed")
    if svc.mode != "DISARMED":
        r = svc.submit("disarm")
        assert r["ok"], r
    # a landing ends (DISARMED) a few millimetres up: wait until the vehicle rests on the
    # ground, or the next arm is refused ("vehicle not on the ground")
    wait_until(lambda: svc.status()["position_ned_m"][2] > -0.001, timeout_s, "on the ground")
    st = svc.status()
    if max(abs(v) for v in [*st["position_ned_m"], st["yaw_rad"] or 0.0]) > 0.001:
        r = svc.reset_vehicle((0.0, 0.0, 0.0, 0.0))  # landed elsewhere: back to the origin
        assert r["ok"], r
        wait_until(lambda: max(abs(v) for v in svc.status()["position_ned_m"]) < 0.001,
              timeout_s, "the vehicle at the origin")
    wait_until(lambda: svc.status()["link"]["fresh"], timeout_s, "a fresh link")
    svc.events.clear()
    svc.telemetry.clear()


def hover(v, altitude_m: float = 1.0) -> dict:
    """Through the client ``v``: arm, take off, wait for HOLD (the lockstep plant flies it
    in a fraction of a second); the HOLD sample."""
    assert v.arm()["ok"]
    assert v.takeoff(altitude_m)["ok"]
    return v.wait_for_mode("HOLD", timeout_s=30.0)


@contextlib.contextmanager
def zenoh_edge(svc, port: int | None = None, **zenoh_over) -> Iterator[tuple[ZenohServer, str]]:
    """A started ZenohServer around ``svc`` listening on ``port`` (free if None):
    ``(server, endpoint)``; ``zenoh_over`` are ``[zenoh]`` settings (``listen=[]`` and
    ``connect=[router]`` to serve through a router)."""
    port = free_port("tcp") if port is None else port
    over = {"vehicle": svc.vehicle_id,
            "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], **zenoh_over}}
    server = ZenohServer(svc, load_config(None, overrides=over, env={})).start()
    try:
        yield server, f"tcp/127.0.0.1:{port}"
    finally:
        server.stop()


# ---------------------------------------------------------------------------- fixtures
# Import the ones a module uses (``from service_fixtures import plant_vehicles, ...``):
# each importing module gets its own plant and services (module scope).

#: Plant vehicles of a module: 0 = spider1's, 1 = spider2's, 2 = for a service a test
#: starts (and stops) itself.
N_VEHICLES = 3


@pytest.fixture(scope="module")
def plant_vehicles() -> Iterator[list[tuple[str, int]]]:
    """The addresses of the module's plant vehicles (:data:`N_VEHICLES`)."""
    with plant(N_VEHICLES) as p:
        yield list(p.addresses)


@pytest.fixture(scope="module")
def service(plant_vehicles) -> Iterator[FlightService]:
    """The module's running FlightService ``spider1`` (no Zenoh of its own)."""
    svc = start_service(plant_vehicles[0], "spider1")
    try:
        yield svc
    finally:
        svc.stop()


@pytest.fixture(scope="module")
def service2(plant_vehicles) -> Iterator[FlightService]:
    """The module's running FlightService ``spider2`` (another plant vehicle)."""
    svc = start_service(plant_vehicles[1], "spider2")
    try:
        yield svc
    finally:
        svc.stop()


@pytest.fixture
def served(service) -> Iterator[tuple[FlightService, ZenohServer, str]]:
    """(service, server, endpoint): a fresh ZenohServer around the module's spider1 on a
    free port; afterwards the vehicle is settled (DISARMED at the origin)."""
    try:
        with zenoh_edge(service) as (server, ep):
            yield service, server, ep
    finally:
        settle(service)


@pytest.fixture
def settled(service) -> Iterator[FlightService]:
    """The module's spider1, settled after the test (for tests with their own servers)."""
    try:
        yield service
    finally:
        settle(service)


@pytest.fixture
def settled2(service, service2) -> Iterator[tuple[FlightService, FlightService]]:
    """(spider1, spider2), both settled after the test."""
    try:
        yield service, service2
    finally:
        settle(service)
        settle(service2)
