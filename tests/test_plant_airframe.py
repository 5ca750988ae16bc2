"""``spider-hil plant --airframe FILE.toml``: the software plant flies a non-nominal airframe.

- The ``[airframe]`` TOML (:func:`spider_hil.airframe.load_airframe_toml`): the keys and
  units of the gain-table specs, missing keys the Rolling Spider's, every bad file one clear
  line.
- The real ``spider-hil plant`` CLI: a bad file or a wrong count of ``--airframe`` for
  ``--vehicles N`` exits 2 with ``spider-hil plant: error: --airframe …``, no traceback.
- The demo flight (take-off → one figure-8 loop → landing, :func:`bridge.tools.demo.fly`) flown
  by the real FlightService over loopback Zenoh in lockstep, with the NOMINAL gain table,
  against one plant whose vehicles fly different airframes (``--airframe`` once per
  vehicle): the nominal one and a heavier one (mass +15 %, Izz +20 %) both land and track,
  and the service's status shows nothing of the airframe (it cannot know). The heavy
  example ``examples/airframe-heavy.toml`` (mass +15 %, Ct −10 %, Izz +20 %) does not take
  off with the nominal gains: a strict xfail that says why (``python -m bench airframe``
  flies it in full, also with a table built for it).
- The sensors profile: the heavier airframe's flight file records the raw IMU, and its
  specific force per commanded ω² in the hover is that airframe's ka/m, not the nominal.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import stack
from service_fixtures import PLANT_ARGS, start_service, zenoh_edge
from stack import wait_until

from bridge.api.client import Vehicle
from bridge.flight.recorder import read_flight
from bridge.tools.demo import ChildProcesses, fly
from bridge.tools.log import summarize
from sim_backend.cli import plant_airframes
from sim_backend.testing import PlantProcess
from spider_hil.airframe import (
    ROLLING_SPIDER,
    Airframe,
    AirframeFileError,
    airframe_toml,
    load_airframe_toml,
)
from spider_hil.cli import UserError

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parent.parent
HEAVY = REPO / "examples" / "airframe-heavy.toml"
EXE = [sys.executable, "-m", "spider_hil"]

#: The demo's flight (bridge/tools/demo.py ``main``): 2 m altitude, one 2 m × 2 m figure-8 loop of
#: period 10 s (62.8 s of plant time).
ALTITUDE_M, LOOPS, PERIOD_S, AMPLITUDE_M = 2.0, 1, 10.0, 2.0


# ------------------------------------------------------------------------- the TOML file

def test_the_heavy_example_is_the_documented_airframe():
    af = load_airframe_toml(HEAVY)
    n = ROLLING_SPIDER
    # the file's values are the nominal ones times these factors, to the digits written
    assert af.mass_kg / n.mass_kg == pytest.approx(1.15, rel=1e-12)
    assert af.ct / n.ct == pytest.approx(0.90, rel=1e-12)
    assert af.izz_kgm2 / n.izz_kgm2 == pytest.approx(1.20, rel=1e-12)
    # every key it leaves out keeps the Rolling Spider's value
    same = {k for k, v in af.fingerprint().items() if v == n.fingerprint()[k]}
    assert same == set(n.fingerprint()) - {"mass_kg", "ct", "izz_kgm2"}


def test_a_gain_table_spec_gives_its_airframe_and_an_airframe_round_trips(tmp_path):
    # gains/*.toml carry the same [airframe] table (empty there: the Rolling Spider)
    assert load_airframe_toml(REPO / "gains" / "exact.toml") == ROLLING_SPIDER
    af = Airframe(mass_kg=0.0731, ct=0.0101, motor_tau_s=0.015)
    p = tmp_path / "af.toml"
    p.write_text(airframe_toml(af, "identified 2026-12-20"))
    assert p.read_text().startswith("# identified 2026-12-20\n[airframe]\n")
    assert load_airframe_toml(p) == af


@pytest.mark.parametrize(("text", "reason"), [
    ("[airframe]\nmass = 0.07\n", "unknown [airframe] key(s) mass (known: "),
    ("[airframe]\nmass_kg = 0.0\n", "invalid [airframe]: mass_kg: Input should be greater "
                                    "than 0"),
    ("[airframe]\nmass_kg = -0.07\nct = nan\n", "invalid [airframe]: ct: "),
    ("[airframe]\nct = \"big\"\n", "invalid [airframe]: ct: Input should be a valid number"),
    ("mass_kg = 0.07\n", "mass_kg outside the [airframe] table"),
    ("name = \"x\"\n", "no [airframe] table"),
    ("airframe = 3\n", "[airframe] must be a table, got int"),
    ("[airframe\nmass_kg = 1\n", "not valid TOML: "),
])
def test_a_bad_airframe_table_is_one_clear_line(tmp_path, text, reason):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(AirframeFileError) as ei:
        load_airframe_toml(p)
    msg = str(ei.value)
    assert msg.startswith(reason) and "\n" not in msg, msg


def test_the_count_rule_and_motor_tau(tmp_path):
    light = tmp_path / "light.toml"
    light.write_text("[airframe]\nmass_kg = 0.06\n")
    files = [str(HEAVY), str(light), str(HEAVY)]
    assert plant_airframes([], 3) == [ROLLING_SPIDER]            # no file: every vehicle nominal
    assert plant_airframes(files[:1], 3) == [load_airframe_toml(HEAVY)]   # once: every vehicle
    got = plant_airframes(files, 3, motor_tau_s=0.02)          # N times: vehicle i, file i
    assert [a.mass_kg for a in got] == [0.0782, 0.06, 0.0782]
    assert all(a.motor_tau_s == 0.02 for a in got)             # --motor-tau overrides the file
    for n in (2, 4):
        with pytest.raises(UserError, match=f"given {n} times for 3 vehicle"):
            plant_airframes([str(HEAVY)] * n, 3)


def test_the_plant_cli_refuses_a_bad_airframe_file_with_exit_2(tmp_path):
    """Through the real ``spider-hil plant``: a missing file, a wrong key, a non-positive
    mass, and a count of ``--airframe`` that is neither 1 nor ``--vehicles``: exit 2, one
    line naming the file and the reason, no traceback."""
    (tmp_path / "typo.toml").write_text("[airframe]\nmass_kgs = 0.07\n")
    (tmp_path / "zero.toml").write_text("[airframe]\nmass_kg = 0\n")
    cases = [
        (["--airframe", "missing.toml"],
         "--airframe missing.toml: cannot read: No such file or directory"),
        (["--airframe", "typo.toml"], "--airframe typo.toml: unknown [airframe] key(s) mass_kgs"),
        (["--airframe", "zero.toml"],
         "--airframe zero.toml: invalid [airframe]: mass_kg: Input should be greater than 0"),
        (["--vehicles", "3", "--airframe", str(HEAVY), "--airframe", str(HEAVY)],
         "--airframe given 2 times for 3 vehicle(s)"),
    ]
    procs = [(subprocess.Popen([*EXE, "plant", "--bind", "127.0.0.1:0", "--lockstep", *args],
                               cwd=tmp_path, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True), reason)
             for args, reason in cases]                  # at once: four interpreter starts
    for p, reason in procs:
        _out, err = p.communicate(timeout=60)
        assert p.returncode == 2, (p.args, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        assert lines[0].startswith(f"spider-hil plant: error: {reason}"), lines[0]


# ----------------------------------------------------------------- flights through serve

def _flight(directory: Path):
    files = sorted(directory.glob("*.flight"))
    assert len(files) == 1, files
    return read_flight(files[0])


def _fly_demo(addr, vehicle: str, flights: Path, tmp: Path) -> tuple[dict, dict]:
    """The demo flight through a FlightService (nominal gains) on the plant vehicle at
    ``addr``, over its Zenoh edge; (status after landing, flight summary)."""
    svc = start_service(addr, vehicle, **{"recorder.directory": str(flights)})
    try:
        with zenoh_edge(svc) as (_server, ep), ChildProcesses(tmp) as none, \
                Vehicle(vehicle, connect=ep, timeout_s=5.0) as v:
            fly(v, none, ALTITUDE_M, LOOPS, PERIOD_S, AMPLITUDE_M, timeout_s=60.0)
            status = v.status()
    finally:
        svc.stop()
    fl = _flight(flights)
    s = summarize(fl)
    tracking = np.asarray(fl.modes) == "TRACKING"
    dz = fl.rows["x_obs"][tracking, 2].astype(float) - fl.rows["ref"][tracking, 2]
    s["last_10s_rms_z_m"] = float(np.sqrt(np.mean(dz[-2000:] ** 2)))  # the figure-8's end
    return status, s


def _strip_values(d):
    """The keys of a nested status (what it reports, not the values)."""
    if isinstance(d, dict):
        return {k: _strip_values(v) for k, v in d.items()}
    return None


#: A heavier airframe (the sensors-profile hover below): mass +15 %, Izz +20 %, Ct nominal
#: (hover ω² ×1.15).
HEAVIER = {"mass_kg": 0.0782, "izz_kgm2": 0.00016392}


def _airframe_file(tmp: Path, name: str, table: dict) -> Path:
    p = tmp / f"{name}.toml"
    p.write_text(airframe_toml(Airframe(**table), f"{name} (test airframe)"))
    return p


#: An airframe no rotor speed lifts: hover needs ω² ×2.2, the rotors reach ×1.96.
TOO_HEAVY = {"mass_kg": 0.068 * 2.2}


@pytest.fixture(scope="module")
def plant3(tmp_path_factory):
    """One lockstep plant, ``--airframe`` once per vehicle: 0 nominal, 1
    ``examples/airframe-heavy.toml``, 2 :data:`TOO_HEAVY`."""
    tmp = tmp_path_factory.mktemp("airframes")
    files = [_airframe_file(tmp, "nominal", {}), HEAVY,
             _airframe_file(tmp, "too-heavy", TOO_HEAVY)]
    with PlantProcess([*PLANT_ARGS, "--vehicles", "3",
                       *(a for f in files for a in ("--airframe", str(f)))]) as plant:
        yield plant.addresses


def test_the_nominal_gains_fly_a_heavy_airframe(plant3, tmp_path):
    """The demo flight, the same service config and nominal gain table, on the nominal
    vehicle and on ``examples/airframe-heavy.toml`` (mass +15 %, Ct −10 %, Izz +20 %: hover
    ω² ×1.278): both take off, track the figure-8 and land; the service cannot tell them
    apart."""
    runs = {name: _fly_demo(addr, name, tmp_path / name, tmp_path)
            for name, addr in zip(("nominal", "heavy"), plant3[:2], strict=True)}
    fig = {name: s["tracking"] for name, (_st, s) in runs.items()}
    for name, (st, s) in runs.items():
        assert st["mode"] == "DISARMED" and st["position_ned_m"][2] > -0.01, (name, st)
        assert s["modes"].get("TRACKING", 0.0) > 60.0, name   # the whole loop was flown
    nom, heavy = fig["nominal"], fig["heavy"]
    # Measured 2026-12-20 (lockstep: the same figures run after run, but for the plant
    # time at which each command arrives): nominal xy RMS 0.266 cm, max 1.354 cm, z RMS
    # 0.014 cm; heavy xy RMS 0.359 cm, max 1.607 cm, z RMS 4.9-5.6 cm (max 27-31 cm: the
    # take-off lifts off late, once the integrators have built the missing 28 % of thrust,
    # and the figure-8 begins while z still settles), 0.024 cm over the last 10 s.
    # Bounds: 1.5x the measured figures (a margin for a changed trajectory, estimator or
    # controller); the nominal z RMS 1 mm (it needs no catch-up: 7x); the heavy one's last
    # 10 s 1 mm (settled: 4x).
    assert nom["rms_xy_m"] < 0.004 and nom["rms_z_m"] < 0.001, nom
    assert heavy["rms_xy_m"] < 0.0054 and heavy["max_xy_m"] < 0.024, heavy
    assert heavy["rms_z_m"] < 0.085, heavy
    assert runs["heavy"][1]["last_10s_rms_z_m"] < 0.001, runs["heavy"][1]
    # the service cannot know the airframe: its status reports the same fields either way,
    # the same gain table, and names no airframe parameter
    st_nom, st_heavy = runs["nominal"][0], runs["heavy"][0]
    assert _strip_values(st_heavy) == _strip_values(st_nom)
    assert st_heavy["gains"] == st_nom["gains"]
    text = json.dumps(st_heavy).lower()
    assert not any(w in text for w in ("airframe", "mass", "inertia", "izz", "thrust")), text


@pytest.mark.safety  # docs/lab-guide.md §7, "Where each row is proved"
def test_a_take_off_that_never_leaves_the_ground_gives_up_and_stops_the_motors(plant3):
    """docs/lab-guide.md §7, "the take-off does not leave the ground": a vehicle the rotors
    cannot lift (:data:`TOO_HEAVY`) never reaches HOLD (it would "track" on the floor):
    TAKEOFF waits ``TAKEOFF_LIFTOFF_GRACE_S`` after its reference ends, then DISARMED."""
    from bridge.flight.config import TAKEOFF_LIFTOFF_GRACE_S

    svc = start_service(plant3[2], "too-heavy")
    try:
        assert svc.submit("arm")["ok"]
        r = svc.submit("takeoff", {"altitude_m": 1.0})
        assert r["ok"], r
        wait_until(lambda: svc.mode == "DISARMED", 60, "the take-off given up")
        st = svc.status()
    finally:
        svc.stop()
    modes = [e["to"] for e in svc.events]
    assert "HOLD" not in modes, svc.events
    last = svc.events[-1]
    assert last["from"] == "TAKEOFF" and "take-off failed" in last["reason"], last
    assert st["position_ned_m"][2] > -0.05, st["position_ned_m"]  # it never climbed
    # given up no earlier than the grace after the reference's end (vehicle time)
    assert last["t"] >= r["duration_s"] + TAKEOFF_LIFTOFF_GRACE_S - 0.01, (last, r)


def test_the_sensors_profile_records_the_raw_imu_of_the_airframe_flown(tmp_path):
    """``--profile sensors --airframe HEAVIER``, the real drone's backend (``spider+udp``):
    the flight file's IMU columns hold the plant's samples, and in the hover the specific
    force per commanded ω² is the flown airframe's ka/m (what the identification reads)."""
    af = Airframe(**HEAVIER)
    flights = tmp_path / "flights"
    with PlantProcess([*PLANT_ARGS, "--profile", "sensors", "--airframe",
                       str(_airframe_file(tmp_path, "heavier", HEAVIER))]) as plant:
        h, p = plant.addresses[0]
        svc = start_service((h, p), "sensed", **{
            "backend": f"spider+udp://{h}:{p}?unsigned=1&lockstep=1&require_rtt=0",
            "recorder.directory": str(flights)})
        try:
            with zenoh_edge(svc) as (_server, ep), \
                    Vehicle("sensed", connect=ep, timeout_s=5.0) as v:
                # a sensor link is ready to arm once its loss is measured (10 samples in a
                # second of wall time): arm retrying until then
                stack.hover(v, 1.0)
                t0 = svc.status()["t_s"]
                wait_until(lambda: svc.status()["t_s"] > t0 + 3.0, 30, "3 s of hover")
                assert v.land()["ok"]
                wait_until(lambda: svc.mode == "DISARMED", 30, "landed")
        finally:
            svc.stop()
    r = _flight(flights).rows
    modes = np.asarray(_flight(flights).modes)
    acc, gyro = r["imu_acc"].astype(float), r["imu_gyro"].astype(float)
    assert np.isfinite(acc).all() and np.isfinite(gyro).all()   # a sample from the first tick
    assert np.all(np.isnan(r["x_obs"]))                           # a sensor link: no truth
    hold = np.flatnonzero(modes == "HOLD")[200:]                  # settled: after 1 s of HOLD
    assert hold.size > 300
    # the IMU of tick k saw the step under the command of tick k-1 (no motor lag here)
    ka_over_m = np.median(-acc[hold, 2] / r["u"][hold - 1].astype(float).sum(axis=1))
    # measured 2026-12-20: 0.49 % off (the accelerometer's noise, 6.7 % of a sample, over
    # ~440 samples, and the hover's small tilts); bound 1 %, 2x that. The nominal
    # airframe's ka/m is 15 % higher, so the check tells the two apart
    assert ka_over_m == pytest.approx(af.ka / af.mass_kg, rel=0.01)
    assert abs(ka_over_m / (ROLLING_SPIDER.ka / ROLLING_SPIDER.mass_kg) - 1) > 0.1
    # level hover: gyro rates small (rad/s; measured median 0.014: the plant's gyro noise
    # and the hover's wobble; bound 0.05, ~3.5x)
    assert np.abs(np.median(gyro[hold], axis=0)).max() < 0.05


def test_the_sensor_estimator_models_the_gain_tables_airframe(tmp_path):
    """On a sensor link the service's estimator models the airframe of its gain table (what
    the service believes it flies: a table built for an identified airframe makes the
    estimate use it too), not the Rolling Spider's whatever the table."""
    from spider_hil.gaintable import build_schedule, load_spec, save_table

    af = Airframe(**HEAVIER)
    spec = load_spec(REPO / "gains" / "exact-vel.toml").model_copy(
        update={"name": "exact-vel-heavier", "airframe": af})
    table = tmp_path / "exact-vel-heavier.npz"
    save_table(table, build_schedule(spec), spec)
    with PlantProcess([*PLANT_ARGS, "--profile", "sensors", "--airframe",
                       str(_airframe_file(tmp_path, "heavier", HEAVIER))]) as plant:
        h, p = plant.addresses[0]
        for gains, want in ((table, af), (REPO / "gains" / "exact-vel.npz", ROLLING_SPIDER)):
            svc = start_service((h, p), "sensed", **{
                "backend": f"spider+udp://{h}:{p}?unsigned=1&lockstep=1&require_rtt=0",
                "gains": str(gains)})
            try:
                est = svc._loop.estimator.inner
                assert est.af == want, (gains, est.af)
                # its hover input is that airframe's (the estimator's thrust model)
                assert est._u_hover == pytest.approx(want.hover_omega_sq, rel=1e-12)
            finally:
                svc.stop()
