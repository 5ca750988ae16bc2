"""The plant in-process: the Plant/Vehicle API, disturbances and motor lag against the
offline model, and the command line's one-line errors."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from sim_backend.driver import LockstepDriver
from sim_backend.plant import Plant, PlantConfig, Vehicle
from spider_hil.airframe import ROLLING_SPIDER as AF
from spider_hil.airframe import Airframe
from spider_hil.cli import main as cli_main
from spider_hil.model import plant_step
from spider_link import codec as C
from spider_link.codec import MavCodec

pytestmark = pytest.mark.timeout(120)
HOVER = AF.hover_omega_sq / AF.omega_sq_max


def _cmds(n):
    k = np.arange(n)[:, None]
    return (HOVER * (1.04 + 0.01 * np.sin(k / 9.0 + np.arange(4)))).astype(np.float32)


@pytest.mark.parametrize("physics", ["fast", "reference"])
def test_in_process_plant_wind_and_motor_lag_match_offline(physics):
    af = Airframe(**{**AF.fingerprint(), "motor_tau_s": 0.03})
    wind = (0.02, -0.01, 0.005)
    cfg = PlantConfig(port=0, lockstep=True, airframe=af, wind_ned_n=wind, physics=physics,
                      initial_pose=(0.0, 0.0, -1.0, 0.2))
    stop = threading.Event()
    with Plant(cfg) as plant:
        th = threading.Thread(target=plant.serve_forever, args=(stop,), daemon=True)
        th.start()
        try:
            with LockstepDriver(plant.addresses[0]) as d:
                d.handshake()
                cmds = _cmds(150)
                for c in cmds:
                    d.step(c)
        finally:
            stop.set()
            th.join(10)
        assert not th.is_alive()
        assert plant.stats()["total"]["steps"] == 150
    x = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.2] + [0.0] * 6)
    w = np.zeros(4)
    for c in cmds:
        x, w = plant_step(x, c.astype(float) * af.omega_sq_max, 0.005, af,
                          force_ned_n=np.array(wind), omega_radps=w)
    assert abs(x[0]) > 1e-3  # the wind pushed it: the check below means something
    np.testing.assert_allclose(d.x, x, atol=2e-6, rtol=1e-6)  # float32 wire


def test_vehicle_api_counts_rejections_and_gust_is_seeded():
    cfg = PlantConfig(lockstep=True, gust_sigma_n=0.01, gust_tau_s=0.5, seed=3,
                      initial_pose=(0.0, 0.0, -1.0, 0.0))
    peer = MavCodec(255, 190)

    def fly(v, n=50):
        for _ in range(n):
            pkt = peer.encode(C.hil_actuator_controls(v.t_usec, [HOVER] * 4, True, True))
            assert v.handle(pkt, ("127.0.0.1", 9), 0)
        return list(v.x)

    a, b = Vehicle(0, cfg), Vehicle(0, cfg)
    assert fly(a) == fly(b)  # same seed, same gusts
    c = Vehicle(0, cfg.model_copy(update={"seed": 4}))
    assert fly(c) != fly(Vehicle(0, cfg))
    owner = ("127.0.0.1", 9)  # fly() claimed the vehicle from there: only it commands
    for u in ([float("nan")] * 4, [2.0] * 4):
        a.handle(peer.encode(C.hil_actuator_controls(a.t_usec, u, True, True)), owner, 0)
    a.handle(peer.encode(C.hil_actuator_controls(a.t_usec, [0.5] * 4, True, False)), owner, 0)
    a.handle(peer.encode(C.hil_actuator_controls(a.t_usec + 5000, [0.5] * 4, True, True)),
             owner, 0)
    # another address is not the owner: counted, never integrated
    a.handle(peer.encode(C.hil_actuator_controls(a.t_usec, [0.5] * 4, True, True)), ("h", 1), 0)
    s = a.stats
    assert (s.rejected_nan, s.rejected_range, s.mode_mismatch, s.future) == (1, 1, 1, 1)
    assert s.rejected == 4 and s.steps == 50 and s.not_owner == 1


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "k"
    bad.write_text("not hex")
    cases = [
        (["plant", "--sign", str(tmp_path / "missing")], "does not exist"),
        (["plant", "--sign", str(bad)], "64 hex"),
        (["plant", "--faults", "drop=x"], "not a number"),
        (["plant", "--wind", "1,2"], "expected 3 numbers"),
        (["plant", "--bind", "127.0.0.1:99999"], "out of range"),
        (["plant", "--initial-pose", "0,0,1,0"], "z must be <= 0"),
        (["plant", "--motor-tau", "-1"], "motor-tau"),
        (["netem", "--listen", "x:1", "--target", "127.0.0.1:1", "--drop", "150"],
         "less than or equal"),
    ]
    for argv, msg in cases:
        assert cli_main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, (argv, err)


def test_vehicles_bind_consecutive_ports():
    import socket

    for base in range(47000, 48000, 7):  # find 3 free consecutive ports
        socks = []
        try:
            for i in range(3):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        break
    with Plant(PlantConfig(port=base, vehicles=3, lockstep=True)) as plant:
        assert [p for _, p in plant.addresses] == [base, base + 1, base + 2]
        assert [v.system_id for v in plant.vehicles] == [1, 2, 3]
