"""sim_backend's scalar fast path equals spider_hil.model.plant_step; sensors model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_backend.physics import ReferencePhysics, ScalarPhysics
from sim_backend.sensors import SensorModel, SensorParams
from spider_hil.airframe import ROLLING_SPIDER, Airframe
from spider_hil.model import plant_step

AF = ROLLING_SPIDER
LAG = Airframe(**{**AF.fingerprint(), "motor_tau_s": 0.02})


@pytest.mark.parametrize("compiled", [False, True], ids=["interpreted", "compiled"])
@pytest.mark.parametrize("af", [AF, LAG], ids=["no-lag", "motor-lag"])
@pytest.mark.parametrize("substeps", [1, 3])
def test_fast_path_equals_plant_step(af, substeps, compiled):
    rng = np.random.default_rng(7)
    fast = ScalarPhysics(af, substeps, compiled=compiled)
    if compiled:  # bit for bit the interpreted path (the same function, compiled)
        interp = ScalarPhysics(af, substeps)
    n_ground = 0
    for i in range(300):
        x = rng.normal(0, 0.3, 12)
        if i % 3 == 0:  # on the floor: exercises ground contact (stay and touch-down)
            x[2] = 0.0
        elif i % 3 == 1:
            x[2] = -abs(x[2]) * 0.01
            x[8] = abs(x[8]) + 1.0  # falling fast: ends below the floor
        u = rng.uniform(-0.2, 1.3, 4) * af.omega_sq_max  # also outside the rotor limits
        w = rng.uniform(0, af.omega_max_radps, 4)
        f = rng.normal(0, 0.2, 3)
        xr, wr = plant_step(x, u, 0.005, af, substeps, f, w)
        xf, wf = fast.step(x.tolist(), u.tolist(), 0.005, f.tolist(), w.tolist())
        # same arithmetic in another order/libm: 1e-12 relative + 1e-12 absolute
        np.testing.assert_allclose(xf, xr, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(wf, wr, rtol=1e-12, atol=1e-12)
        if compiled:
            assert (xf, wf) == interp.step(x.tolist(), u.tolist(), 0.005, f.tolist(),
                                           w.tolist())
        n_ground += xr[2] == 0.0
    assert n_ground > 100


def test_reference_physics_is_plant_step():
    x = np.zeros(12)
    x[2] = -1.0
    u = np.full(4, AF.hover_omega_sq * 1.2)
    xr, _ = ReferencePhysics(AF).step(x, u, 0.005)
    np.testing.assert_array_equal(xr, plant_step(x, u, 0.005, AF)[0])
    assert xr[8] < 0  # climbing (z decreasing)


def _run_sensors(seed, n, x_fn):
    sm = SensorModel(SensorParams(), seed)
    sm.reset(x_fn(0))
    return [sm.messages(k * 5000, x_fn(k), 0.005) for k in range(n)]


def test_sensors_at_rest_noise_and_delay():
    n = 2000
    x_rest = np.zeros(12)
    x_rest[2] = -1.0
    out = _run_sensors([1, 0, 0], n, lambda k: x_rest)
    imu = np.array([[m[0].xacc, m[0].yacc, m[0].zacc, m[0].xgyro, m[0].pressure_alt]
                    for m in out])
    # means: level at rest reads (0, 0, -g); altitude 1 m. 5 sigma of the mean.
    assert abs(imu[:, 2].mean() + 9.81) < 5 * math.sqrt(0.5 / n)
    assert abs(imu[:, 0].mean()) < 5 * math.sqrt(0.3 / n)
    assert abs(imu[:, 4].mean() - 1.0) < 5 * math.sqrt(0.001 / n)
    # variances (docs/drone.md): within 15 % at n = 2000 (≈ 4.7 sigma of a variance estimate)
    np.testing.assert_allclose(imu[:, [0, 2, 3, 4]].var(axis=0), [0.3, 0.5, 0.002, 0.001],
                               rtol=0.15)
    dist = [m[1] for m in out]
    assert all(d.signal_quality == 100 for d in dist)
    assert abs(np.mean([d.current_distance for d in dist]) - 100) < 1.0
    flows = [m[2] for m in out if len(m) > 2]
    assert abs(len(flows) - n * 0.005 * 60) <= 1  # 60 Hz
    assert all(f.get_type() == "OPTICAL_FLOW_RAD" for f in flows)
    assert sum(f.integration_time_us for f in flows) <= n * 5000
    # seeded: same seed, same values; other seed, other values
    again = _run_sensors([1, 0, 0], 50, lambda k: x_rest)
    assert [m[0].xacc for m in again] == [m[0].xacc for m in out[:50]]
    other = _run_sensors([2, 0, 0], 50, lambda k: x_rest)
    assert [m[0].xacc for m in other] != [m[0].xacc for m in out[:50]]


def test_sensors_one_sample_delay_and_landed_sonar_invalid():
    p = SensorParams(accel_var_m2ps4=(0, 0, 0), gyro_var_rad2ps2=0, baro_var_m2=0,
                     sonar_var_cm2=0, flow_var_rad2ps2=0)

    def x_of(k):
        x = np.zeros(12)
        x[9] = 0.01 * k  # roll rate ramps: p at step k is 0.01 k
        return x

    sm = SensorModel(p, 0)
    sm.reset(x_of(0))
    gyro = [sm.messages(k * 5000, x_of(k), 0.005)[0].xgyro for k in range(5)]
    # value stamped at step k measures step k-1 (float32 on the wire)
    np.testing.assert_allclose(gyro, [0.0, 0.0, 0.01, 0.02, 0.03], atol=1e-7)
    d = sm.messages(5 * 5000, x_of(5), 0.005)[1]
    assert d.signal_quality == 1  # landed: 0 cm is below the 20 cm minimum
