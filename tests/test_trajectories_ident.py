"""The identification manoeuvre (``ident``): analytic, at rest at both ends, inside the lab's
limits, accepted over the service's command validation and by ``spider-hil fly``."""

import math

import numpy as np
import pytest

import spider_hil.trajectories as tr
from bridge.flight.commands import CommandError, IdentTraj, parse_payload
from bridge.flight.config import SafetyConfig, load_config
from bridge.flight.supervisor import build_trajectory, check_reference

IDENT = tr.Ident(z_m=-1.0)
#: The lab's safety box (docker/config/bridge-lab.toml): ±2 m, 2.5 m ceiling, 12 s.
LAB = SafetyConfig(geofence_min_ned_m=(-2.0, -2.0, -2.5), geofence_max_ned_m=(2.0, 2.0, 0.5),
                   max_altitude_m=2.0, max_flight_time_s=12.0)


def test_ident_is_at_rest_at_both_ends_with_analytic_derivatives():
    t = np.linspace(-0.5, IDENT.duration_s + 0.5, 60001)
    s = IDENT.sample(t)
    np.testing.assert_allclose(s.pos_m[[0, -1]], [[0, 0, -1], [0, 0, -1]], atol=1e-12)
    np.testing.assert_allclose(s.vel_mps[[0, -1]], 0.0, atol=1e-12)
    np.testing.assert_allclose(s.acc_mps2[[0, -1]], 0.0, atol=1e-12)
    dt = t[1] - t[0]
    # Central differences of the samples agree with the analytic derivatives to O(dt²)
    # (dt = 0.1 ms) — except where a doublet starts or ends: the acceleration is
    # continuous there but the jerk steps (by ≤ 50 m/s³), so the difference of the
    # velocity is off by ≤ dt·Δjerk/4 ≈ 1.3e-3 there. 5e-3 is far below the jump a wrong
    # derivative or a discontinuous join would show (≥ 0.1).
    dp = np.gradient(s.pos_m, dt, axis=0)
    dv = np.gradient(s.vel_mps, dt, axis=0)
    dy = np.gradient(s.yaw_rad, dt)
    np.testing.assert_allclose(dp[2:-2], s.vel_mps[2:-2], atol=1e-5)
    np.testing.assert_allclose(dv[2:-2], s.acc_mps2[2:-2], atol=5e-3)
    np.testing.assert_allclose(dy[2:-2], s.yaw_rate_radps[2:-2], atol=1e-5)


def test_fast_path_equals_vectorised_and_json_round_trip():
    t = np.linspace(-1.0, IDENT.duration_s + 1.0, 4001)
    fast = np.array([IDENT.ref_list(float(x)) for x in t])
    np.testing.assert_allclose(fast, IDENT.sample(t).as_ref(), atol=1e-12)
    assert tr.parse_trajectory(IDENT.model_dump()) == IDENT
    assert tr.make_trajectory("ident").kind == "ident"
    with pytest.raises(tr.TrajectoryError, match="dz_m"):
        tr.parse_trajectory({"kind": "ident", "dz_m": -0.1})


def test_each_axis_is_excited_in_turn():
    # one doublet per channel, in the order z, x, y, yaw, not overlapping
    pcs = IDENT.pieces()
    assert [p[0] for p in pcs] == [2, 0, 1, 3]
    for (_, t0, d, _), (_, t1, _, _) in zip(pcs, pcs[1:], strict=False):
        assert t1 >= t0 + d
    for ch, t0, d, amp in pcs:
        t = np.linspace(0.0, IDENT.duration_s, 5001)
        s = IDENT.sample(t)
        sig = s.yaw_rad if ch == 3 else s.pos_m[:, ch] - IDENT.sample(0.0).pos_m[ch]
        inside = (t >= t0) & (t <= t0 + d)
        assert np.max(np.abs(sig[inside])) == pytest.approx(abs(amp), rel=1e-4)  # sampled peak
        assert np.max(np.abs(sig[~inside])) < 1e-12


def test_inside_the_lab_limits():
    s = IDENT.sample(np.linspace(0.0, IDENT.duration_s, 20001))
    # the relay cuts at 20 s and the lab flies 12 s from arming: a 1 m takeoff (2 s at
    # 0.5 m/s) + ident + a hold leaves the landing inside both
    assert IDENT.duration_s <= 6.0
    assert 1.0 / LAB.takeoff_speed_mps + IDENT.duration_s < LAB.max_flight_time_s
    # gentle enough for the drone: ≤ 0.8 m/s, ≤ 7 m/s² sideways (≈ 35° of tilt would be
    # the limit 0.7 rad; this asks ≈ 15°), ≤ 0.5 g vertically, ≤ 2 rad/s of yaw rate
    assert np.max(np.linalg.norm(s.vel_mps, axis=-1)) < 0.8
    assert np.max(np.linalg.norm(s.acc_mps2[:, :2], axis=-1)) < 7.0
    assert np.max(np.abs(s.acc_mps2[:, 2])) < 0.5 * 9.81
    assert np.max(np.abs(s.yaw_rate_radps)) < 2.0
    for safety in (SafetyConfig(), LAB):
        check_reference(IDENT, safety, "ident")  # geofence and speed: no CommandError


def test_the_service_accepts_ident_and_fills_the_altitude():
    cmd = parse_payload("trajectory", '{"kind": "ident"}')
    assert isinstance(cmd.spec, IdentTraj)
    traj = build_trajectory(cmd, z_now_m=-1.3)
    assert isinstance(traj, tr.Ident) and traj.z_m == -1.3
    assert traj.duration_s == pytest.approx(IDENT.duration_s)
    # its length follows from its doublets: no duration_s; amplitudes are range-checked
    with pytest.raises(CommandError, match="duration_s"):
        parse_payload("trajectory", '{"kind": "ident", "duration_s": 3}')
    with pytest.raises(CommandError, match="dyaw_rad"):
        parse_payload("trajectory", '{"kind": "ident", "dyaw_rad": 9}')
    # a lab service (2.5 m ceiling) refuses an ident that would leave its box
    big = build_trajectory(parse_payload("trajectory", '{"kind": "ident", "dxy_m": 0.9, '
                                                       '"x0_m": 1.5}'), -1.0)
    with pytest.raises(CommandError, match="geofence"):
        check_reference(big, LAB, "ident")
    assert load_config(None, {}, env={}).safety.max_speed_mps > 0.8


def test_fly_offers_ident():
    from spider_hil.cli import build_parser

    args = build_parser().parse_args(["fly", "ident"])
    assert args.kind == "ident"
    assert math.isfinite(IDENT.duration_s)
