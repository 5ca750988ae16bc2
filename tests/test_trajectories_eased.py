"""Eased trajectories: the same path, started from rest and stopped at rest."""

import math

import numpy as np
import pytest

import spider_hil.trajectories as tr
from spider_hil.scenarios import load_schedule
from spider_hil.sim import simulate

FIG8 = tr.parse_trajectory({"kind": "figure8", "duration_s": 2 * math.pi * 10})


def test_eased_starts_and_ends_at_rest_with_continuous_derivatives():
    e = tr.eased(FIG8)
    assert isinstance(e, tr.Eased) and e.ramp_in_s > 0 and e.ramp_out_s > 0
    assert e.duration_s == pytest.approx(FIG8.duration_s + 0.5 * (e.ramp_in_s + e.ramp_out_s))
    t = np.linspace(-0.5, e.duration_s + 0.5, 40001)
    s = e.sample(t)
    np.testing.assert_allclose(s.vel_mps[[0, -1]], 0.0, atol=1e-12)
    np.testing.assert_allclose(s.acc_mps2[[0, -1]], 0.0, atol=1e-12)
    dt = t[1] - t[0]
    # Analytic derivatives agree with central differences of the samples: a velocity or
    # acceleration step anywhere (ramp joins included) would show as an O(1) error here.
    # Tolerance: O(dt²) difference error plus the hold kinks at the ends, 1e-4.
    dp = np.gradient(s.pos_m, dt, axis=0)
    dv = np.gradient(s.vel_mps, dt, axis=0)
    np.testing.assert_allclose(dp[2:-2], s.vel_mps[2:-2], atol=1e-4)
    np.testing.assert_allclose(dv[2:-2], s.acc_mps2[2:-2], atol=1e-4)
    # Gentle: the default ramps keep the extra acceleration near 0.25 m/s² (the figure-8's
    # own acceleration is ≤ 0.09 m/s²).
    assert np.max(np.linalg.norm(s.acc_mps2, axis=-1)) < 0.3


def test_eased_flies_the_same_path():
    e = tr.eased(FIG8)
    t = np.linspace(0, e.duration_s, 5001)
    sig, _, _ = e._warp(t.copy())
    a, b = e.sample(t), FIG8.sample(sig)
    np.testing.assert_allclose(a.pos_m, b.pos_m, atol=1e-12)
    np.testing.assert_allclose(a.yaw_rad, b.yaw_rad, atol=1e-12)
    # Between the ramps it is the trajectory delayed by ramp_in/2.
    mid = (t > e.ramp_in_s) & (t < FIG8.duration_s - 1.0)
    c = FIG8.sample(t[mid] - 0.5 * e.ramp_in_s)
    np.testing.assert_allclose(a.vel_mps[mid], c.vel_mps, atol=1e-12)


def test_fast_path_matches_vectorised_and_json_round_trip():
    e = tr.eased(FIG8)
    t = np.linspace(-1.0, e.duration_s + 1.0, 3001)
    fast = np.array([e.ref_list(float(x)) for x in t])
    np.testing.assert_allclose(fast, e.sample(t).as_ref(), atol=1e-12)
    back = tr.parse_trajectory(e.model_dump())
    assert back == e
    assert tr.eased(tr.Step(x_m=1, y_m=2, z_m=-1, yaw_rad=0.0, duration_s=3.0)).kind == "step"
    with pytest.raises(tr.TrajectoryError):
        tr.eased(FIG8, accel_mps2=0.0)


def test_easing_removes_the_start_transient_in_closed_loop():
    sched = load_schedule("sched-1deg-vel")
    plain = simulate(sched, FIG8, 20.0)
    smooth = simulate(sched, tr.eased(FIG8), 20.0)

    def worst_xy(res):
        e = res.x[:, :2] - res.ref[:, :2]
        return float(np.max(np.hypot(e[:, 0], e[:, 1])))

    # Starting at hover on the path: a velocity step of 0.45 m/s gives a transient of
    # ≈ 25 cm; eased (default ramps), the error stays below 2 cm.
    assert worst_xy(plain) > 0.15
    assert worst_xy(smooth) < 0.02
